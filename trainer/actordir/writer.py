"""Writing an actor_dir: what a tracking pipeline's exporter (or the synthetic actor) calls.

Frames go to a lossless FFV1 video.mkv through OpenCV by default: the trainer then sees exactly the
pixels that were exported (decoding is bit-exact in OpenCV and PyAV alike), and it is what a
lossless capture take holds too. H.264 (video.mp4 through PyAV, since OpenCV's build here cannot
encode it) is ~15x smaller and may be chosen with codec="h264" where disk matters more than exact
pixels. Vertices stream into vertices.npy. A shot is assembled in shots/<name>.partial/ and renamed
into place on close(), so a crash never leaves a shot that looks complete. Must never overwrite an
existing shot unless asked.
"""

from __future__ import annotations

import queue
import re
import shutil
import threading
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

from common.atomic import commit, fsync_dir, partial_path
from common.errors import OutputExists
from formats.actordir import REQUIRED_UNITS, SHOT_KINDS, SPLITS, sha256_file
from formats.cvfiles import video_writer
from formats.media import MediaError, open_frames
from formats.mesh import Mesh, write_obj
from formats.pointcache import NpyStreamWriter
from formats.preprocess import Crop
from formats.toml import write_toml

FORMAT_VERSION = 1
CODECS = {"ffv1": "video.mkv", "h264": "video.mp4"}
H264_CRF = 16  # visually lossless for skin texture; ~17 KB per 1200x1600 frame measured here
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")


class ActorWriter:
    """Create an actor_dir: writes actor.toml and mesh.obj now, one ShotWriter per add_shot()."""

    def __init__(
        self,
        out_dir,
        name: str,
        fps: float,
        source_size,
        crop,
        template: Mesh,
        units: str = REQUIRED_UNITS,
        notes: str = "",
        codec: str = "ffv1",
        overwrite: bool = False,
        bit_rate: int | None = None,
    ):
        """bit_rate: for codec h264, a constant bit rate (bits/s) as a recorder writes, instead of CRF 16."""
        if units != REQUIRED_UNITS:
            raise ValueError(f'units must be "{REQUIRED_UNITS}" (positions in centimetres), got {units!r}')
        if codec not in CODECS:
            raise ValueError(f"codec must be one of {', '.join(CODECS)}, got {codec!r}")
        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.out_dir = Path(out_dir)
        self.name = name
        self.fps = float(fps)
        self.source_size = (int(source_size[0]), int(source_size[1]))
        self.crop = crop if isinstance(crop, Crop) else Crop.from_sequence(crop)
        self.crop.check_inside(self.source_size)
        if codec == "h264" and (self.source_size[0] % 2 or self.source_size[1] % 2):
            raise ValueError(f"codec h264 (4:2:0) needs an even frame size, got {self.source_size}; use codec='ffv1'")
        self.template = template
        self.codec = codec
        self.bit_rate = int(bit_rate) if bit_rate else None
        self.overwrite = overwrite
        self._open: dict[str, ShotWriter] = {}
        self.shot_names: list[str] = []
        if self.out_dir.exists() and (self.out_dir / "actor.toml").exists() and not overwrite:
            raise OutputExists(f"{self.out_dir} already holds an actor (pass overwrite=True to add to/replace it)")
        (self.out_dir / "shots").mkdir(parents=True, exist_ok=True)
        write_obj(self.out_dir / "mesh.obj", template)
        write_toml(
            self.out_dir / "actor.toml",
            {
                "format": FORMAT_VERSION,
                "name": name,
                "fps": self.fps,
                "units": units,
                "source_size": list(self.source_size),
                "crop": list(self.crop.as_tuple()),
                "notes": notes,
            },
            "facecap actor_dir (trainer/ACTOR_DIR.md); source_size = [w, h] px, crop = [x, y, w, h] px",
        )

    def add_shot(self, name: str, kind: str, split: str, notes: str = "") -> ShotWriter:
        if not isinstance(name, str) or not _NAME.fullmatch(name) or name.endswith(".partial"):
            raise ValueError(f"shot name must be letters, digits, '_', '-', '.', got {name!r}")
        if kind not in SHOT_KINDS:
            raise ValueError(f"shot kind must be one of {', '.join(SHOT_KINDS)}, got {kind!r}")
        if split not in SPLITS:
            raise ValueError(f"shot split must be one of {', '.join(SPLITS)}, got {split!r}")
        taken = {n.casefold() for n in self.shot_names} | {n.casefold() for n in self._open}
        if name.casefold() in taken:
            raise ValueError(f"shot name {name!r} already used in this actor")
        final = self.out_dir / "shots" / name
        if final.exists() and not self.overwrite:
            raise OutputExists(f"{final} exists (pass overwrite=True to replace it)")
        writer = ShotWriter(self, name, kind, split, notes)
        self._open[name] = writer
        return writer

    def _finished(self, name: str, ok: bool) -> None:
        self._open.pop(name, None)
        if ok:
            self.shot_names.append(name)

    def close(self) -> None:
        """Finish every shot still open (complete shots only; aborted ones were discarded)."""
        for writer in list(self._open.values()):
            writer.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:
            self.close()
        else:
            for writer in list(self._open.values()):
                writer.abort()


class ShotWriter:
    """Appends (frame, vertices) pairs to one shot; close() makes it visible, abort() discards it."""

    def __init__(self, actor: ActorWriter, name: str, kind: str, split: str, notes: str = ""):
        self.actor = actor
        self.name = name
        self.kind = kind
        self.split = split
        self.notes = notes
        self.final_dir = actor.out_dir / "shots" / name
        self.dir = partial_path(self.final_dir)
        if self.dir.exists():
            shutil.rmtree(self.dir)  # leftover of an earlier crash of this same shot
        self.dir.mkdir(parents=True)
        self.frame_count = 0
        self._video = None
        self._vertices = NpyStreamWriter(self.dir / "vertices.npy", actor.template.vertex_count)
        self._closed = False

    def _open_video(self):
        width, height = self.actor.source_size
        path = self.dir / CODECS[self.actor.codec]
        if self.actor.codec == "ffv1":
            video = video_writer(path, cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"FFV1"), self.actor.fps, (width, height))
            if not video.isOpened():
                raise RuntimeError(f"{path}: OpenCV could not open an FFV1 writer (needs its FFmpeg backend)")
            return _BackgroundEncoder(_CvVideo(video), path)
        return _BackgroundEncoder(_AvVideo(path, self.actor.fps, width, height, self.actor.bit_rate), path)

    def save_array(self, filename: str, array: np.ndarray) -> None:
        """A per-shot .npy beside the vertices (rig_weights.npy: ACTOR_DIR.md); it lands with the shot or not at all."""
        if self._closed or Path(filename).name != filename or not filename.endswith(".npy"):
            raise ValueError(f"shot {self.name}: save_array takes a plain .npy name before close(), got {filename!r}")
        np.save(self.dir / filename, np.asarray(array))

    def append(self, frame_bgr: np.ndarray, vertices: np.ndarray) -> None:
        """One frame: BGR (or gray) uint8 at the actor's source size, and its (V, 3) positions in cm."""
        if self._closed:
            raise RuntimeError(f"shot {self.name}: already closed")
        frame = np.asarray(frame_bgr)
        if frame.ndim == 2:
            frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        width, height = self.actor.source_size
        if frame.dtype != np.uint8 or frame.shape != (height, width, 3):
            raise ValueError(
                f"shot {self.name}, frame {self.frame_count}: expected ({height}, {width}, 3) uint8 BGR "
                f"(source_size {width}x{height}), got {frame.shape} {frame.dtype}"
            )
        vertices = np.asarray(vertices, dtype=np.float32)
        expected = (self.actor.template.vertex_count, 3)
        if vertices.shape != expected:
            raise ValueError(
                f"shot {self.name}, frame {self.frame_count}: vertices must be {expected}, got {vertices.shape}"
            )
        if not np.isfinite(vertices).all():
            raise ValueError(f"shot {self.name}, frame {self.frame_count}: non-finite vertex positions")
        if self._video is None:
            self._video = self._open_video()
        self._video.write(np.array(frame, copy=True, order="C"))  # a copy: callers reuse their buffers
        self._vertices.append(vertices)
        self.frame_count += 1

    def close(self) -> None:
        if self._closed:
            return
        if self.frame_count == 0:
            self.abort()
            raise ValueError(f"shot {self.name}: no frames were appended; nothing written")
        try:
            self._video.close()
            self._vertices.close()
            video_path = self.dir / CODECS[self.actor.codec]
            # Checksums of the bytes as they lie on disk: video decoders return damaged FFV1/H.264 data
            # without any error (measured: a flipped byte silently changes every later frame), so
            # `trainer check` compares these to find bit rot and bad copies.
            checksums = {p.name: sha256_file(p) for p in (video_path, self.dir / "vertices.npy")}
            write_toml(
                self.dir / "shot.toml",
                {
                    "kind": self.kind,
                    "split": self.split,
                    "frame_count": self.frame_count,
                    "notes": self.notes,
                    "sha256": checksums,
                },
                "facecap shot (trainer/ACTOR_DIR.md)",
            )
            with open_frames(video_path) as check:  # the encoder must have produced every frame
                if check.frame_count != self.frame_count:
                    raise MediaError(
                        video_path, f"encoder wrote {check.frame_count} frames, expected {self.frame_count}"
                    )
            fsync_dir(self.dir)
            if self.final_dir.exists():
                shutil.rmtree(self.final_dir)  # only reachable with overwrite=True
            commit(self.dir, self.final_dir)
        except BaseException:
            self.abort()
            raise
        self._closed = True
        self.actor._finished(self.name, ok=True)

    def abort(self) -> None:
        """Discard this shot: nothing of it remains under shots/."""
        if self._video is not None:
            self._video.close(discard=True)
        self._vertices.abandon()
        shutil.rmtree(self.dir, ignore_errors=True)
        self._closed = True
        self.actor._finished(self.name, ok=False)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:
            self.close()
        else:
            self.abort()


class _BackgroundEncoder:
    """Encodes on a worker thread so rendering (or reading) the next frame overlaps the encoder.

    OpenCV's and PyAV's encoders release the GIL, so this is real parallelism; at 1200x1600 FFV1
    encoding costs as much as a frame of rendering. The queue is short (memory stays a few frames) and
    an encoder error is raised on the next write() or at close(), naming the file.
    """

    QUEUE_FRAMES = 4

    def __init__(self, inner, path):
        self._inner = inner
        self._path = path
        self._queue: queue.Queue = queue.Queue(maxsize=self.QUEUE_FRAMES)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=f"encode-{Path(path).parent.name}", daemon=True)
        self._thread.start()

    def _run(self):
        while True:
            frame = self._queue.get()
            if frame is None:
                return
            if self._error is None:
                try:
                    self._inner.write(frame)
                except BaseException as exc:  # kept and re-raised in the caller's thread
                    self._error = exc

    def _raise_if_failed(self):
        if self._error is not None:
            raise RuntimeError(f"{self._path}: video encoder failed: {self._error}") from self._error

    def write(self, frame):
        self._raise_if_failed()
        self._queue.put(frame)

    def close(self, discard: bool = False):
        if self._thread is None:
            return
        if discard:
            self._error = self._error or RuntimeError("discarded")
        self._queue.put(None)
        self._thread.join()
        self._thread = None
        self._inner.close()
        if not discard:
            self._raise_if_failed()


class _CvVideo:
    def __init__(self, writer):
        self._writer = writer

    def write(self, frame):
        self._writer.write(frame)

    def close(self):
        if self._writer is not None:
            self._writer.release()
            self._writer = None


class _AvVideo:
    def __init__(self, path, fps, width, height, bit_rate=None):
        self._container = av.open(str(path), "w")
        rate = Fraction(fps).limit_denominator(1001)
        self._stream = self._container.add_stream("libx264", rate=rate)
        self._stream.width, self._stream.height = width, height
        self._stream.pix_fmt = "yuv420p"
        if bit_rate:
            # A recorder's rate control: the average held to bit_rate, one second of buffer.
            self._stream.bit_rate = bit_rate
            self._stream.options = {
                "preset": "veryfast",
                "maxrate": str(bit_rate),
                "bufsize": str(bit_rate),
                "threads": "1",  # one slice layout whatever the machine: the same bytes everywhere
            }
        else:
            self._stream.options = {"crf": str(H264_CRF), "preset": "veryfast"}
        self._av = av

    def write(self, frame):
        picture = self._av.VideoFrame.from_ndarray(frame, format="bgr24")
        for packet in self._stream.encode(picture):
            self._container.mux(packet)

    def close(self):
        if self._container is not None:
            for packet in self._stream.encode():
                self._container.mux(packet)
            self._container.close()
            self._container = None

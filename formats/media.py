"""Streaming readers for recorded centre-camera footage: video files and image sequences.

`open_frames(path)` returns a FrameSource yielding BGR uint8 frames in order, one at a time, so a
shot of thousands of 1200x1600 frames never sits in memory. Video goes through OpenCV's FFmpeg
backend, falling back to PyAV where OpenCV cannot open a file; image sequences (PNG, JPEG, 8/16-bit
TIFF) are decoded by OpenCV from the bytes Python read. Every OpenCV open goes through `formats.cvfiles`
(any path, also one that is not UTF-8). Every error names the file and the frame. Must never crop, resize or
convert to gray (that is `formats.preprocess`, the one shared function), and never import torch.
"""

from __future__ import annotations

import glob
import os
import re
from collections.abc import Iterator
from pathlib import Path

import av
import cv2
import numpy as np

from common.errors import FacecapError
from formats.cvfiles import PathNotOpenable, read_image, video_capture
from formats.preprocess import to_uint8

VIDEO_SUFFIXES = (".mp4", ".mkv", ".mov", ".avi", ".m4v", ".webm")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
DEFAULT_SEQUENCE_FPS = 30.0  # image files carry no rate; the paper's capture rate unless told otherwise
BACKENDS = ("auto", "opencv", "pyav")


class MediaError(FacecapError, RuntimeError):
    """Footage that cannot be read; carries the file and (where known) the frame index."""

    def __init__(self, path, problem: str, frame: int | None = None):
        self.path = str(path)
        self.frame = frame
        self.problem = problem
        where = self.path if frame is None else f"{self.path}, frame {frame}"
        super().__init__(f"{where}: {problem}")


def to_bgr_uint8(image: np.ndarray) -> np.ndarray:
    """Any decoded still (gray, BGR, BGRA; 8 or 16 bit) -> BGR uint8, the one layout sources yield."""
    image = to_uint8(image)
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if image.shape[2] == 1:
        return cv2.cvtColor(image[:, :, 0], cv2.COLOR_GRAY2BGR)
    return image


class FrameSource:
    """Common surface of every footage reader: frame_count, fps, size (w, h), iter(), close()."""

    path: Path
    frame_count: int
    fps: float
    size: tuple[int, int]

    def iter(self, start: int = 0, stop: int | None = None, step: int = 1) -> Iterator[np.ndarray]:
        raise NotImplementedError

    def __iter__(self) -> Iterator[np.ndarray]:
        return self.iter()

    def __len__(self) -> int:
        return self.frame_count

    def read(self, index: int) -> np.ndarray:
        """One frame by index (seeks where the format allows; for sampling, not for playback)."""
        if not 0 <= index < self.frame_count:
            raise MediaError(self.path, f"frame index out of range 0..{self.frame_count - 1}", index)
        for frame in self.iter(index, index + 1):
            return frame
        raise MediaError(self.path, "frame could not be decoded", index)

    def verify(self, progress=None) -> int:
        """Decode every frame without keeping it (integrity check); returns the count or raises MediaError.

        progress(n) is called as frames are decoded. Video backends skip the BGR conversion here.
        """
        count = 0
        for _ in self.iter():
            count += 1
            if progress is not None:
                progress(1)
        return count

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _range(self, start: int, stop: int | None, step: int) -> range:
        if step < 1:
            raise ValueError("step must be >= 1")
        stop = self.frame_count if stop is None else min(stop, self.frame_count)
        return range(max(0, start), stop, step)


class ImageSequence(FrameSource):
    """Numbered stills (frames/000000.png ...): a directory or a glob pattern, in numeric order."""

    def __init__(self, path, fps: float | None = None):
        self.pattern = str(path)
        if os.path.isdir(path):
            self.path = Path(path)
            files = [p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES]
        else:
            self.path = Path(path)
            files = [Path(p) for p in glob.glob(str(path)) if Path(p).suffix.lower() in IMAGE_SUFFIXES]
        if not files:
            raise MediaError(path, f"no image files ({', '.join(IMAGE_SUFFIXES)}) found")
        self.paths = sorted(files, key=_natural_key)
        self.frame_count = len(self.paths)
        self.fps = float(fps) if fps else DEFAULT_SEQUENCE_FPS
        first = self._load(0)
        self.size = (int(first.shape[1]), int(first.shape[0]))

    def _load(self, index: int) -> np.ndarray:
        file = self.paths[index]
        suffix = file.suffix.lower()
        if suffix in (".jpg", ".jpeg"):
            # libjpeg decodes a cut-off JPEG with only a warning (grey bottom rows), so look for the
            # end-of-image marker: a truncated copy must fail here, not train silently. Searched in the
            # tail, not at the very end, because some cameras append bytes after it; entropy-coded
            # data never contains FF D9 (byte stuffing), so a cut-off file has none there.
            with open(file, "rb") as fh:
                fh.seek(max(0, file.stat().st_size - 4096))
                if b"\xff\xd9" not in fh.read():
                    raise MediaError(file, "truncated JPEG (no end-of-image marker)", index)
        image = read_image(file, cv2.IMREAD_UNCHANGED)
        if image is None:
            raise MediaError(file, "unreadable or truncated image", index)
        if image.dtype not in (np.uint8, np.uint16):
            raise MediaError(file, f"pixel type {image.dtype} unsupported; expected 8- or 16-bit", index)
        return to_bgr_uint8(image)

    def iter(self, start=0, stop=None, step=1):
        for index in self._range(start, stop, step):
            image = self._load(index)
            size = (image.shape[1], image.shape[0])
            if size != self.size:
                raise MediaError(
                    self.paths[index], f"frame size {size} differs from the first frame's {self.size}", index
                )
            yield image


class OpenCVVideo(FrameSource):
    """Video through OpenCV's FFmpeg backend (the default: fastest BGR path here)."""

    def __init__(self, path):
        self.path = Path(path)
        self._cap = None
        try:
            self._cap = video_capture(path, cv2.CAP_FFMPEG)
        except PathNotOpenable as error:
            raise MediaError(path, str(error).split(": ", 1)[-1]) from None
        if not self._cap.isOpened():
            raise MediaError(path, "OpenCV cannot open this video (unknown container/codec or damaged file)")
        self.frame_count = int(round(self._cap.get(cv2.CAP_PROP_FRAME_COUNT)))
        self.fps = float(self._cap.get(cv2.CAP_PROP_FPS))
        self.size = (int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        self._next = 0
        self.seek_fallbacks = 0  # seeks that missed their frame and were redone by decoding from the start
        if self.frame_count <= 0 or self.size[0] <= 0:
            self.close()
            raise MediaError(path, "OpenCV reports no frames or no frame size")

    def iter(self, start=0, stop=None, step=1):
        wanted = self._range(start, stop, step)
        if not wanted:
            return
        seeked = self._next != wanted.start
        if seeked:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, wanted.start)
            self._next = wanted.start
        for index in wanted:
            while self._next < index:  # grab() decodes without the BGR conversion
                if not self._cap.grab():
                    raise _truncated(self, self._next)
                self._next += 1
            ok, frame = self._cap.read()
            if not ok or frame is None:
                raise _truncated(self, index)
            self._next += 1
            if seeked:
                seeked = False
                if not self._landed_on(index):
                    frame = self._decode_from_start(index)
            yield frame

    def _landed_on(self, index: int) -> bool:
        """Whether the frame just read after a seek is frame `index`, judged by its timestamp. OpenCV seeks to
        the keyframe before the target and decodes forward counting frames by timestamp, which is exact for
        constant-rate footage; a variable-rate or oddly stamped file can land a frame or more away."""
        stamp_ms = self._cap.get(cv2.CAP_PROP_POS_MSEC)
        frame_ms = 1000.0 / self.fps if self.fps > 0 else 0.0
        return frame_ms > 0 and abs(stamp_ms - index * frame_ms) < 0.5 * frame_ms

    def _decode_from_start(self, index: int) -> np.ndarray:
        """Frame `index` by decoding every frame before it: slow, but counts frames instead of trusting stamps."""
        self.seek_fallbacks += 1
        self._cap.release()
        self._cap = video_capture(self.path, cv2.CAP_FFMPEG)
        for skipped in range(index):
            if not self._cap.grab():
                raise _truncated(self, skipped)
        ok, frame = self._cap.read()
        if not ok or frame is None:
            raise _truncated(self, index)
        self._next = index + 1
        return frame

    def verify(self, progress=None) -> int:
        count = verify_decoding(self.path, self.frame_count, progress)
        self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
        self._next = 0
        return count

    def close(self):
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class PyAVVideo(FrameSource):
    """Video through PyAV (libav* directly): used where OpenCV's build cannot open the file."""

    def __init__(self, path):
        self.path = Path(path)
        try:
            self._container = av.open(str(path))
        except (av.error.FFmpegError, OSError) as exc:
            raise MediaError(path, f"PyAV cannot open this video: {exc}") from None
        if not self._container.streams.video:
            self._container.close()
            raise MediaError(path, "no video stream")
        stream = self._container.streams.video[0]
        stream.thread_type = "AUTO"
        rate = stream.average_rate or stream.base_rate or 0
        self.fps = float(rate)
        count = int(stream.frames or 0)
        if count <= 0:  # Matroska stores no frame count: derive it from the duration
            if stream.duration is not None and stream.time_base is not None:
                seconds = float(stream.duration * stream.time_base)
            elif self._container.duration:
                seconds = self._container.duration / 1_000_000
            else:
                seconds = 0.0
            count = int(round(seconds * self.fps))
        self.frame_count = count
        self.size = (int(stream.codec_context.width), int(stream.codec_context.height))
        self._stream = stream
        if self.frame_count <= 0:
            self.close()
            raise MediaError(path, "PyAV reports no frames")

    def iter(self, start=0, stop=None, step=1):
        wanted = self._range(start, stop, step)
        if not wanted:
            return
        self._container.seek(0, stream=self._stream)
        targets = iter(wanted)
        target = next(targets)
        index = 0
        try:
            for frame in self._container.decode(self._stream):
                if index == target:
                    yield frame.to_ndarray(format="bgr24")
                    target = next(targets, None)
                    if target is None:
                        return
                index += 1
        except av.error.FFmpegError as exc:
            raise MediaError(self.path, f"decode failed: {exc}", index) from None
        raise _truncated(self, index)

    def verify(self, progress=None) -> int:
        return verify_decoding(self.path, self.frame_count, progress)

    def close(self):
        if getattr(self, "_container", None) is not None:
            self._container.close()
            self._container = None


def verify_decoding(path, frame_count: int, progress=None) -> int:
    """Decode every frame of a video and fail on any error the decoder reports; returns the frame count.

    Decoders conceal damage rather than fail: a flipped byte in an FFV1 slice is logged as "slice CRC
    mismatch" and the frame comes back patched from its neighbour (measured: frames 13-24 off by up to
    119 grey levels, no error from OpenCV). OpenCV's FFmpeg keeps those log lines to itself, so the check
    decodes through PyAV, whose FFmpeg log lines can be captured, and treats every error line as damage.
    """
    previous = av.logging.get_level()
    av.logging.set_level(av.logging.ERROR)
    index = 0
    try:
        with av.logging.Capture(local=False) as logs, av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "SLICE"  # frames decode in order, so an error belongs to the frame being decoded
            try:
                for _ in container.decode(stream):
                    if logs or index == frame_count:  # frames past the declared count were never checked either
                        break
                    index += 1
                    if progress is not None:
                        progress(1)
            except av.error.FFmpegError as exc:
                raise MediaError(path, f"decode failed: {exc}", index) from None
            if logs:
                message = " ".join(text.strip() for _, _, text in logs[:2])
                raise MediaError(
                    path, f"damaged video: the decoder reports {message!r}; re-copy or re-export it", index
                )
    except (av.error.FFmpegError, OSError, IndexError) as exc:
        raise MediaError(path, f"PyAV cannot decode this video: {exc}") from None
    finally:
        av.logging.set_level(previous)
    if index != frame_count:
        raise MediaError(
            path,
            f"truncated or damaged video: decoding stopped at frame {index} but the container declares "
            f"{frame_count} frames",
            index,
        )
    return index


def _truncated(source: FrameSource, index: int) -> MediaError:
    return MediaError(
        source.path,
        f"truncated or damaged video: decoding stopped at frame {index} but the container declares "
        f"{source.frame_count} frames",
        index,
    )


def open_frames(path, fps: float | None = None, backend: str = "auto") -> FrameSource:
    """Open a video file, an image directory or a glob of images as a streaming FrameSource.

    backend: "auto" (OpenCV, then PyAV if OpenCV cannot open it), "opencv" or "pyav" (videos only).
    fps: the rate of an image sequence (stills carry none); ignored for video.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    text = str(path)
    if os.path.isdir(text) or any(ch in text for ch in "*?["):
        return ImageSequence(path, fps=fps)
    if not os.path.exists(text):
        raise MediaError(path, "file not found")
    suffix = Path(text).suffix.lower()
    if suffix in IMAGE_SUFFIXES:
        return ImageSequence(path, fps=fps)
    if backend == "pyav":
        return PyAVVideo(path)
    if backend == "opencv":
        return OpenCVVideo(path)
    try:
        return OpenCVVideo(path)
    except MediaError as first:
        try:
            return PyAVVideo(path)
        except MediaError as second:
            raise MediaError(path, f"unreadable video ({first.problem}; {second.problem})") from None


def _natural_key(path: Path):
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]

"""Frame sources behind one interface: cameras (OpenCV device or stream URL, depthai OAK), recordings
(video files and image sequences via formats.media, OAK host-side ReplayVideo), synthetic actor shots.

    source = open_source("cam:0")            # or a path, images:DIR, oak:, oak-replay:FILE, synth:DIR[:SHOT]
    source.open(); print(source.size, source.fps)
    frame = source.read()                   # SourceFrame | None at the end of a recording; SourceError on failure

`ReconnectingSource` wraps any source: a failure or a vanished device is reported and retried with
exponential back-off while the caller keeps running (heartbeats, the take stays open).
Must never preprocess, record or publish; decoding of files is formats.media's job, not this module's.
"""

import abc
import datetime
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.errors import FacecapError
from formats.actordir import ActorLayoutError, read_actor_files
from formats.cvfiles import video_capture
from formats.media import open_frames

STREAM_TIMEOUT_MS = 5000  # a network stream silent this long is treated as lost
# A file that fails at the same frame this many times in a row, and has not changed for this long, is
# damaged there; retrying cannot help. (A file still being written changes; a live camera is retried for
# ever: it may be plugged back in.)
RECORDING_TRIES = 3
RECORDING_STABLE_S = 2.0
LIVE_URL_SCHEMES = ("rtsp://", "rtsps://", "rtmp://", "http://", "https://", "udp://", "tcp://", "srt://")


class SourceError(FacecapError, RuntimeError):
    """The source failed or disappeared; retrying may help (a camera unplugged, a stream dropped)."""


class SourceMissing(SourceError):
    """A recording that is not there (yet): waited for, for a bounded time (it may still be copying)."""


class SourceConfigError(FacecapError, ValueError):
    """The source cannot work as asked (bad spec, missing file, wrong shot); retrying will not help."""


@dataclass
class SourceFrame:
    image: np.ndarray  # BGR uint8 (H, W, 3) or gray as the source delivers it
    t_capture_ns: int  # time.monotonic_ns() when the frame was captured (device clock mapped to host)
    t_wall_ns: int  # time.time_ns() at the same moment
    index: int  # frame number in the source's own timeline (file position, device sequence number)


def _now() -> tuple[int, int]:
    return time.monotonic_ns(), time.time_ns()


class Pacer:
    """Delivers a recording's frames at its real frame rate (realtime) or as fast as they decode."""

    def __init__(self, fps: float, realtime: bool):
        self.period_ns = int(1e9 / fps) if realtime and fps and fps > 0 else 0
        self._t0_ns: int | None = None
        self._first_index = 0

    def wait(self, index: int) -> None:
        if not self.period_ns:
            return
        if self._t0_ns is None:
            self._t0_ns, self._first_index = time.monotonic_ns(), index
            return
        due = self._t0_ns + (index - self._first_index) * self.period_ns
        delay = due - time.monotonic_ns()
        if delay > 0:
            time.sleep(delay / 1e9)


class Source(abc.ABC):
    """One frame source. `live` sources run at their own pace and never end; recordings end."""

    live: bool = False
    kind: str = "source"

    def __init__(self, spec: str):
        self.spec = spec
        self._size: tuple[int, int] | None = None
        self._fps: float | None = None
        self.crop_hint = None  # a Crop the source knows (a synthetic actor's), else None

    @property
    def size(self) -> tuple[int, int]:
        """(w, h) of delivered frames; known after open()."""
        if self._size is None:
            raise SourceError(f"{self.spec}: size unknown before open()")
        return self._size

    @property
    def fps(self) -> float:
        if self._fps is None:
            raise SourceError(f"{self.spec}: fps unknown before open()")
        return self._fps

    @abc.abstractmethod
    def open(self, resume_from: int = 0) -> "Source":
        """Start delivering frames; a recording skips its first `resume_from` frames (reconnect)."""

    @abc.abstractmethod
    def read(self) -> SourceFrame | None:
        """The next frame, None at the end of a recording; raises SourceError when the source fails."""

    @abc.abstractmethod
    def close(self) -> None: ...

    def fingerprint(self):
        """Something that changes while a recording's file is still being written (None: not a file)."""
        return None

    def describe(self) -> str:
        size = "?" if self._size is None else f"{self._size[0]}x{self._size[1]}"
        fps = "?" if self._fps is None else f"{self._fps:.3f}"
        return f"{self.kind} {self.spec} ({size} @ {fps} fps)"

    def __iter__(self):
        while (frame := self.read()) is not None:
            yield frame

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()


# --- OpenCV: camera device index or network stream -------------------------------------------------


class CameraSource(Source):
    """An OpenCV VideoCapture on a device index (cam:0) or a live stream URL (rtsp://...)."""

    live = True
    kind = "opencv-camera"

    def __init__(
        self, target: int | str, width: int | None = None, height: int | None = None, fps: float | None = None
    ):
        super().__init__(f"cam:{target}" if isinstance(target, int) else str(target))
        self.target, self.want = target, (width, height, fps)
        self._cap = None
        self._count = 0

    def open(self, resume_from: int = 0) -> "CameraSource":
        if isinstance(self.target, int):
            cap = cv2.VideoCapture(self.target)
        else:
            # Without timeouts FFmpeg can wait forever on a dead stream; then no reconnect would happen.
            cap = video_capture(
                self.target,
                cv2.CAP_FFMPEG,
                [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, STREAM_TIMEOUT_MS, cv2.CAP_PROP_READ_TIMEOUT_MSEC, STREAM_TIMEOUT_MS],
            )
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"{self.spec}: cannot open (device missing, busy, or stream unreachable)")
        width, height, fps = self.want
        if width and height:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        if fps:
            cap.set(cv2.CAP_PROP_FPS, fps)
        ok, first = cap.read()
        if not ok or first is None:
            cap.release()
            raise SourceError(f"{self.spec}: opened but delivered no frame")
        self._cap, self._pending = cap, first
        self._size = (first.shape[1], first.shape[0])
        reported = cap.get(cv2.CAP_PROP_FPS)
        self._fps = float(fps or (reported if reported and reported < 1000 else 30.0))
        return self

    def read(self) -> SourceFrame | None:
        if self._cap is None:
            raise SourceError(f"{self.spec}: not open")
        if self._pending is not None:
            image, self._pending = self._pending, None
        else:
            ok, image = self._cap.read()
            if not ok or image is None:
                raise SourceError(f"{self.spec}: stopped delivering frames (unplugged or stream dropped)")
        t_cap, t_wall = _now()
        self._count += 1
        return SourceFrame(image, t_cap, t_wall, self._count - 1)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


# --- recordings: video files and image sequences (decoded by formats.media) -------------------


class FileSource(Source):
    """A video file or an image sequence (directory or glob), decoded by formats.media.open_frames."""

    kind = "file"

    def __init__(self, path, realtime: bool = True, fps: float | None = None):
        super().__init__(str(path))
        self.path, self.realtime, self.fps_override = path, realtime, fps
        self._media = None
        self._frames = None
        self._index = 0

    def fingerprint(self):
        try:
            stat = os.stat(self.path)
        except (OSError, ValueError):
            return None
        return stat.st_size, stat.st_mtime_ns

    def _open_media(self):
        if not any(ch in str(self.path) for ch in "*?[") and not os.path.exists(self.path):
            raise SourceMissing(f"{self.path}: no such file or directory yet")
        return open_frames(self.path, fps=self.fps_override)

    def open(self, resume_from: int = 0) -> "FileSource":
        try:
            self._media = self._open_media()
            self._size = tuple(self._media.size)
            self._fps = float(self.fps_override or self._media.fps or 30.0)
            self._frames = iter(self._media.iter())
            # A reconnected recording carries on where it stopped. Decoding up to there, not seeking:
            # a seek in a long-GOP video can land near, not on, the frame.
            for _ in range(resume_from):
                next(self._frames)
        except StopIteration:
            raise SourceError(f"{self.path}: has fewer than the {resume_from} frames already delivered") from None
        except (OSError, ValueError, RuntimeError) as error:
            if isinstance(error, SourceError | SourceConfigError):
                raise
            raise SourceError(f"{self.path}: cannot open: {error}") from error
        self._index = resume_from
        self._pacer = Pacer(self._fps, self.realtime)
        return self

    def read(self) -> SourceFrame | None:
        if self._frames is None:
            raise SourceError(f"{self.spec}: not open")
        try:
            image = next(self._frames, None)
        except (OSError, ValueError, RuntimeError) as error:
            raise SourceError(f"{self.path}: decoding frame {self._index} failed: {error}") from error
        if image is None:
            return None
        self._pacer.wait(self._index)
        t_cap, t_wall = _now()
        self._index += 1
        return SourceFrame(image, t_cap, t_wall, self._index - 1)

    def close(self) -> None:
        if self._media is not None:
            self._media.close()
            self._media, self._frames = None, None


class SynthShotSource(FileSource):
    """One shot of an actor_dir (a synthetic actor's, or a studio's) replayed as if from the head-cam.

    The shot's video plays at the actor's frame rate (or as fast as possible) and the actor's crop is
    offered as the crop to use, so the frames match what the model was trained on.
    """

    kind = "synth"

    def __init__(self, actor_dir, shot: str | None = None, realtime: bool = True):
        try:
            actor = read_actor_files(actor_dir)
        except ActorLayoutError as error:
            raise SourceConfigError(str(error)) from None
        shots = {s.name: s for s in actor.shots}
        if shot is None:
            chosen = (actor.val_shots or actor.shots)[0]
        elif shot in shots:
            chosen = shots[shot]
        else:
            raise SourceConfigError(f"{actor_dir}: no shot {shot!r}; shots are {sorted(shots)}")
        self.actor, self.shot = actor, chosen
        super().__init__(actor_dir, realtime=realtime, fps=float(actor.fps))
        self.spec = f"synth:{actor_dir}:{chosen.name}"
        self.crop_hint = actor.crop

    def _open_media(self):
        media = self.shot.open_frames()
        if tuple(media.size) != tuple(self.actor.source_size):
            media.close()
            raise SourceConfigError(
                f"{self.spec}: video is {tuple(media.size)}, actor.toml says source_size "
                f"{tuple(self.actor.source_size)}"
            )
        return media


# --- depthai OAK cameras -------------------------------------------------------------------------


def _dai():
    try:
        import depthai
    except ImportError:
        raise SourceConfigError("OAK sources need the depthai package (pip install 'facecap[depthai]')") from None
    return depthai


class _DaiQueueSource(Source):
    """Common reading of a depthai v3 output queue of ImgFrames."""

    def __init__(self, spec: str):
        super().__init__(spec)
        self._pipeline = None
        self._queue = None
        self._count = 0

    def _take(self, message) -> SourceFrame:
        image = message.getCvFrame()
        # Host-synced device timestamps are on the host's steady clock, the one time.monotonic_ns() reads.
        t_cap = int(message.getTimestamp().total_seconds() * 1e9) if message.getTimestamp() else time.monotonic_ns()
        if abs(t_cap - time.monotonic_ns()) > 10_000_000_000:  # not the host clock after all
            t_cap = time.monotonic_ns()
        t_wall = time.time_ns() - (time.monotonic_ns() - t_cap)
        self._count += 1
        return SourceFrame(image, t_cap, t_wall, int(message.getSequenceNum()))

    def _next_message(self, timeout_s: float):
        dai = _dai()

        try:
            return self._queue.get(datetime.timedelta(seconds=timeout_s))
        except dai.MessageQueue.QueueException:
            return None  # the pipeline stopped and closed its queues

    def close(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            except RuntimeError:
                pass
            self._pipeline = None


OAK_DEFAULT_SIZE = (1920, 1080)  # a mode every OAK colour sensor offers; ask for others with --camera-size


class OakSource(_DaiQueueSource):
    """A live OAK camera: a device pipeline with the colour camera (CAM_A) streaming BGR frames."""

    live = True
    kind = "oak"

    def __init__(
        self,
        device_id: str | None = None,
        width: int = OAK_DEFAULT_SIZE[0],
        height: int = OAK_DEFAULT_SIZE[1],
        fps: float = 30.0,
    ):
        super().__init__(f"oak:{device_id or ''}")
        self.device_id, self.want = device_id or None, (width, height, float(fps))

    def open(self, resume_from: int = 0) -> "OakSource":
        dai = _dai()
        try:
            if self.device_id:
                device = dai.Device(dai.DeviceInfo(self.device_id))
                pipeline = dai.Pipeline(device)
            else:
                if not dai.Device.getAllAvailableDevices():
                    raise SourceError(
                        f"{self.spec}: no OAK device found (check USB/PoE; "
                        f"use oak-replay:FILE to replay a recording without hardware)"
                    )
                pipeline = dai.Pipeline()
            width, height, fps = self.want
            camera = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A)
            output = camera.requestOutput((width, height), dai.ImgFrame.Type.BGR888i, fps=fps)
            # Drained promptly by the GrabberSource thread; the depth only rides out a GIL hiccup.
            self._queue = output.createOutputQueue(maxSize=30, blocking=False)
            pipeline.start()
        except RuntimeError as error:
            raise SourceError(f"{self.spec}: cannot start the device pipeline: {error}") from error
        self._pipeline = pipeline
        self._size, self._fps = (width, height), fps
        return self

    def read(self) -> SourceFrame | None:
        if self._pipeline is None:
            raise SourceError(f"{self.spec}: not open")
        message = self._next_message(timeout_s=2.0)
        if message is None or not self._pipeline.isRunning():
            raise SourceError(f"{self.spec}: device stopped delivering frames (disconnected?)")
        return self._take(message)


class OakReplaySource(_DaiQueueSource):
    """Host-only depthai pipeline: `dai.node.ReplayVideo` plays a file as an OAK camera would deliver it.

    Runs without any device (Pipeline(createImplicitDevice=False)); what a recorded OAK session, or any
    video, looks like through the same depthai message path as a live camera.
    """

    kind = "oak-replay"

    def __init__(self, path, realtime: bool = True, fps: float | None = None):
        super().__init__(f"oak-replay:{path}")
        self.path, self.realtime, self.fps_override = Path(path), realtime, fps
        self._ended = False

    def open(self, resume_from: int = 0) -> "OakReplaySource":
        dai = _dai()
        if not self.path.is_file():
            raise SourceError(f"{self.path}: no such video file")
        probe = open_frames(self.path)  # ReplayVideo reports size/fps only once running
        try:
            self._size, file_fps = tuple(probe.size), float(probe.fps or 30.0)
            self._frame_count = int(probe.frame_count)
        finally:
            probe.close()
        if self._frame_count <= 0:
            raise SourceError(f"{self.path}: the container declares no frames")
        self._fps = float(self.fps_override or file_fps)
        pipeline = dai.Pipeline(createImplicitDevice=False)
        replay = pipeline.create(dai.node.ReplayVideo)
        replay.setReplayVideoFile(self.path)
        replay.setOutFrameType(dai.ImgFrame.Type.BGR888i)
        # Looping, and ending after the file's frame count ourselves: when a non-looping replay reaches
        # the end it stops the pipeline, and the frames still waiting in the output queue are discarded
        # with it (measured here: 8 of 60 lost with a slow reader).
        replay.setLoop(True)
        # ReplayVideo paces itself; "as fast as possible" is a rate it can never reach, and the
        # blocking queue then throttles it to the reader's speed without dropping a frame.
        replay.setFps(self._fps if self.realtime else 10_000.0)
        self._queue = replay.out.createOutputQueue(maxSize=8, blocking=True)
        try:
            pipeline.start()
        except RuntimeError as error:
            raise SourceError(f"{self.spec}: cannot start the replay pipeline: {error}") from error
        self._pipeline, self._ended, self._skip = pipeline, False, resume_from
        return self

    def read(self) -> SourceFrame | None:
        if self._pipeline is None:
            raise SourceError(f"{self.spec}: not open")
        while True:
            if self._ended:
                return None
            message = self._next_message(timeout_s=0.5)
            if message is None:
                if not self._pipeline.isRunning():
                    raise SourceError(f"{self.spec}: the replay pipeline stopped (unreadable video?)")
                continue
            index = int(message.getSequenceNum())
            if index >= self._frame_count:
                self._ended = True  # the loop came round: every frame of the file was delivered
                return None
            if index < self._skip:
                continue
            frame = self._take(message)
            frame.index = index
            if self._size != (frame.image.shape[1], frame.image.shape[0]):
                raise SourceError(
                    f"{self.spec}: frame {frame.index} is {frame.image.shape[1]}x"
                    f"{frame.image.shape[0]}, expected {self._size[0]}x{self._size[1]}"
                )
            return frame


class RotatedSource(Source):
    """Any source, every frame turned by 90, 180 or 270 degrees clockwise."""

    _CODES = {90: cv2.ROTATE_90_CLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_COUNTERCLOCKWISE}

    def __init__(self, inner: Source, degrees: int):
        if degrees not in self._CODES:
            raise SourceConfigError(f"--rotate {degrees}: expected 0, 90, 180 or 270 (degrees clockwise)")
        super().__init__(f"{inner.spec} (rotated {degrees})")
        self.inner, self.degrees = inner, degrees
        self.live, self.kind, self.crop_hint = inner.live, inner.kind, inner.crop_hint

    def open(self, resume_from: int = 0) -> "RotatedSource":
        self.inner.open(resume_from)
        width, height = self.inner.size
        self._size = (height, width) if self.degrees in (90, 270) else (width, height)
        self._fps = self.inner.fps
        return self

    def read(self) -> SourceFrame | None:
        frame = self.inner.read()
        if frame is not None:
            frame.image = cv2.rotate(frame.image, self._CODES[self.degrees])
        return frame

    def fingerprint(self):
        return self.inner.fingerprint()

    def close(self) -> None:
        self.inner.close()


class GrabberSource(Source):
    """Reads a live source on its own thread into an unbounded queue.

    A camera's driver keeps only a few buffers; if the capture loop is busy (a disk burst, a slow
    publish) when they fill, the driver drops frames. A thread that does nothing but pull frames keeps
    them all, and turns a camera that goes silent for `stall_s` into a SourceError (a reconnect).
    """

    def __init__(self, inner: Source, stall_s: float = 3.0):
        super().__init__(inner.spec)
        self.inner, self.stall_s = inner, stall_s
        self.live, self.kind, self.crop_hint = inner.live, inner.kind, inner.crop_hint
        self._frames: queue.Queue | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def open(self, resume_from: int = 0) -> "GrabberSource":
        self.inner.open(resume_from)
        self._size, self._fps = self.inner.size, self.inner.fps
        self._frames, self._stop = queue.Queue(), threading.Event()
        self._thread = threading.Thread(
            target=self._grab, args=(self._frames, self._stop), daemon=True, name=f"grab:{self.spec}"
        )
        self._thread.start()
        return self

    def _grab(self, frames: queue.Queue, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                frame = self.inner.read()
            except SourceError as error:
                frames.put(error)
                return
            frames.put(frame)
            if frame is None:
                return

    @property
    def backlog(self) -> int:
        return 0 if self._frames is None else self._frames.qsize()

    def read(self) -> SourceFrame | None:
        if self._frames is None:
            raise SourceError(f"{self.spec}: not open")
        try:
            item = self._frames.get(timeout=self.stall_s)
        except queue.Empty:
            raise SourceError(f"{self.spec}: no frame for {self.stall_s:g} s (camera stalled)") from None
        if isinstance(item, SourceError):
            raise item
        return item

    def close(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=self.stall_s + 2)
        self.inner.close()
        self._frames = None


# --- resilience ---------------------------------------------------------------------------------


@dataclass
class SourceEvent:
    t_monotonic_ns: int
    kind: str  # "opened" | "failed" | "retry" | "ended"
    message: str


class ReconnectingSource:
    """Keeps a source alive: on failure it reports, backs off (0.25 s doubling to 8 s) and reopens.

    `read(timeout_s)` returns a SourceFrame, or None when no frame came in time (source lost and being
    retried); `.ended` is True once a recording has played out. A recording reopens where it stopped, and
    gives up (`.gave_up` holds why) after RECORDING_TRIES failures in a row at the same frame.
    """

    def __init__(
        self,
        source: Source,
        on_event: Callable[[SourceEvent], None] | None = None,
        backoff_s: tuple[float, float] = (0.25, 8.0),
        max_failures: int | None = None,
        missing_timeout_s: float | None = None,
    ):
        self.source = source
        self.missing_timeout_s = missing_timeout_s
        self._missing_since_ns: int | None = None
        self.on_event = on_event or (lambda event: None)
        self.backoff_min_s, self.backoff_max_s = backoff_s
        self.max_failures = max_failures
        self.state = "starting"  # starting | running | lost | ended
        self.failures = 0
        self.reconnects = 0
        self.events: list[SourceEvent] = []
        self._delivered = 0
        self._retry_at_ns = 0
        self._backoff_s = self.backoff_min_s
        self._opened_once = False
        self.gave_up: str | None = None
        self._tries_here = 0  # failures in a row of a recording at frame `_delivered`
        self._failed_at = -1
        self._failed_fingerprint = None
        self._stable_since_ns = 0

    @property
    def ended(self) -> bool:
        return self.state == "ended"

    @property
    def size(self) -> tuple[int, int]:
        return self.source.size

    @property
    def fps(self) -> float:
        return self.source.fps

    def _event(self, kind: str, message: str) -> None:
        event = SourceEvent(time.monotonic_ns(), kind, message)
        self.events.append(event)
        self.on_event(event)

    def open(self, timeout_s: float | None = None) -> bool:
        """Try to open until it works or `timeout_s` passes; configuration errors are raised at once."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while self.state in ("starting", "lost"):
            if self._try_open():
                return True
            if deadline is not None and time.monotonic() >= deadline:
                return False
            time.sleep(max(0.0, min(self._retry_at_ns - time.monotonic_ns(), 1e9) / 1e9))
        return self.state == "running"

    def _try_open(self) -> bool:
        if time.monotonic_ns() < self._retry_at_ns:
            return False
        try:
            resume = 0 if self.source.live else self._delivered
            self.source.open(resume_from=resume)
        except SourceMissing as error:
            self._missing(str(error))
            return False
        except SourceError as error:
            self._failed(str(error))
            return False
        self._missing_since_ns = None
        if self._opened_once:
            self.reconnects += 1
        self._opened_once = True
        self.state = "running"
        self._backoff_s = self.backoff_min_s
        self._event("opened", self.source.describe())
        return True

    def _failed(self, message: str) -> None:
        self.failures += 1
        self.state = "lost"
        if not self.source.live:
            # A file still growing (being copied, written) is not damaged yet: only a stable one uses up tries.
            fingerprint, now_ns = self.source.fingerprint(), time.monotonic_ns()
            if fingerprint != self._failed_fingerprint:
                self._stable_since_ns = now_ns
            self._tries_here = self._tries_here + 1 if self._failed_at == self._delivered else 1
            self._failed_at, self._failed_fingerprint = self._delivered, fingerprint
            stable_s = (now_ns - self._stable_since_ns) / 1e9
            if self._tries_here >= RECORDING_TRIES and stable_s >= RECORDING_STABLE_S:
                self._give_up(
                    f"{message} ({self._tries_here} tries at frame {self._delivered}; the file is damaged there)"
                )
                return
        if self.max_failures is not None and self.failures > self.max_failures:
            self._give_up(f"giving up after {self.failures} failures: {message}")
            return
        self._retry_at_ns = time.monotonic_ns() + int(self._backoff_s * 1e9)
        self._event("failed", f"{message}; retrying in {self._backoff_s:.2f} s")
        self._backoff_s = min(self._backoff_s * 2, self.backoff_max_s)

    def _missing(self, message: str) -> None:
        """A recording not there yet: wait for it (with back-off) until missing_timeout_s has passed."""
        now_ns = time.monotonic_ns()
        self._missing_since_ns = self._missing_since_ns or now_ns
        waited_s = (now_ns - self._missing_since_ns) / 1e9
        if self.missing_timeout_s is not None and waited_s >= self.missing_timeout_s:
            self.failures += 1
            self._give_up(f"{message}; waited {waited_s:.1f} s for it to appear")
            return
        limit = "" if self.missing_timeout_s is None else f" (up to {self.missing_timeout_s:g} s)"
        self.failures += 1
        self.state = "lost"
        self._retry_at_ns = now_ns + int(self._backoff_s * 1e9)
        self._event("failed", f"{message}; waiting for it to appear{limit}; retrying in {self._backoff_s:.2f} s")
        self._backoff_s = min(self._backoff_s * 2, self.backoff_max_s)

    def _give_up(self, message: str) -> None:
        self.state, self.gave_up = "ended", message
        self._event("ended", message)

    def read(self, timeout_s: float = 0.5) -> SourceFrame | None:
        if self.state == "ended":
            return None
        if self.state != "running":
            wait_ns = self._retry_at_ns - time.monotonic_ns()
            if wait_ns > 0:
                time.sleep(min(wait_ns / 1e9, timeout_s))
                return None
            if not self._try_open():
                return None
        try:
            frame = self.source.read()
        except SourceError as error:
            self.source.close()
            self._failed(str(error))
            return None
        if frame is None:
            self.state = "ended"
            self._event("ended", f"{self.source.spec}: end of recording after {self._delivered} frames")
            return None
        self._delivered += 1
        self._tries_here = 0
        return frame

    def close(self) -> None:
        self.source.close()


# --- source specs -------------------------------------------------------------------------------


SOURCE_SPEC_HELP = (
    "cam:N (OpenCV device), a video file, rtsp://... (stream), images:DIR|GLOB, oak: or oak:MXID "
    "(OAK camera), oak-replay:FILE (depthai host replay, no device), synth:ACTOR_DIR[:SHOT]"
)


def open_source(
    spec: str, realtime: bool = True, fps: float | None = None, camera_size=None, rotate_deg: int = 0
) -> Source:
    """Build (not open) the source a --source spec names; unknown or impossible specs raise SourceConfigError.

    camera_size (w, h) asks a camera for that mode; rotate_deg turns every frame (a head-cam mounted on
    its side) before anything else sees it, so size, crop and recorded raw frames are all upright.
    """
    source = _build_source(str(spec), realtime, fps, camera_size)
    if source.live:
        source = GrabberSource(source)
    if rotate_deg:
        source = RotatedSource(source, rotate_deg)
    return source


def _build_source(spec: str, realtime: bool, fps: float | None, camera_size) -> Source:
    width, height = camera_size or (None, None)
    if spec.startswith("cam:"):
        try:
            index = int(spec[4:])
        except ValueError:
            raise SourceConfigError(f"--source {spec!r}: expected cam:N with a device index") from None
        return CameraSource(index, width, height, fps=fps)
    if spec.startswith(LIVE_URL_SCHEMES):
        return CameraSource(spec, width, height, fps=fps)
    if spec == "oak" or spec.startswith("oak:"):
        return OakSource(spec[4:] or None, width or OAK_DEFAULT_SIZE[0], height or OAK_DEFAULT_SIZE[1], fps or 30.0)
    if spec.startswith("oak-replay:"):
        return OakReplaySource(spec[len("oak-replay:") :], realtime=realtime, fps=fps)
    if spec.startswith("images:"):
        return FileSource(spec[len("images:") :], realtime=realtime, fps=fps)
    if spec.startswith("synth:"):
        rest = spec[len("synth:") :]
        actor_dir, shot = rest, None
        if not os.path.isdir(rest) and ":" in rest:
            actor_dir, shot = rest.rsplit(":", 1)
        if not os.path.isdir(actor_dir):
            raise SourceConfigError(f"--source {spec!r}: {actor_dir} is not an actor directory")
        return SynthShotSource(actor_dir, shot, realtime=realtime)
    if os.path.exists(spec) or any(ch in spec for ch in "*?["):
        return FileSource(spec, realtime=realtime, fps=fps)
    raise SourceConfigError(
        f"--source {spec!r}: no such file, and not a known source kind; expected {SOURCE_SPEC_HELP}"
    )

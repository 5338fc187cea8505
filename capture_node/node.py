"""The capture loop: source -> stamp -> the shared preprocess -> take (lossless) + solver (PUB/PUSH) + preview.

One thread reads the source and preprocesses; the take writer and the lossless pusher run on their own
threads, so neither a slow disk burst nor a slow solver ever holds up the camera. The order of duties
per frame is deliberate: record first (the footage is what cannot be redone), then publish.
Must never drop a frame it recorded from the take, and never let a publishing failure stop a recording.
"""

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from capture_node.crop import CropChoice, check_against_source, resolve_crop
from capture_node.publish import LivePublisher, LosslessPusher, PreviewPublisher
from capture_node.sources import ReconnectingSource, Source, SourceEvent, open_source
from capture_node.takes import TakeLayout
from capture_node.timing import FrameStamper, TimecodeSettings
from common.errors import ExitCode, FacecapError
from formats.preprocess import preprocess
from formats.take import TakeError, TakeWriter
from protocol import Frame
from protocol.sockets import FRAMES_ENDPOINT, LOSSLESS_FRAMES_ENDPOINT, PREVIEW_ENDPOINT

DEFAULT_PUBLISH = FRAMES_ENDPOINT
DEFAULT_PREVIEW = PREVIEW_ENDPOINT
DEFAULT_LOSSLESS = LOSSLESS_FRAMES_ENDPOINT


class CaptureError(FacecapError, RuntimeError):
    """The run stopped for a reason the operator must act on; `.counts` holds what was done until then.

    Exit status 3 (TAKE.md): a run that stopped part-way, most often on a full disk, whatever the cause,
    so a script running takes can tell "stopped, take closed" from a command it could not start.
    """

    exit_code = ExitCode.NO_SPACE

    def __init__(self, message: str, counts: "CaptureCounts | None" = None):
        super().__init__(message)
        self.counts = counts


@dataclass
class CaptureConfig:
    source: "str | Source"  # a --source spec, or a Source built by the caller
    realtime: bool = True
    fps: float | None = None  # override a source's rate (image sequences carry none)
    camera_size: tuple[int, int] | None = None  # (w, h) mode to ask a camera for
    rotate_deg: int = 0  # turn every source frame clockwise first (a camera mounted on its side)
    crop: str | None = None
    model: str | None = None
    actor: str | None = None
    out_hw: tuple[int, int] | None = None
    publish: str | None = DEFAULT_PUBLISH
    preview: str | None = DEFAULT_PREVIEW
    preview_hz: float = 5.0
    preview_width_px: int = 480
    lossless: str | None = None
    take: str | None = None
    raw: bool = False
    frames: int | None = None  # stop after this many frames (None: until the source ends or Ctrl-C)
    timecode: TimecodeSettings = field(default_factory=TimecodeSettings)
    heartbeat_s: float = 1.0
    drain_s: float = 10.0
    segment_frames: int = 900
    backoff_s: tuple[float, float] = (0.25, 8.0)
    max_source_failures: int | None = None
    source_wait_s: float | None = 30.0  # a recording still missing after this long is given up (cameras: never)
    curve: object = None  # protocol.curve.CurveServer: encrypt and authenticate every bound socket
    takes: object = None  # capture_node.takes.DayTakes: record takes on command instead of one --take
    subject: str | None = None  # the actor this head-cam serves (hdr.subj of every frame)


@dataclass
class CaptureCounts:
    captured: int = 0
    published: int = 0
    recorded: int = 0
    pushed: int = 0
    push_undelivered: int = 0
    previews: int = 0
    heartbeats: int = 0
    source_failures: int = 0
    reconnects: int = 0
    max_take_queue: int = 0
    elapsed_s: float = 0.0

    def line(self) -> str:
        parts = [f"captured {self.captured}", f"published {self.published}", f"recorded {self.recorded}"]
        if self.pushed or self.push_undelivered:
            parts.append(f"pushed {self.pushed}")
        if self.source_failures:
            parts.append(f"source failures {self.source_failures} (reconnects {self.reconnects})")
        return ", ".join(parts)


class CaptureNode:
    """Runs one capture session; `run()` returns the counts, or raises CaptureError with them attached."""

    def __init__(
        self,
        config: CaptureConfig,
        on_event: Callable[[str], None] | None = None,
        on_frame: Callable[[CaptureCounts], None] | None = None,
    ):
        self.config = config
        self.on_event = on_event or (lambda text: None)
        self.on_frame = on_frame or (lambda counts: None)
        self.counts = CaptureCounts()
        self.stop_event = threading.Event()
        self.stamper = FrameStamper(config.timecode, subject=config.subject)
        self.crop: CropChoice | None = None
        self.endpoints: dict[str, str] = {}
        self.ready = threading.Event()  # sockets bound (tests and launchers connect after this)
        self.take: TakeWriter | None = None
        self._last_queue_warning_s = -1e9

    def stop(self) -> None:
        self.stop_event.set()

    def _source_event(self, event: SourceEvent) -> None:
        self.on_event(f"source {event.kind}: {event.message}")

    def run(self) -> CaptureCounts:
        cfg, counts = self.config, self.counts
        live = preview = pusher = None
        if cfg.take and Path(cfg.take).exists() and any(Path(cfg.take).iterdir()):
            raise CaptureError(
                f"take {cfg.take}: directory exists and is not empty; a take is never overwritten, "
                f"choose a new take name",
                counts,
            )
        built = (
            cfg.source
            if not isinstance(cfg.source, str)
            else open_source(
                cfg.source, realtime=cfg.realtime, fps=cfg.fps, camera_size=cfg.camera_size, rotate_deg=cfg.rotate_deg
            )
        )
        source = ReconnectingSource(
            built,
            on_event=self._source_event,
            backoff_s=cfg.backoff_s,
            max_failures=cfg.max_source_failures,
            missing_timeout_s=cfg.source_wait_s,
        )
        t_start = time.monotonic()
        failure: Exception | None = None
        try:
            if cfg.publish:
                live = LivePublisher(cfg.publish, stream=self.stamper.stream, curve=cfg.curve)
                self.endpoints["publish"] = live.endpoint
            if cfg.preview:
                preview = PreviewPublisher(
                    cfg.preview,
                    stream=self.stamper.stream,
                    rate_hz=cfg.preview_hz,
                    max_width_px=cfg.preview_width_px,
                    curve=cfg.curve,
                )
                self.endpoints["preview"] = preview.endpoint
            if cfg.lossless:
                pusher = LosslessPusher(cfg.lossless, curve=cfg.curve)
                self.endpoints["lossless"] = pusher.endpoint
            self.ready.set()  # sockets are up: a viewer sees heartbeats even while the camera is missing
            if self.endpoints:  # at start, so an operator wiring up a solver or viewer sees where to connect
                self.on_event("sockets: " + ", ".join(f"{name} {ep}" for name, ep in self.endpoints.items()))
            self._wait_for_source(source, live, preview)
            if source.gave_up:
                raise CaptureError(f"source {built.spec} never delivered a frame: {source.gave_up}", counts)
            if source.ended or self.stop_event.is_set():
                raise CaptureError(f"source {built.spec} never delivered a frame", counts)
            source_size = tuple(source.size)
            try:
                self.stamper.use_source_rate(source.fps)
            except ValueError as error:
                raise CaptureError(f"timecode at the source's {source.fps:g} fps: {error}; give --tc-rate") from None
            self.crop = resolve_crop(cfg.crop, cfg.model, cfg.actor, source.source.crop_hint, cfg.out_hw)
            check_against_source(self.crop, source_size)
            crop = self.crop.crop
            crop_tuple = crop.as_tuple()
            self.on_event(f"crop {crop} from {self.crop.origin} -> {self.crop.out_hw[0]}x{self.crop.out_hw[1]} gray")
            take_name = None
            last_data_ns = time.monotonic_ns()
            while not self.stop_event.is_set() and (cfg.frames is None or counts.captured < cfg.frames):
                frame = source.read(timeout_s=min(0.25, cfg.heartbeat_s))
                counts.source_failures, counts.reconnects = source.failures, source.reconnects
                if frame is None:
                    if source.gave_up:
                        raise CaptureError(
                            f"source {built.spec} stopped after {counts.captured} frames: {source.gave_up}", counts
                        )
                    if source.ended:
                        break
                    if time.monotonic_ns() - last_data_ns >= cfg.heartbeat_s * 1e9:
                        self._heartbeat(live, preview, "source-lost" if source.state == "lost" else "idle")
                        last_data_ns = time.monotonic_ns()
                    continue
                if (frame.image.shape[1], frame.image.shape[0]) != source_size:
                    raise CaptureError(
                        f"source {built.spec} changed frame size to {frame.image.shape[1]}x"
                        f"{frame.image.shape[0]} (was {source_size[0]}x{source_size[1]}); the crop no "
                        f"longer applies, stopping",
                        counts,
                    )
                image = preprocess(frame.image, crop, self.crop.out_hw)
                header = self.stamper.stamp(frame.t_capture_ns, frame.t_wall_ns, frame.index)
                if cfg.takes is not None:
                    if cfg.takes.layout is None:
                        cfg.takes.set_layout(self._take_layout(source, frame, header.stream))
                    take_name = cfg.takes.recording_name
                if cfg.take and self.take is None:
                    self.take = self._open_take(source, frame, header.stream)
                    take_name = self.take.name
                    if pusher is not None:
                        pusher.attach_take(self.take)
                message = Frame(header, image, crop_tuple, source_size, take_name)
                counts.captured += 1
                if self.take is not None:
                    self.take.write(message, raw=frame.image if cfg.raw else None, source_index=frame.index)
                if cfg.takes is not None:
                    cfg.takes.write(message, raw=frame.image if cfg.raw else None, source_index=frame.index)
                if pusher is not None:
                    pusher.offer(message)
                if live is not None:
                    live.send(message)
                if preview is not None and preview.offer(header, frame.image, crop_tuple, source_size, take_name):
                    counts.previews = preview.sent
                self._update(live, pusher)
                last_data_ns = time.monotonic_ns()
                self._watch_take_queue(source.fps)
                self.on_frame(counts)
        except (TakeError, CaptureError) as error:
            failure = error
        finally:
            source.close()
            self._heartbeat(live, preview, "stopping")
            failure = self._finish(pusher, failure)
            for sock in (live, preview):
                if sock is not None:
                    sock.close()
            counts.elapsed_s = time.monotonic() - t_start
            self._update(live, pusher)
        if failure is not None:
            if isinstance(failure, CaptureError):
                failure.counts = counts
                raise failure
            raise CaptureError(str(failure), counts) from failure
        return counts

    def _wait_for_source(self, source: ReconnectingSource, live, preview) -> None:
        """Open the source, retrying with back-off; heartbeats say "source-lost" meanwhile."""
        while not self.stop_event.is_set():
            if source.open(timeout_s=self.config.heartbeat_s) or source.ended:
                break
            self._heartbeat(live, preview, "source-lost")
        self.counts.source_failures = source.failures

    def _open_take(self, source: ReconnectingSource, first, stream: int) -> TakeWriter:
        cfg = self.config
        raw_shape = first.image.shape if cfg.raw else None
        if cfg.raw and first.image.dtype.itemsize != 1:
            raise CaptureError(f"--raw records 8-bit frames; {source.source.spec} delivers {first.image.dtype}")
        meta = {
            "source": source.source.spec,
            "crop_origin": self.crop.origin,
            "timecode_mode": cfg.timecode.mode,
            "timecode_rate": "{}/{}".format(*self.stamper.settings.rate),
        }
        take = TakeWriter(
            cfg.take,
            crop=self.crop.crop.as_tuple(),
            source_size=source.size,
            fps=source.fps,
            image_hw=self.crop.out_hw,
            raw_shape=raw_shape,
            stream=stream,
            frames_per_segment=cfg.segment_frames,
            meta=meta,
        )
        self.on_event(f"recording take {take.dir}")
        return take

    def _take_layout(self, source: ReconnectingSource, first, stream: int):
        """What every take of a day-directory run records (capture_node.takes)."""
        cfg = self.config
        if cfg.raw and first.image.dtype.itemsize != 1:
            raise CaptureError(f"--raw records 8-bit frames; {source.source.spec} delivers {first.image.dtype}")
        return TakeLayout(
            crop=self.crop.crop.as_tuple(),
            source_size=tuple(source.size),
            fps=source.fps,
            image_hw=self.crop.out_hw,
            stream=stream,
            raw_shape=first.image.shape if cfg.raw else None,
            segment_frames=cfg.segment_frames,
            meta={
                "source": source.source.spec,
                "crop_origin": self.crop.origin,
                "timecode_mode": cfg.timecode.mode,
                "timecode_rate": "{}/{}".format(*self.stamper.settings.rate),
            },
        )

    def _watch_take_queue(self, fps: float) -> None:
        """Warn (every 5 s at most) when the disk falls behind: frames are still kept, but in memory."""
        if self.take is None or self.take.queue_depth <= max(2 * fps, 30):
            return
        now = time.monotonic()
        if now - self._last_queue_warning_s >= 5.0:
            self._last_queue_warning_s = now
            self.on_event(
                f"take writer is {self.take.queue_depth} frames behind: the disk is slower than the "
                f"camera; nothing is dropped, but memory use grows (record to a faster disk or drop --raw)"
            )

    def _heartbeat(self, live, preview, state: str) -> None:
        for publisher in (live, preview):
            if publisher is not None:
                publisher.heartbeat(state)
        self.counts.heartbeats += 1

    def _update(self, live, pusher) -> None:
        c = self.counts
        if live is not None:
            c.published = live.sent
        if self.take is not None:
            c.recorded = self.take.frames_recorded
            c.max_take_queue = self.take.max_queue_depth
        if pusher is not None:
            c.pushed = pusher.pushed
        if self.config.takes is not None:
            c.recorded = self.config.takes.frames_total

    def _finish(self, pusher, failure: Exception | None) -> Exception | None:
        """Close the take first (drain to disk), then let the pusher deliver the backlog."""
        if self.config.takes is not None:
            try:
                self.config.takes.close()
            except TakeError as error:
                failure = failure or error
        if self.take is not None:
            try:
                self.take.close()
                self.on_event(f"take {self.take.dir} closed: {self.take.frames_recorded} frames")
            except TakeError as error:
                failure = failure or error
            self.counts.recorded = self.take.frames_recorded
        if pusher is not None:
            left = pusher.close(self.config.drain_s)
            self.counts.pushed, self.counts.push_undelivered = pusher.pushed, left
            if left:
                self.on_event(
                    f"lossless: {left} frames not delivered within {self.config.drain_s:g} s "
                    f"(no solver pulling?){' - they are in the take' if self.take else ''}"
                )
            if pusher.error is not None:
                self.on_event(f"lossless pusher failed: {pusher.error}")
        return failure

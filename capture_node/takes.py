"""Takes on command: a capture node that runs all day records DAY_DIR/<slate>_<take>/ when told to.

The capture loop hands every frame to `DayTakes.write()`; control requests (capture_node.control, the OSC
remote, the viewer's keys) call `start()`, `stop()`, `circle()` and `state()` from their own threads.
Each take is a formats.take.TakeWriter (the crash-safe format of formats/TAKE.md); with a subject
(several head-cams on one day directory) it is DAY_DIR/<slate>_<take>/<subject>/. The take log
(capture_node.takelog) is saved when a take starts and again when it ends.
Must never hold up the capture loop on the disk (stop drains the take with the loop already writing to
nobody), never overwrite a take directory, and never let a failing take stop the node.
"""

import datetime as dt
import logging
import shutil
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from capture_node.takelog import ROWS_DIR, TakeLog, TakeRow, lock_name, take_dir_name
from common.ownership import OutputLock
from formats.take import RECORD_HEADER_BYTES, TakeError, TakeWriter
from protocol import Frame
from protocol.fields import check_token
from protocol.record import MAX_TAKE

log = logging.getLogger(__name__)

MIN_FREE_BYTES = 256 * 2**20  # refuse to start a take with less free space than this


@dataclass
class TakeLayout:
    """What every take of this run records: known once the source delivered its first frame."""

    crop: tuple[int, int, int, int]
    source_size: tuple[int, int]
    fps: float
    image_hw: tuple[int, int]
    stream: int
    raw_shape: tuple[int, ...] | None = None
    segment_frames: int = 900
    meta: dict = field(default_factory=dict)


@dataclass
class Outcome:
    """The answer to one control request: accepted or the refusal code (protocol.record.RECORD_CODES)."""

    code: str
    reason: str
    recording: bool
    row: TakeRow | None
    next_take: int

    @property
    def accepted(self) -> bool:
        return self.code == "ok"


class _Recording:
    def __init__(self, writer: TakeWriter, row: TakeRow):
        self.writer = writer
        self.row = row
        self.first_tc = None
        self.last_tc = None
        self.failed: str = ""


class DayTakes:
    """Takes of one capture node (one subject) in one day directory; thread-safe."""

    def __init__(
        self,
        day_dir,
        subject: str | None = None,
        model: str | None = None,
        source: str = "",
        min_free_bytes: int = MIN_FREE_BYTES,
        on_event: Callable[[str], None] | None = None,
    ):
        self.day_dir = Path(day_dir)
        self.day_dir.mkdir(parents=True, exist_ok=True)
        self.subject = None if subject is None else check_token(subject, "subject")
        self.model = model or ""
        self.source = source
        self.min_free_bytes = min_free_bytes
        self.on_event = on_event or log.info
        # One node per subject and day: a second one would interleave takes and rows with the first.
        self._lock = OutputLock(self.day_dir / ROWS_DIR, "capture-node run", lock_name=lock_name(self.subject))
        self._lock.acquire()
        self.log = TakeLog(self.day_dir, self.subject)
        for row in self.log.recover():
            self.on_event(f"take {row.directory}: {row.error}")
        self.layout: TakeLayout | None = None
        self._frame_lock = threading.Lock()  # the capture thread's write path
        self._control_lock = threading.Lock()  # one control request at a time
        self._current: _Recording | None = None
        self._last: TakeRow | None = self.log.rows[-1] if self.log.rows else None
        self._finished_frames = 0

    # --- the capture loop's side --------------------------------------------------------------

    def set_layout(self, layout: TakeLayout) -> None:
        self.layout = layout

    @property
    def recording_name(self) -> str | None:
        current = self._current
        return None if current is None else current.writer.name

    @property
    def recording(self) -> bool:
        return self._current is not None

    def write(self, frame: Frame, raw: np.ndarray | None = None, source_index: int | None = None) -> None:
        """Record one frame into the take being recorded, if any. Never raises: a failing take is ended."""
        with self._frame_lock:
            current = self._current
            if current is None or current.failed:
                return
            try:
                current.writer.write(frame, raw=raw, source_index=source_index)
            except TakeError as error:
                current.failed = str(error)
                self.on_event(f"take {current.row.directory} failed: {error}; the node carries on, start a new take")
                return
            if current.first_tc is None:
                current.first_tc = frame.header.timecode
            current.last_tc = frame.header.timecode

    @property
    def bytes_per_s(self) -> float | None:
        """What a take writes per second: records (header + image, + raw) at the source's frame rate."""
        lay = self.layout
        if lay is None:
            return None
        per_frame = RECORD_HEADER_BYTES + int(np.prod(lay.image_hw))
        if lay.raw_shape is not None:
            per_frame += RECORD_HEADER_BYTES + int(np.prod(lay.raw_shape))
        return per_frame * lay.fps

    def disk_free_bytes(self) -> int:
        return shutil.disk_usage(self.day_dir).free

    @property
    def frames_total(self) -> int:
        """Frames recorded by this node run, every take together (the capture counts' "recorded")."""
        return self._finished_frames + self.frames

    @property
    def frames(self) -> int:
        current = self._current
        return 0 if current is None else current.writer.frames_recorded

    # --- control requests ---------------------------------------------------------------------

    def next_take(self, slate: str) -> int:
        """One more than the highest take of this slate in the log or on disk (of this subject)."""
        numbers = [r.take for r in self.log.rows if r.slate == slate]
        prefix = f"{slate}_"
        for path in self.day_dir.glob(f"{prefix}*"):
            tail = path.name[len(prefix) :]
            if tail.isdigit() and (self.subject is None or (path / self.subject).exists()):
                numbers.append(int(tail))
        return min(max(numbers, default=0) + 1, MAX_TAKE)

    def _outcome(self, code: str, reason: str, row: TakeRow | None) -> Outcome:
        row = row if row is not None else self._last
        slate = row.slate if row is not None else None
        return Outcome(code, reason, self._current is not None, row, self.next_take(slate) if slate else 1)

    def _live_row(self) -> TakeRow:
        current = self._current
        return replace(
            current.row,
            frames=current.writer.frames_recorded,
            tc_start=str(current.first_tc) if current.first_tc else "",
        )

    def start(self, slate: str, take: int | None = None, description: str | None = None) -> Outcome:
        slate = check_token(slate, "slate")
        with self._control_lock:
            if self._current is not None:
                live = self._live_row()
                return self._outcome(
                    "already-recording",
                    f"take {live.directory} is recording ({live.frames} frames); stop it first",
                    live,
                )
            if self.layout is None:
                return self._outcome("no-source", "no frames have arrived from the source yet", None)
            take = self.next_take(slate) if take is None else int(take)
            if not 1 <= take <= MAX_TAKE:
                return self._outcome("failed", f"take number {take}: expected 1..{MAX_TAKE}", None)
            name = take_dir_name(slate, take)
            directory = name if self.subject is None else f"{name}/{self.subject}"
            path = self.day_dir / directory
            if path.exists() or self.log.find(slate, take) is not None:
                return self._outcome(
                    "take-exists",
                    f"{path} already exists: a take is never overwritten; next free take is {self.next_take(slate)}",
                    self.log.find(slate, take),
                )
            free = shutil.disk_usage(self.day_dir).free
            if free < self.min_free_bytes:
                return self._outcome(
                    "disk-full",
                    f"{self.day_dir}: {free / 2**20:.0f} MiB free, below the {self.min_free_bytes / 2**20:.0f} MiB "
                    f"a take needs to start; free space or record to another disk",
                    None,
                )
            lay = self.layout
            meta = {**lay.meta, "slate": slate, "take": take, "subject": self.subject, "description": description}
            try:
                writer = TakeWriter(
                    path,
                    crop=lay.crop,
                    source_size=lay.source_size,
                    fps=lay.fps,
                    image_hw=lay.image_hw,
                    raw_shape=lay.raw_shape,
                    name=name,
                    stream=lay.stream,
                    frames_per_segment=lay.segment_frames,
                    meta=meta,
                )
            except TakeError as error:
                return self._outcome("failed", str(error), None)
            row = TakeRow(
                slate=slate,
                take=take,
                subject=self.subject or "",
                directory=directory,
                state="recording",
                tc_start="",
                tc_end="",
                frames=0,
                duration_s=0.0,
                fps=lay.fps,
                circled=False,
                description=description or "",
                model=self.model,
                crop=",".join(str(v) for v in lay.crop),
                source=self.source,
                started_utc=dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds"),
            )
            self.log.put(row)  # listed before the first frame, so a crash mid-take still shows up in the log
            with self._frame_lock:
                self._current = _Recording(writer, row)
            self._last = row
            self.on_event(f"recording take {directory}")
            return self._outcome("ok", "", row)

    def stop(self) -> Outcome:
        """Close the take (every frame on disk, fsynced) before answering."""
        with self._control_lock:
            if self._current is None:
                return self._outcome("not-recording", "no take is recording", None)
            row = self._finish()
            if row.state == "failed":
                return self._outcome("failed", row.error, row)
            return self._outcome("ok", "", row)

    def _finish(self) -> TakeRow:
        with self._frame_lock:  # from here the capture loop writes to nobody; the drain below never holds it up
            current, self._current = self._current, None
        error = current.failed
        try:
            manifest = current.writer.close()
            frames = manifest["frame_count"]
        except TakeError as failure:
            error = error or str(failure)
            frames = current.writer.frames_recorded
        fps = self.layout.fps
        row = replace(
            current.row,
            state="failed" if error else "closed",
            error=error,
            frames=frames,
            tc_start=str(current.first_tc) if current.first_tc else "",
            tc_end=str(current.last_tc) if current.last_tc else "",
            duration_s=round(frames / fps, 3) if fps else 0.0,
        )
        self._finished_frames += frames
        self.log.put(row)
        self._last = row
        self.on_event(f"take {row.directory} {row.state}: {frames} frames, {row.tc_start} - {row.tc_end}")
        return row

    def state(self) -> Outcome:
        with self._control_lock:
            return self._outcome("ok", "", self._live_row() if self._current is not None else None)

    def circle(self, slate: str, take: int, circled: bool = True) -> Outcome:
        with self._control_lock:
            row = self.log.find(slate, take)
            if row is None:
                return self._outcome("no-such-take", f"no take {take_dir_name(slate, take)} in {self.day_dir}", None)
            row = replace(row, circled=bool(circled))
            self.log.put(row)
            if self._current is not None and (self._current.row.slate, self._current.row.take) == (slate, take):
                self._current.row = row
            if self._last is not None and (self._last.slate, self._last.take) == (slate, take):
                self._last = row
            return self._outcome("ok", "", self._live_row() if self._current is not None else row)

    def circle_last(self, circled: bool = True) -> Outcome:
        last = self._last
        if last is None:
            return self._outcome("no-such-take", "no take recorded yet", None)
        return self.circle(last.slate, last.take, circled)

    def close(self) -> TakeRow | None:
        """The node is stopping: close the take being recorded, if any, and let another node have the day."""
        with self._control_lock:
            try:
                return self._finish() if self._current is not None else None
            finally:
                self._lock.release()

    def summary(self) -> dict:
        row = self._live_row() if self._current is not None else self._last
        return {"recording": self.recording, "take": None if row is None else asdict(row)}

"""Takes: the lossless, crash-safe recording of every preprocessed frame (and optionally the raw source).
The byte layout is specified in formats/TAKE.md.

The footage is the one thing that cannot be recaptured, so the format is built to survive kill -9 and
power loss with at most the last frames of the open segment lost:

    TAKE/manifest.json        rewritten atomically (temp + fsync + rename) at every segment change
    TAKE/frames-000000.seg    append-only: a 64-byte segment header, then fixed-size records
    TAKE/raw-000000.seg       the same for the raw source frames, when recorded

Each record is a 64-byte header (magic, payload length, seq, capture/wall time, source index, timecode,
CRC32 over header and payload) followed by the image bytes. Every record is handed to the OS as soon as
it is written (a killed process loses nothing the OS has), segments are fsynced periodically and at
close, and a reader stops cleanly at a torn tail. Writing happens on its own thread behind an unbounded
queue so a slow network or solver never costs a frame; a full disk stops the take with a clear error and
truncates the open segment back to its last whole record.

Must never drop or reorder a frame it accepted, and never rewrite a record once written.
"""

import errno
import json
import os
import queue
import struct
import threading
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.atomic import atomic_write, fsync_dir
from common.errors import ExitCode, FacecapError
from protocol import Frame, Header, Timecode

FORMAT = "facecap-take"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
# Space held back from the first byte of a take, released when the disk fills, so the final manifest
# (state "failed", the error, the last segment's count) can still be written on a full disk.
RESERVE = ".reserve"
RESERVE_BYTES = 64 * 1024
SEGMENT_MAGIC = b"FCTAKSEG"
RECORD_MAGIC = b"FCR1"
# segment header: magic, version, kind (0 frames, 1 raw), segment index, height, width, channels, payload bytes
_SEGMENT_HEADER = struct.Struct("<8sHHIIIII")
SEGMENT_HEADER_BYTES = 64
# record header: magic, payload bytes, seq, t_capture_ns, t_wall_ns, source index,
# timecode h m s f, rate num, rate den, drop-frame, has-timecode, then the CRC32 last
_RECORD_HEAD = struct.Struct("<4sIQqqQBBBBIIBB")
_CRC = struct.Struct("<I")
RECORD_HEADER_BYTES = 64
_RECORD_PAD = RECORD_HEADER_BYTES - _RECORD_HEAD.size - _CRC.size
KINDS = {"frames": 0, "raw": 1}


class TakeError(FacecapError, RuntimeError):
    """A take cannot be written or read; the message names the take, the file and what to do."""


class DiskFullError(TakeError):
    """The disk filled up while recording; everything before the failing record is intact."""

    exit_code = ExitCode.NO_SPACE


def segment_name(kind: str, index: int) -> str:
    return f"{kind}-{index:06d}.seg"


def _pack_record(header: Header, source_index: int, payload) -> tuple[bytes, memoryview]:
    """(64-byte record header, payload view): written together by one writev, never concatenated,
    so a raw 1200x1600 BGR frame (5.8 MB) is not copied on its way to disk."""
    payload = memoryview(payload).cast("B")
    tc = header.timecode
    tc_fields = (
        (tc.hours, tc.minutes, tc.seconds, tc.frames, tc.rate_num, tc.rate_den, int(tc.drop_frame), 1)
        if tc is not None
        else (0, 0, 0, 0, 1, 1, 0, 0)
    )
    head = _RECORD_HEAD.pack(
        RECORD_MAGIC, len(payload), header.seq, header.t_capture_ns, header.t_wall_ns, source_index, *tc_fields
    )
    head += b"\0" * _RECORD_PAD
    crc = zlib.crc32(payload, zlib.crc32(head))
    return head + _CRC.pack(crc), payload


def _unpack_record(blob: bytes, payload_bytes: int) -> tuple[Header, int, bytes] | None:
    """None when the record is torn or corrupt (wrong magic, wrong length, CRC mismatch)."""
    if len(blob) < RECORD_HEADER_BYTES + payload_bytes:
        return None
    head = blob[: RECORD_HEADER_BYTES - _CRC.size]
    fields = _RECORD_HEAD.unpack_from(head)
    if fields[0] != RECORD_MAGIC or fields[1] != payload_bytes:
        return None
    payload = blob[RECORD_HEADER_BYTES : RECORD_HEADER_BYTES + payload_bytes]
    (crc,) = _CRC.unpack_from(blob, RECORD_HEADER_BYTES - _CRC.size)
    if zlib.crc32(payload, zlib.crc32(head)) != crc:
        return None
    _, _, seq, t_cap, t_wall, source_index, h, m, s, f, num, den, df, has_tc = fields
    timecode = Timecode(h, m, s, f, num, den, bool(df)) if has_tc else None
    return Header(stream=0, seq=seq, t_capture_ns=t_cap, t_wall_ns=t_wall, timecode=timecode), source_index, payload


def _write_all(fd: int, parts) -> None:
    """Write every byte of `parts` (buffers, in order); a short write continues where it stopped."""
    views = [memoryview(p).cast("B") for p in parts]
    while views:
        written = os.writev(fd, views)
        if written <= 0:  # a regular file reports a full disk as a short write, then ENOSPC
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        while views and written >= len(views[0]):
            written -= len(views[0])
            views.pop(0)
        if views and written:
            views[0] = views[0][written:]


def _check_segment_header(path: Path, f, kind: str, payload_bytes: int) -> None:
    head = f.read(SEGMENT_HEADER_BYTES)
    if len(head) < _SEGMENT_HEADER.size:
        raise TakeError(f"{path}: segment header missing ({len(head)} bytes)")
    magic, version, kind_code, _, _, _, _, payload = _SEGMENT_HEADER.unpack_from(head)
    if magic != SEGMENT_MAGIC or version != FORMAT_VERSION or kind_code != KINDS[kind] or payload != payload_bytes:
        raise TakeError(
            f"{path}: segment header does not match the manifest (magic {magic!r}, version {version}, "
            f"kind {kind_code}, record payload {payload} bytes; expected {payload_bytes})"
        )


def _write_json_atomic(path: Path, obj: dict) -> None:
    with atomic_write(path, "w") as f:
        json.dump(obj, f, indent=1)


@dataclass
class _Stream:
    """One kind of record (preprocessed frames or raw source) and its open segment."""

    kind: str
    shape: tuple[int, ...]  # (H, W) or (H, W, C)
    segments: list[dict]
    file: object = None
    frames_in_segment: int = 0
    last_fsync_s: float = 0.0
    unsynced: bool = False  # records written since the last fsync

    @property
    def payload_bytes(self) -> int:
        return int(np.prod(self.shape))

    @property
    def record_bytes(self) -> int:
        return RECORD_HEADER_BYTES + self.payload_bytes


class TakeWriter:
    """Records a take on a background thread. `write()` never blocks on the disk and never drops.

        writer = TakeWriter("takes/T001", crop=(x, y, w, h), source_size=(w, h), fps=30.0, image_hw=(240, 320))
        writer.write(frame)            # protocol.Frame with the preprocessed image; raw=source_bgr optional
        writer.close()                 # drains the queue, fsyncs, marks the manifest closed

    `write()` keeps a reference to the arrays until they are on disk: never modify them afterwards.
    Errors from the writer thread (disk full, I/O error) are raised by the next `write()` and by `close()`.
    """

    def __init__(
        self,
        take_dir,
        *,
        crop,
        source_size,
        fps: float,
        image_hw,
        raw_shape=None,
        name: str | None = None,
        stream: int = 0,
        frames_per_segment: int = 900,
        fsync_interval_s: float = 1.0,
        meta: dict | None = None,
    ):
        self.dir = Path(take_dir)
        if (self.dir / MANIFEST).exists() or (self.dir.exists() and any(self.dir.iterdir())):
            raise TakeError(
                f"take {self.dir}: directory exists and is not empty; a take is never overwritten, "
                f"choose a new take name"
            )
        if frames_per_segment < 1:
            raise ValueError("frames_per_segment must be >= 1")
        self.dir.mkdir(parents=True, exist_ok=True)
        self.name = name or self.dir.name
        self.frames_per_segment = int(frames_per_segment)
        self.fsync_interval_s = float(fsync_interval_s)
        self._streams = {"frames": _Stream("frames", tuple(int(v) for v in image_hw), [])}
        if raw_shape is not None:
            self._streams["raw"] = _Stream("raw", tuple(int(v) for v in raw_shape), [])
        self._manifest = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "name": self.name,
            "state": "recording",
            "error": None,
            "created_wall_ns": time.time_ns(),
            "closed_wall_ns": None,
            "stream": int(stream),
            "crop": [int(v) for v in crop],
            "source_size": [int(v) for v in source_size],
            "fps": float(fps),
            "image_hw": list(self._streams["frames"].shape),
            "raw_shape": None if raw_shape is None else list(self._streams["raw"].shape),
            "frames_per_segment": self.frames_per_segment,
            "frame_count": 0,
            "first_seq": None,
            "last_seq": None,
            "meta": dict(meta or {}),
            "segments": {"frames": [], "raw": []},
        }
        self._manifest["segments"] = {k: s.segments for k, s in self._streams.items()}
        try:
            with open(self.dir / RESERVE, "wb") as f:
                f.write(b"\0" * RESERVE_BYTES)
                os.fsync(f.fileno())
            _write_json_atomic(self.dir / MANIFEST, self._manifest)
        except OSError as error:
            raise TakeError(f"take {self.dir}: cannot start recording: {error}") from None
        self._queue: queue.Queue = queue.Queue()  # unbounded: the disk is the limit, never the network
        self._lock = threading.Condition()
        self._recorded = 0
        self._error: TakeError | None = None
        self._closed = False
        self.max_queue_depth = 0
        self._thread = threading.Thread(target=self._run, name=f"take-writer:{self.name}", daemon=True)
        self._thread.start()

    # --- producer side ----------------------------------------------------------------------------

    @property
    def frames_recorded(self) -> int:
        """Records handed to the OS (survive a kill of this process)."""
        return self._recorded

    @property
    def queue_depth(self) -> int:
        return self._queue.qsize()

    @property
    def error(self) -> TakeError | None:
        return self._error

    def write(self, frame: Frame, raw: np.ndarray | None = None, source_index: int | None = None) -> None:
        if self._error is not None:
            raise self._error
        if self._closed:
            raise TakeError(f"take {self.dir}: write after close")
        image = np.ascontiguousarray(frame.image)
        if image.shape != self._streams["frames"].shape or image.dtype != np.uint8:
            raise TakeError(
                f"take {self.dir}: frame seq {frame.header.seq} has image {image.dtype}{list(image.shape)}, "
                f"expected uint8{list(self._streams['frames'].shape)}"
            )
        if ("raw" in self._streams) != (raw is not None):
            raise TakeError(
                f"take {self.dir}: raw source frames are {'' if 'raw' in self._streams else 'not '}"
                f"recorded in this take; pass raw= {'always' if 'raw' in self._streams else 'never'}"
            )
        if raw is not None:
            raw = np.ascontiguousarray(raw)
            if raw.shape != self._streams["raw"].shape or raw.dtype != np.uint8:
                raise TakeError(
                    f"take {self.dir}: raw frame seq {frame.header.seq} is {raw.dtype}{list(raw.shape)}, "
                    f"expected uint8{list(self._streams['raw'].shape)}"
                )
        index = frame.header.seq if source_index is None else source_index
        self._queue.put((frame.header, index, image, raw))
        self.max_queue_depth = max(self.max_queue_depth, self._queue.qsize())

    def wait_recorded(self, count: int, timeout_s: float | None = None) -> bool:
        """Block until at least `count` records are on disk (or the writer failed/closed)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._lock:
            while self._recorded < count and self._error is None and self._thread.is_alive():
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return False
                self._lock.wait(remaining if remaining is not None else 0.5)
            return self._recorded >= count

    def read_recorded(self, index: int) -> Frame:
        """Read back record `index` (0-based in this take) from disk: the disk-backed queue of the lossless pusher."""
        if index >= self._recorded:
            raise IndexError(f"record {index} not recorded yet ({self._recorded} so far)")
        return _read_frame_at(self.dir, self._manifest, index)

    def close(self, timeout_s: float | None = None) -> dict:
        """Drain every queued frame to disk, fsync, mark the take closed; returns the manifest."""
        if not self._closed:
            self._closed = True
            self._queue.put(None)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise TakeError(f"take {self.dir}: writer still draining {self._queue.qsize()} frames after {timeout_s} s")
        if self._error is not None:
            raise self._error
        return dict(self._manifest)

    # --- writer thread ----------------------------------------------------------------------------

    def _run(self) -> None:
        try:
            while True:
                try:
                    item = self._queue.get(timeout=self.fsync_interval_s)
                except queue.Empty:
                    self._fsync_due(force=True)  # the source paused: make what we have durable now
                    continue
                if item is None:
                    break
                header, source_index, image, raw = item
                self._append("frames", header, source_index, image)
                if raw is not None:
                    self._append("raw", header, source_index, raw)
                with self._lock:
                    m = self._manifest
                    m["frame_count"] += 1
                    m["first_seq"] = header.seq if m["first_seq"] is None else m["first_seq"]
                    m["last_seq"] = header.seq
                    self._recorded += 1
                    self._lock.notify_all()
                self._fsync_due()
            for s in self._streams.values():
                self._close_segment(s)
            self._manifest["state"] = "closed"
            self._manifest["closed_wall_ns"] = time.time_ns()
            _write_json_atomic(self.dir / MANIFEST, self._manifest)
            (self.dir / RESERVE).unlink(missing_ok=True)
        except Exception as error:  # OSError mostly; anything else must still end the take cleanly
            self._fail(error)
        finally:
            with self._lock:
                self._lock.notify_all()

    def _fsync_due(self, force: bool = False) -> None:
        now = time.monotonic()
        for s in self._streams.values():
            if s.file is not None and s.unsynced and (force or now - s.last_fsync_s >= self.fsync_interval_s):
                os.fsync(s.file.fileno())
                s.last_fsync_s, s.unsynced = now, False

    def _append(self, kind: str, header: Header, source_index: int, image: np.ndarray) -> None:
        s = self._streams[kind]
        if s.file is None or s.frames_in_segment >= self.frames_per_segment:
            self._close_segment(s)
            self._open_segment(s)
        record = _pack_record(header, source_index, image)
        start = s.file.tell()
        try:
            _write_all(s.file.fileno(), record)  # unbuffered: a killed process loses nothing already written
        except OSError:
            self._truncate_to(s, start)
            raise
        s.frames_in_segment += 1
        s.unsynced = True
        s.segments[-1]["frames"] = s.frames_in_segment
        s.segments[-1]["last_seq"] = header.seq
        if s.segments[-1]["first_seq"] is None:
            s.segments[-1]["first_seq"] = header.seq

    def _open_segment(self, s: _Stream) -> None:
        index = len(s.segments)
        name = segment_name(s.kind, index)
        s.segments.append({"file": name, "frames": 0, "first_seq": None, "last_seq": None, "closed": False})
        # The manifest names the segment before the file exists, so a reader after a crash always finds it.
        _write_json_atomic(self.dir / MANIFEST, self._manifest)
        h, w, c = (*s.shape, 1)[:3]
        head = _SEGMENT_HEADER.pack(SEGMENT_MAGIC, FORMAT_VERSION, KINDS[s.kind], index, h, w, c, s.payload_bytes)
        s.file = open(self.dir / name, "xb", buffering=0)
        _write_all(s.file.fileno(), [head + b"\0" * (SEGMENT_HEADER_BYTES - len(head))])
        s.frames_in_segment = 0
        s.last_fsync_s = time.monotonic()
        fsync_dir(self.dir)

    def _close_segment(self, s: _Stream) -> None:
        if s.file is None:
            return
        os.fsync(s.file.fileno())
        s.file.close()
        s.file = None
        s.segments[-1]["closed"] = True
        _write_json_atomic(self.dir / MANIFEST, self._manifest)

    def _truncate_to(self, s: _Stream, size: int) -> None:
        try:
            os.ftruncate(s.file.fileno(), size)
            s.file.seek(size)
            os.fsync(s.file.fileno())
        except OSError:
            pass  # the reader drops a torn tail anyway

    def _fail(self, error: Exception) -> None:
        recorded = self._recorded
        if getattr(error, "errno", None) == errno.ENOSPC:
            problem = DiskFullError(
                f"take {self.dir}: disk full after {recorded} frames ({error.strerror}); "
                f"recording stopped, the {recorded} frames recorded so far are intact. "
                f"Free space or record to another disk."
            )
        else:
            problem = TakeError(
                f"take {self.dir}: write failed after {recorded} frames: {error}; the frames recorded so far are intact"
            )
        self._manifest["state"] = "failed"
        self._manifest["error"] = str(problem)
        for s in self._streams.values():
            if s.file is not None:
                try:
                    s.file.close()
                except OSError:
                    pass
                s.file = None
        try:
            (self.dir / RESERVE).unlink(missing_ok=True)
            _write_json_atomic(self.dir / MANIFEST, self._manifest)
        except OSError:
            pass  # no room even for the manifest: the previous one still lists every segment
        with self._lock:
            self._error = problem
            self._lock.notify_all()


# --- reading ----------------------------------------------------------------------------------------


def _read_frame_at(take_dir: Path, manifest: dict, index: int, kind: str = "frames") -> Frame:
    per = manifest["frames_per_segment"]
    shape = tuple(manifest["image_hw"] if kind == "frames" else manifest["raw_shape"])
    payload_bytes = int(np.prod(shape))
    record_bytes = RECORD_HEADER_BYTES + payload_bytes
    seg, k = divmod(index, per)
    path = take_dir / segment_name(kind, seg)
    with open(path, "rb") as f:
        f.seek(SEGMENT_HEADER_BYTES + k * record_bytes)
        blob = f.read(record_bytes)
    parsed = _unpack_record(blob, payload_bytes)
    if parsed is None:
        raise TakeError(f"take {take_dir}: {path.name} record {k} (take frame {index}) is corrupt or missing")
    header, _, payload = parsed
    header.stream = manifest.get("stream", 0)
    image = np.frombuffer(payload, np.uint8).reshape(shape)
    return Frame(header, image, tuple(manifest["crop"]), tuple(manifest["source_size"]), manifest["name"])


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _check_manifest_types(path: Path, manifest: dict) -> None:
    """Every field the reader uses, of the type it uses it as: a wrong one is named, not a traceback later."""
    shapes = {"crop": 4, "source_size": 2, "image_hw": 2}
    for key, length in shapes.items():
        value = manifest[key]
        if not isinstance(value, list) or len(value) != length or not all(_is_int(v) and v >= 0 for v in value):
            raise TakeError(f"{path}: field {key!r}: expected {length} non-negative integers, got {value!r}")
    if manifest.get("raw_shape") is not None:
        raw = manifest["raw_shape"]
        if not isinstance(raw, list) or not all(_is_int(v) and v > 0 for v in raw):
            raise TakeError(f"{path}: field 'raw_shape': expected a list of positive integers, got {raw!r}")
    if isinstance(manifest["fps"], bool) or not isinstance(manifest["fps"], int | float) or manifest["fps"] <= 0:
        raise TakeError(f"{path}: field 'fps': expected a positive number, got {manifest['fps']!r}")
    if not _is_int(manifest["frames_per_segment"]) or manifest["frames_per_segment"] < 1:
        raise TakeError(f"{path}: field 'frames_per_segment': expected a positive integer")
    segments = manifest["segments"]
    if not isinstance(segments, dict):
        raise TakeError(f"{path}: field 'segments': expected a table of segment lists, got {segments!r}")
    for kind, listed in segments.items():
        if not isinstance(listed, list):
            raise TakeError(f"{path}: field 'segments.{kind}': expected a list of segments")
        for i, seg in enumerate(listed):
            ok = isinstance(seg, dict) and isinstance(seg.get("file"), str) and "/" not in seg["file"]
            if not ok or not _is_int(seg.get("frames", 0)) or not isinstance(seg.get("closed", False), bool):
                raise TakeError(
                    f"{path}: field 'segments.{kind}[{i}]': expected {{file: NAME, frames: N, closed: true|false}}, "
                    f"got {seg!r}"
                )


class TakeReader:
    """Reads a take, closed or cut short by a crash: iterate for protocol.Frame in recording order.

    `.frame_count`, `.crop` (x, y, w, h), `.source_size` (w, h), `.fps`, `.image_hw`, `.state`
    ("closed" | "recording" = the writer never finished | "failed"), `.problems` (what was dropped and why),
    `.has_raw`, `read(i)`, `iter_raw()`.
    """

    def __init__(self, take_dir):
        self.dir = Path(take_dir)
        path = self.dir / MANIFEST
        try:
            manifest = json.loads(path.read_text())
        except FileNotFoundError:
            raise TakeError(f"{path}: no manifest; is {self.dir} a take recorded by capture-node?") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise TakeError(f"{path}: not valid JSON ({error})") from None
        if not isinstance(manifest, dict):
            raise TakeError(f"{path}: expected a JSON object (the take manifest), got a {type(manifest).__name__}")
        if manifest.get("format") != FORMAT:
            raise TakeError(f"{path}: field 'format' is {manifest.get('format')!r}, expected {FORMAT!r}")
        if manifest.get("version") != FORMAT_VERSION:
            raise TakeError(
                f"{path}: field 'version' is {manifest.get('version')!r}; this reader reads version {FORMAT_VERSION}"
            )
        for key in ("crop", "source_size", "fps", "image_hw", "frames_per_segment", "segments", "name"):
            if key not in manifest:
                raise TakeError(f"{path}: field {key!r} missing")
        _check_manifest_types(path, manifest)
        self.manifest = manifest
        self.problems: list[str] = []
        self._counts = {kind: self._count(kind) for kind in ("frames", "raw") if self._has(kind)}

    def _has(self, kind: str) -> bool:
        return kind == "frames" or self.manifest.get("raw_shape") is not None

    def _count(self, kind: str) -> int:
        """Whole records per stream. Closed segments are trusted to the manifest's count (their CRCs are
        checked while reading); the open segment of an unfinished take is scanned up to its first bad record."""
        shape = self.manifest["image_hw"] if kind == "frames" else self.manifest["raw_shape"]
        payload_bytes = int(np.prod(shape))
        record_bytes = RECORD_HEADER_BYTES + payload_bytes
        total = 0
        segments = self.manifest["segments"].get(kind, [])
        for i, seg in enumerate(segments):
            path = self.dir / seg["file"]
            if seg.get("closed") and not path.is_file():
                raise TakeError(
                    f"{path}: segment missing; {MANIFEST} lists it with {seg['frames']} frames (an incomplete copy?)"
                )
            if seg.get("closed"):
                if i != len(segments) - 1 and seg["frames"] != self.manifest["frames_per_segment"]:
                    raise TakeError(
                        f"{path}: closed segment holds {seg['frames']} frames, expected "
                        f"{self.manifest['frames_per_segment']}"
                    )
                total += seg["frames"]
                continue
            if i != len(segments) - 1:
                raise TakeError(f"{self.dir / MANIFEST}: segment {seg['file']} is open but not the last one")
            total += self._scan_open(path, payload_bytes, record_bytes)
        return total

    def _scan_open(self, path: Path, payload_bytes: int, record_bytes: int) -> int:
        if not path.exists():
            return 0  # crashed between naming the segment and creating it
        size = path.stat().st_size
        good = 0
        if size < SEGMENT_HEADER_BYTES:
            self.problems.append(f"{path.name}: only {size} bytes, the segment header was never completed; dropped")
            return 0
        with open(path, "rb") as f:
            _check_segment_header(path, f, "raw" if path.name.startswith("raw") else "frames", payload_bytes)
            while True:
                blob = f.read(record_bytes)
                if len(blob) < record_bytes or _unpack_record(blob, payload_bytes) is None:
                    break
                good += 1
        end = SEGMENT_HEADER_BYTES + good * record_bytes
        if size > end:
            self.problems.append(
                f"{path.name}: {size - end} bytes after record {good} are a torn or corrupt "
                f"tail (the take was not closed); dropped"
            )
        return good

    @property
    def name(self) -> str:
        return self.manifest["name"]

    @property
    def state(self) -> str:
        return self.manifest.get("state", "recording")

    @property
    def frame_count(self) -> int:
        # Raw and preprocessed records are written as a pair; a crash can leave one stream a frame ahead.
        return min(self._counts.values())

    def __len__(self) -> int:
        return self.frame_count

    @property
    def crop(self) -> tuple[int, int, int, int]:
        return tuple(self.manifest["crop"])

    @property
    def source_size(self) -> tuple[int, int]:
        return tuple(self.manifest["source_size"])

    @property
    def fps(self) -> float:
        return float(self.manifest["fps"])

    @property
    def image_hw(self) -> tuple[int, int]:
        return tuple(self.manifest["image_hw"])

    @property
    def has_raw(self) -> bool:
        return "raw" in self._counts

    def read(self, index: int, kind: str = "frames") -> Frame:
        if not 0 <= index < self.frame_count:
            raise IndexError(f"take {self.dir}: frame {index} out of range (0..{self.frame_count - 1})")
        return _read_frame_at(self.dir, self.manifest, index, kind)

    def __iter__(self):
        return self.iter()

    def iter(self, start: int = 0, kind: str = "frames"):
        """Stream frames segment by segment (sequential reads; never the whole take in memory)."""
        shape = tuple(self.manifest["image_hw"] if kind == "frames" else self.manifest["raw_shape"])
        payload_bytes = int(np.prod(shape))
        record_bytes = RECORD_HEADER_BYTES + payload_bytes
        per = self.manifest["frames_per_segment"]
        crop, size, stream = self.crop, self.source_size, self.manifest.get("stream", 0)
        index = start
        while index < self.frame_count:
            seg, k = divmod(index, per)
            path = self.dir / segment_name(kind, seg)
            with open(path, "rb") as f:
                _check_segment_header(path, f, kind, payload_bytes)
                f.seek(SEGMENT_HEADER_BYTES + k * record_bytes)
                while k < per and index < self.frame_count:
                    parsed = _unpack_record(f.read(record_bytes), payload_bytes)
                    if parsed is None:
                        raise TakeError(
                            f"take {self.dir}: {path.name} record {k} (take frame {index}) is corrupt "
                            f"(CRC or length mismatch)"
                        )
                    header, _, payload = parsed
                    header.stream = stream
                    yield Frame(header, np.frombuffer(payload, np.uint8).reshape(shape), crop, size, self.name)
                    index += 1
                    k += 1

    def iter_raw(self, start: int = 0):
        if not self.has_raw:
            raise TakeError(f"take {self.dir}: no raw source frames recorded (record with --raw)")
        for frame in self.iter(start, kind="raw"):
            yield frame.header, frame.image

    def summary(self) -> dict:
        m = self.manifest
        return {
            "take": self.name,
            "state": self.state,
            "frames": self.frame_count,
            "fps": self.fps,
            "crop": list(self.crop),
            "source_size": list(self.source_size),
            "image_hw": list(self.image_hw),
            "raw": self.has_raw,
            "segments": len(m["segments"].get("frames", [])),
            "first_seq": m.get("first_seq"),
            "error": m.get("error"),
            "problems": list(self.problems),
        }

"""The day's take log: DAY_DIR/takes.csv and takes.json, one row per subject per take, for editorial.

Each capture node keeps its own rows in DAY_DIR/.takelog/<subject>.json (several head-cams may share one
day directory) and, after every change, rebuilds the two combined files from every node's rows under a
file lock. Every file is written through common.atomic, so a crash at any moment leaves the previous
complete log, never a half-written one. A take that was recording when its node died is listed with
state "recording" until `reconcile()` (a node restarting on the day, or `capture-node takes`) fills in
what its take directory really holds.
Must never touch a take's own files; it only reads them to reconcile.
"""

import csv
import fcntl
import io
import json
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from common.atomic import atomic_write
from common.errors import FacecapError
from formats.take import TakeError, TakeReader

LOG_FORMAT = "facecap-takelog"
LOG_VERSION = 1
CSV_NAME = "takes.csv"
JSON_NAME = "takes.json"
ROWS_DIR = ".takelog"
NO_SUBJECT = "_"  # the rows file of a node that names no subject


class TakeLogError(FacecapError):
    """A take log file that cannot be read; the message names the file and the field."""


@dataclass
class TakeRow:
    slate: str
    take: int
    subject: str
    directory: str  # relative to the day directory, "/"-separated
    state: str  # recording | closed | failed | interrupted (the node died while it recorded)
    tc_start: str  # SMPTE of the first frame ("" before the first frame)
    tc_end: str
    frames: int
    duration_s: float
    fps: float
    circled: bool
    description: str
    model: str
    crop: str  # x,y,w,h in source pixels
    source: str
    started_utc: str
    error: str = ""


COLUMNS = [f.name for f in fields(TakeRow)]


def take_dir_name(slate: str, take: int) -> str:
    return f"{slate}_{take:03d}"


def _rows_path(day_dir: Path, subject: str | None) -> Path:
    return day_dir / ROWS_DIR / f"{subject or NO_SUBJECT}.json"


def read_rows(path: Path) -> list[TakeRow]:
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        return []
    except json.JSONDecodeError as error:
        raise TakeLogError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(doc, dict) or doc.get("format") != LOG_FORMAT:
        raise TakeLogError(f"{path}: field 'format' is not {LOG_FORMAT!r}; not a facecap take log")
    if doc.get("version") != LOG_VERSION:
        raise TakeLogError(f"{path}: field 'version' is {doc.get('version')!r}; this reader reads {LOG_VERSION}")
    rows = []
    for i, item in enumerate(doc.get("takes", [])):
        try:
            rows.append(TakeRow(**{k: item[k] for k in COLUMNS if k in item}))
        except TypeError as error:
            raise TakeLogError(f"{path}: takes[{i}]: {error}") from None
    return rows


def _json_bytes(rows: list[TakeRow]) -> bytes:
    doc = {"format": LOG_FORMAT, "version": LOG_VERSION, "takes": [asdict(r) for r in rows]}
    return (json.dumps(doc, indent=1) + "\n").encode()


def _csv_bytes(rows: list[TakeRow]) -> bytes:
    out = io.StringIO()
    writer = csv.DictWriter(out, COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(asdict(row))
    return out.getvalue().encode()


def _order(row: TakeRow):
    return (row.started_utc, row.slate, row.take, row.subject)


def lock_name(subject: str | None) -> str:
    """The lock a running node holds in ROWS_DIR (common.ownership.OutputLock): one node per subject and day."""
    return f".{subject or NO_SUBJECT}.lock"


def node_running(day_dir: Path, subject: str | None) -> bool:
    """Whether a capture node holds this subject's lock on the day directory right now."""
    try:
        fd = os.open(day_dir / ROWS_DIR / lock_name(subject), os.O_RDONLY)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # closing releases a probe lock we got
    return False


def reconcile(day_dir: Path, row: TakeRow, running: bool = False) -> TakeRow:
    """A row still "recording": frames and end timecode from its take directory; "interrupted" unless its node
    is still running (then the take is live and keeps its state)."""
    if row.state != "recording":
        return row
    try:
        reader = TakeReader(day_dir / row.directory)
        frames = reader.frame_count
        last = reader.read(frames - 1).header.timecode if frames else None
        first = reader.read(0).header.timecode if frames else None
    except (TakeError, OSError) as error:
        if running:
            return row
        return TakeRow(**{**asdict(row), "state": "interrupted", "error": f"take unreadable: {error}"})
    return TakeRow(
        **{
            **asdict(row),
            "state": "recording" if running else "interrupted",
            "frames": frames,
            "tc_start": row.tc_start or (str(first) if first else ""),
            "tc_end": str(last) if last else "",
            "duration_s": round(frames / reader.fps, 3) if reader.fps else 0.0,
            "error": "" if running else f"the node stopped while recording; {frames} frames recovered",
        }
    )


class TakeLog:
    """One node's rows of the day's take log (its subject), saved after every change."""

    def __init__(self, day_dir, subject: str | None = None):
        self.day_dir = Path(day_dir)
        self.subject = subject or ""
        self.path = _rows_path(self.day_dir, subject)
        self.rows = read_rows(self.path)

    def recover(self) -> list[TakeRow]:
        """Rows left "recording" by a node that died: fill them in from disk and save; returns them."""
        fixed = []
        for i, row in enumerate(self.rows):
            if row.state == "recording":
                self.rows[i] = reconcile(self.day_dir, row)
                fixed.append(self.rows[i])
        if fixed:
            self.save()
        return fixed

    def find(self, slate: str, take: int) -> TakeRow | None:
        return next((r for r in self.rows if r.slate == slate and r.take == take), None)

    def put(self, row: TakeRow) -> None:
        for i, old in enumerate(self.rows):
            if (old.slate, old.take) == (row.slate, row.take):
                self.rows[i] = row
                break
        else:
            self.rows.append(row)
        self.save()

    def save(self) -> None:
        with atomic_write(self.path) as f:
            f.write(_json_bytes(self.rows))
        rebuild(self.day_dir)


def all_rows(day_dir: Path) -> list[TakeRow]:
    rows = []
    for path in sorted((day_dir / ROWS_DIR).glob("*.json")):
        rows += read_rows(path)
    return sorted(rows, key=_order)


def rebuild(day_dir: Path) -> list[TakeRow]:
    """takes.csv and takes.json from every node's rows; under a lock, so two head-cams never interleave."""
    lock_path = day_dir / ROWS_DIR / "lock"
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        rows = all_rows(day_dir)
        with atomic_write(day_dir / JSON_NAME) as f:
            f.write(_json_bytes(rows))
        with atomic_write(day_dir / CSV_NAME) as f:
            f.write(_csv_bytes(rows))
    finally:
        os.close(fd)
    return rows


def read_day(day_dir) -> list[TakeRow]:
    """Every subject's rows, the unfinished ones reconciled against their take directories (read only): a take
    whose node still runs is "recording" with the frames on disk so far, one whose node is gone "interrupted"."""
    day_dir = Path(day_dir)
    if not (day_dir / ROWS_DIR).is_dir():
        raise TakeLogError(f"{day_dir}: no take log ({ROWS_DIR}/ missing); is it a capture-node --day-dir?")
    running = {}
    rows = []
    for row in all_rows(day_dir):
        if row.subject not in running:
            running[row.subject] = node_running(day_dir, row.subject or None)
        rows.append(reconcile(day_dir, row, running[row.subject]))
    return rows


def format_table(rows: list[TakeRow]) -> str:
    headers = ["slate", "take", "subject", "state", "tc_start", "tc_end", "frames", "dur_s", "circled", "description"]
    table = [
        [
            r.slate,
            str(r.take),
            r.subject or "-",
            r.state,
            r.tc_start or "-",
            r.tc_end or "-",
            str(r.frames),
            f"{r.duration_s:.2f}",
            "*" if r.circled else "",
            r.description,
        ]
        for r in rows
    ]
    widths = [max(len(h), *(len(row[i]) for row in table)) if table else len(h) for i, h in enumerate(headers)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)).rstrip()]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() for row in table]
    return "\n".join(lines)

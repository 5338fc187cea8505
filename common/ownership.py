"""Outputs that say what made them, and one writer per output folder.

Every output a command writes (a point cache, a recording, a run report, an exported model) gets an
entry in the folder's ledger, `<folder>/.facecap-output.json`, keyed by the output's name: the
producer's identity (`OutputRecord`: the command, the model file's sha256, the actor, the input's
identity digest, the options that change results), its state (`partial` while being written, with a
checkpoint of the frames known to be intact; `complete` with every file's size, frame count and
sha256). A rerun claims the name before it touches anything (`claim_output`):

- nothing there             -> `new`
- the same producer         -> `resume` (partial; `verify_prefix` before trusting the frames) or
                               `complete` (`verify_complete` before skipping: a damaged file is redone)
- another producer, or files with no entry (an older tool, a copy by hand)
                            -> `OutputConflict` naming both, unless the command was given --overwrite.

`OutputLock` holds `<folder>/.facecap.lock` (an fcntl lock, the owner's pid, host and command inside) for
as long as a command writes there: a second writer is refused with the owner's name; a lock left by a
process that died is free again (the kernel drops it) and is taken over, saying so.

The tool version is stored but not compared: a release that changes results does so through the model
or the options, which are compared, and an upgrade must not make every finished cache look foreign.
Standard library only; the ledger is always written whole (common.atomic), under the lock.
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import fcntl
import hashlib
import importlib.metadata
import json
import logging
import os
import socket
from dataclasses import asdict, dataclass, field
from pathlib import Path

from common.atomic import atomic_write, named, partial_path
from common.errors import FacecapError, OutputConflict, OutputExists

log = logging.getLogger("common.ownership")

LEDGER_NAME = ".facecap-output.json"
LOCK_NAME = ".facecap.lock"
LEDGER_VERSION = 1
SAMPLE_BLOCKS = 16  # blocks read from a file for its identity, spread evenly (the last one at the end)
SAMPLE_BLOCK_BYTES = 64 * 1024
SAMPLED_DIR_FILES = 32  # files of a folder (image sequence, take) whose blocks are sampled; all are listed
HASH_CHUNK_BYTES = 1 << 20


class LedgerError(FacecapError):
    """A ledger (.facecap-output.json) that cannot be read; names the file and what is wrong."""


def tool_version() -> str:
    try:
        return importlib.metadata.version("facecap")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


# --- digests --------------------------------------------------------------------------------------


def sha256_file(path, start: int = 0, length: int | None = None) -> str:
    """sha256 of a file's bytes [start, start + length) (to the end when length is None)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        fh.seek(start)
        left = length
        while left is None or left > 0:
            chunk = fh.read(HASH_CHUNK_BYTES if left is None else min(HASH_CHUNK_BYTES, left))
            if not chunk:
                break
            digest.update(chunk)
            if left is not None:
                left -= len(chunk)
    return digest.hexdigest()


def _sample_file(digest, path: Path) -> None:
    size = path.stat().st_size
    digest.update(f"{size}\0".encode())
    with open(path, "rb") as fh:
        if size <= SAMPLE_BLOCKS * SAMPLE_BLOCK_BYTES:
            digest.update(fh.read())
            return
        step = (size - SAMPLE_BLOCK_BYTES) / (SAMPLE_BLOCKS - 1)
        for i in range(SAMPLE_BLOCKS):
            fh.seek(int(i * step))
            digest.update(fh.read(SAMPLE_BLOCK_BYTES))


def input_identity(path) -> str:
    """A digest that changes when footage changes, fast on hours of it: size + 16 sampled 64 KiB blocks of a
    file; for a folder (image sequence, take) every file's name and size plus the blocks of up to 32 of them."""
    path = Path(path)
    digest = hashlib.sha256()
    if path.is_dir():
        files = sorted(p for p in path.rglob("*") if p.is_file() and not p.name.startswith(".facecap"))
        for p in files:
            digest.update(f"{p.relative_to(path).as_posix()}\0{p.stat().st_size}\0".encode("utf-8", "surrogateescape"))
        stride = max(1, len(files) // SAMPLED_DIR_FILES)
        for p in files[::stride]:
            _sample_file(digest, p)
    else:
        _sample_file(digest, path)
    return digest.hexdigest()


def output_digest(path) -> tuple[int, str]:
    """(bytes, sha256) of an output: a file, or a folder (an OBJ sequence) as its files' names and digests."""
    path = Path(path)
    if not path.is_dir():
        return path.stat().st_size, sha256_file(path)
    digest, total = hashlib.sha256(), 0
    for p in sorted(q for q in path.rglob("*") if q.is_file()):
        total += p.stat().st_size
        digest.update(f"{p.relative_to(path).as_posix()}\0{sha256_file(p)}\0".encode("utf-8", "surrogateescape"))
    return total, digest.hexdigest()


# --- records --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OutputRecord:
    """Who made an output: compared field by field (all but `version`) before a rerun touches it."""

    producer: str  # the command, e.g. "solver-node batch"
    model_sha256: str = ""
    actor: str = ""
    input_digest: str = ""
    options: dict = field(default_factory=dict)  # only options that change the result
    version: str = field(default_factory=tool_version)

    COMPARED = ("producer", "model_sha256", "actor", "input_digest", "options")

    def differences(self, other: OutputRecord) -> list[str]:
        """What differs from `other`, each as `field this vs that` (short digests)."""
        out = []
        for name in self.COMPARED:
            mine, theirs = getattr(self, name), getattr(other, name)
            if mine != theirs:
                out.append(f"{name.replace('_', ' ')} {_short(theirs)} vs {_short(mine)}")
        return out

    def describe(self) -> str:
        parts = [self.producer]
        if self.actor:
            parts.append(f"actor {self.actor!r}")
        if self.model_sha256:
            parts.append(f"model sha256 {self.model_sha256[:12]}")
        if self.input_digest:
            parts.append(f"input {self.input_digest[:12]}")
        if self.options:
            parts.append("options " + ", ".join(f"{k}={v}" for k, v in sorted(self.options.items())))
        return ", ".join(parts)

    @classmethod
    def from_json(cls, data: dict, source: Path) -> OutputRecord:
        try:
            return cls(
                producer=str(data["producer"]),
                model_sha256=str(data.get("model_sha256", "")),
                actor=str(data.get("actor", "")),
                input_digest=str(data.get("input_digest", "")),
                options=dict(data.get("options", {})),
                version=str(data.get("version", "unknown")),
            )
        except (KeyError, TypeError, ValueError) as error:
            raise LedgerError(
                f"{source}: a record lacks or mistypes {error}; expected producer, model_sha256, ..."
            ) from None


def _short(value) -> str:
    if isinstance(value, str) and len(value) == 64 and all(c in "0123456789abcdef" for c in value):
        return value[:12]
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}={v}" for k, v in sorted(value.items())) + "}"
    return repr(value) if value != "" else "(none)"


@dataclass(frozen=True)
class FileRecord:
    """One finished file of an output, as it must still be when trusted later."""

    path: str  # relative to the output folder
    size: int
    sha256: str
    frames: int | None = None

    @classmethod
    def of(cls, directory, path, frames: int | None = None) -> FileRecord:
        size, digest = output_digest(path)
        return cls(Path(path).relative_to(directory).as_posix(), size, digest, frames)


@dataclass
class Entry:
    record: OutputRecord
    state: str  # "partial" | "complete"
    frames: int = 0  # partial: frames known intact (the checkpoint); complete: the output's frame count
    prefix_sha256: str = ""  # partial: sha256 of the first `frames` frames' data bytes
    files: list[FileRecord] = field(default_factory=list)
    updated: str = ""


def _read_ledger(directory: Path) -> dict[str, Entry]:
    path = directory / LEDGER_NAME
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return {}
    try:
        data = json.loads(raw.decode("utf-8"))
        if data.get("version") != LEDGER_VERSION or not isinstance(data.get("outputs"), dict):
            raise ValueError(f"expected version {LEDGER_VERSION} and an outputs table")
        entries = {}
        for name, item in data["outputs"].items():
            entries[name] = Entry(
                record=OutputRecord.from_json(item["record"], path),
                state=str(item["state"]),
                frames=int(item.get("frames", 0)),
                prefix_sha256=str(item.get("prefix_sha256", "")),
                files=[FileRecord(**f) for f in item.get("files", [])],
                updated=str(item.get("updated", "")),
            )
        return entries
    except (UnicodeDecodeError, ValueError, KeyError, TypeError, AttributeError) as error:
        raise LedgerError(
            f"{path}: not a readable facecap output ledger ({error}); move it away and rerun with --overwrite"
        ) from None


def _write_ledger(directory: Path, entries: dict[str, Entry]) -> None:
    data = {
        "version": LEDGER_VERSION,
        "outputs": {
            name: {
                "record": asdict(e.record),
                "state": e.state,
                "frames": e.frames,
                "prefix_sha256": e.prefix_sha256,
                "files": [asdict(f) for f in e.files],
                "updated": e.updated,
            }
            for name, e in sorted(entries.items())
        },
    }
    with atomic_write(directory / LEDGER_NAME, "w", encoding="utf-8") as fh:
        json.dump(data, fh, indent=1, ensure_ascii=False)


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


# --- claims ---------------------------------------------------------------------------------------


class Claim:
    """A command's hold on one named output of a folder; see the module docstring for `status`."""

    def __init__(self, directory: Path, name: str, record: OutputRecord, status: str, previous: Entry | None):
        self.directory, self.name, self.record = directory, name, record
        self.status = status  # "new" | "resume" | "complete"
        self.previous = previous

    def _update(self, **changes) -> None:
        entries = _read_ledger(self.directory)
        entry = entries.get(self.name)
        if entry is None or self.record.differences(entry.record):
            entry = Entry(self.record, "partial")
        for key, value in changes.items():
            setattr(entry, key, value)
        entry.updated = _now()
        entries[self.name] = entry
        _write_ledger(self.directory, entries)

    def begin(self, frames: int = 0, prefix_sha256: str = "") -> None:
        """Record this producer as the output's owner before anything of it is written."""
        self._update(record=self.record, state="partial", frames=frames, prefix_sha256=prefix_sha256, files=[])

    def checkpoint(self, frames: int, prefix_sha256: str) -> None:
        """`frames` frames are on disk (fsynced) and their data bytes hash to prefix_sha256."""
        self._update(state="partial", frames=frames, prefix_sha256=prefix_sha256)

    def complete(self, files: list[FileRecord], frames: int = 0) -> None:
        self._update(state="complete", frames=frames, prefix_sha256="", files=list(files))

    def verify_complete(self, count_frames=None) -> list[str]:
        """Problems with the finished output (empty = every file whole): missing, size, frame count, sha256.
        `count_frames(path) -> int` reads a file's frame count in its own format."""
        return verify_files(self.directory, self.previous.files if self.previous else [], count_frames)

    def verify_prefix(self, path, data_offset: int, frame_bytes: int) -> bool:
        """The resumed file holds at least the checkpoint's frames, and their bytes are the ones hashed then."""
        if self.previous is None or self.previous.state != "partial":
            return False
        return prefix_intact(path, data_offset, frame_bytes, self.previous.frames, self.previous.prefix_sha256)


def verify_files(directory, files: list[FileRecord], count_frames=None) -> list[str]:
    directory = Path(directory)
    if not files:
        return ["no files recorded"]
    problems = []
    for f in files:
        path = directory / f.path
        if not path.exists():
            problems.append(f"{path}: missing")
            continue
        size, digest = output_digest(path)
        if size != f.size:
            problems.append(f"{path}: {size} bytes, {f.size} when it was finished")
            continue
        if f.frames is not None and count_frames is not None:
            try:
                frames = count_frames(path)
            except (FacecapError, OSError, ValueError) as error:
                problems.append(f"{path}: unreadable ({error})")
                continue
            if frames != f.frames:
                problems.append(f"{path}: {frames} frames, {f.frames} when it was finished")
                continue
        if digest != f.sha256:
            problems.append(f"{path}: sha256 {digest[:12]} differs from {f.sha256[:12]} when it was finished")
    return problems


def prefix_intact(path, data_offset: int, frame_bytes: int, frames: int, prefix_sha256: str) -> bool:
    length = frames * frame_bytes
    try:
        if os.stat(path).st_size < data_offset + length:
            return False
        return sha256_file(path, data_offset, length) == (prefix_sha256 or hashlib.sha256().hexdigest())
    except OSError:
        return False


def claim_output(directory, name: str, record: OutputRecord, *, paths=(), overwrite: bool = False) -> Claim:
    """Claim output `name` of `directory` for `record`'s producer; `paths` are the files it is made of
    (checked for leftovers no ledger speaks for). Raises OutputConflict (exit 4) as the module docstring says."""
    directory = Path(directory)
    entry = _read_ledger(directory).get(name)
    if overwrite:
        return Claim(directory, name, record, "new", entry)
    if entry is None:
        present = [Path(p) for p in paths if Path(p).exists() or partial_path(p).exists()]
        if present:
            raise OutputExists(
                f"{directory}: {', '.join(p.name for p in present)} already there with no record of what made "
                f"it (an older facecap, or copied in); pass --overwrite to replace it, or write to another folder"
            )
        return Claim(directory, name, record, "new", None)
    differences = record.differences(entry.record)
    if differences:
        raise OutputConflict(
            f"{directory}: {name} was made by {entry.record.describe()} ({entry.state}); this run is "
            f"{record.describe()}; they differ in {'; '.join(differences)}. Pass --overwrite to replace it, "
            f"or write to another folder"
        )
    return Claim(directory, name, record, "complete" if entry.state == "complete" else "resume", entry)


def refuse_existing(*paths, overwrite: bool = False) -> None:
    """For a command whose output is a file a person made or looks at (a picture, an exported model): an
    existing one is replaced only when the command was given --overwrite."""
    present = [str(p) for p in paths if p is not None and Path(p).exists()]
    if present and not overwrite:
        raise OutputExists(f"{', '.join(present)}: already exists; pass --overwrite to replace it, or choose another")


def existing_record(directory, name: str) -> OutputRecord | None:
    entry = _read_ledger(Path(directory)).get(name)
    return entry.record if entry else None


def forget_output(directory, name: str) -> None:
    """Drop an output's entry (its files were removed)."""
    entries = _read_ledger(Path(directory))
    if entries.pop(name, None) is not None:
        _write_ledger(Path(directory), entries)


# --- the lock -------------------------------------------------------------------------------------


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


class OutputLock:
    """`with OutputLock(folder, "solver-node batch"):` — this process is the folder's only writer until the end.
    A command whose output is one file of a shared folder locks that file only: `lock_name=".NAME.lock"`."""

    def __init__(self, directory, command: str, lock_name: str = LOCK_NAME):
        self.directory = Path(directory)
        self.path = self.directory / lock_name
        self.command = command
        self._fd: int | None = None
        self.took_over: dict | None = None  # the owner a dead process left behind, when we took its lock

    def acquire(self) -> OutputLock:
        self.directory.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                owner = _read_owner(fd)
                os.close(fd)
                raise OutputConflict(
                    f"{self.directory}: another run is writing here: {_describe_owner(owner)}; wait for it to "
                    f"finish or stop it, or write to another folder (its lock: {self.path})"
                ) from None
            except OSError as error:
                if error.errno not in (errno.ENOLCK, errno.EOPNOTSUPP):
                    os.close(fd)
                    raise
                log.warning("%s: this file system cannot lock files; make sure no other run writes here", self.path)
            # The previous owner unlinks the file as it releases it: make sure we hold the file at the path.
            with contextlib.suppress(FileNotFoundError):
                if os.fstat(fd).st_ino == os.stat(self.path).st_ino:
                    break
            os.close(fd)
        previous = _read_owner(fd)
        if previous:
            self.took_over = previous
            log.warning(
                "%s: taking over the lock left by %s: it ended without releasing it",
                self.directory,
                _describe_owner(previous),
            )
        owner = {"pid": os.getpid(), "host": socket.gethostname(), "command": self.command, "since": _now()}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(owner).encode(), 0)
            os.fsync(fd)
        except OSError as error:  # a full disk: no lock, and no empty lock file left claiming the folder
            os.close(fd)
            with contextlib.suppress(OSError):
                os.unlink(self.path)
            raise named(error, self.path) from None
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read_owner(fd: int) -> dict:
    try:
        data = json.loads(os.pread(fd, 4096, 0).decode("utf-8") or "{}")
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _describe_owner(owner: dict) -> str:
    if not owner:
        return "a process that has not said who it is yet"
    alive = ""
    if owner.get("host") == socket.gethostname() and isinstance(owner.get("pid"), int):
        alive = "" if _pid_alive(owner["pid"]) else " (not running any more)"
    return (
        f"pid {owner.get('pid')} on host {owner.get('host')}{alive} ({owner.get('command', '?')}, "
        f"since {owner.get('since', '?')})"
    )

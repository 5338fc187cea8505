"""Record a protocol stream to a file and replay it later (PROTOCOL.md section 13), e.g. a take to an engine.

File: a 16-byte header, then records `u32le length | u64le t_recv_ns | u32le crc32 | message bytes`,
appended one `write` each and fsynced at least every second, so a crash costs at most a torn last
record, which readers detect and skip. This module must never rewrite a record already written
(only a torn tail is cut off when a recording is reopened), and never store a message that
does not decode.

Commands:
    python -m protocol.recording record --connect tcp://127.0.0.1:5560 --topic verts/f32 take.fcrec
    python -m protocol.recording replay take.fcrec --publish tcp://127.0.0.1:5560 --speed 1
    python -m protocol.recording info take.fcrec
"""

import contextlib
import os
import shutil
import struct
import threading
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, cast

import click
from tqdm import tqdm

from common.atomic import commit, partial_path
from common.cli import CONTEXT, Command, Group, config_option, log_options, setup_logging
from common.errors import FacecapError, OutputError, OutputExists, PeerUnavailable
from common.ownership import OutputLock
from protocol.curve import CurveClient
from protocol.errors import ProtocolError
from protocol.messages import MAX_MESSAGE_BYTES, decode, topic_of
from protocol.sockets import VERTS_ENDPOINT, Publisher, Subscriber

MAGIC = b"FCREC\x00\x00\x00"
FORMAT_VERSION = 1
FILE_HEADER = struct.Struct("<8sHHI")
RECORD_HEADER = struct.Struct("<IQI")  # length, t_recv_ns, crc32 over t_recv_ns bytes + message
FSYNC_INTERVAL_S = 1.0


class RecordingError(FacecapError, ValueError):
    """A recording that is not one, or is corrupt before its last record; names the file and offset."""


class RecordingWriteError(OutputError, OSError):
    """Writing a record failed (a full disk, a vanished drive); every record before it is intact on disk."""


@dataclass(frozen=True)
class Record:
    t_recv_ns: int  # the recorder's monotonic clock when the message arrived
    data: bytes  # one complete message, exactly as received
    offset: int  # byte offset of the record header in the file


def _crc(t_recv_ns: int, data: bytes) -> int:
    return zlib.crc32(data, zlib.crc32(struct.pack("<Q", t_recv_ns)))


@dataclass
class _Scan:
    records: int
    end: int  # offset just past the last whole record
    torn_bytes: int  # bytes after `end` that do not form a whole record


def _check_header(path: Path, head: bytes) -> None:
    if len(head) < FILE_HEADER.size:
        raise RecordingError(f"{path}: {len(head)} bytes, shorter than the {FILE_HEADER.size}-byte recording header")
    magic, version, _, _ = FILE_HEADER.unpack(head[: FILE_HEADER.size])
    if magic != MAGIC:
        raise RecordingError(f"{path}: not a facecap recording (starts {magic!r}, expected {MAGIC!r})")
    if version != FORMAT_VERSION:
        raise RecordingError(f"{path}: recording format version {version}; this reader reads {FORMAT_VERSION}")


def _records(path: Path, scan_only: bool = False) -> Iterator[Record | _Scan]:
    """Every whole record in order, then one _Scan summary. Corruption before the tail raises."""
    size = path.stat().st_size
    count = 0
    with path.open("rb") as f:
        _check_header(path, f.read(FILE_HEADER.size))
        offset = FILE_HEADER.size
        while offset < size:
            head = f.read(RECORD_HEADER.size)
            if len(head) < RECORD_HEADER.size:
                break  # torn header
            length, t_recv_ns, crc = RECORD_HEADER.unpack(head)
            end = offset + RECORD_HEADER.size + length
            if length > MAX_MESSAGE_BYTES or end > size:
                if length > MAX_MESSAGE_BYTES and end <= size:
                    raise RecordingError(
                        f"{path}: record at byte {offset} claims {length} bytes, over the "
                        f"{MAX_MESSAGE_BYTES}-byte message limit: the file is corrupt"
                    )
                break  # torn payload (the header was written, the message not all)
            data = f.read(length)
            if _crc(t_recv_ns, data) != crc:
                if end == size:
                    break  # a torn last record whose bytes were allocated but not all written
                raise RecordingError(
                    f"{path}: record at byte {offset} fails its CRC and is not the last one: "
                    f"the file is corrupt (records before it are intact)"
                )
            count += 1
            if not scan_only:
                yield Record(t_recv_ns, data, offset)
            offset = end
    yield _Scan(count, offset, size - offset)


class RecordingReader:
    """Iterate the whole records of a recording; `torn_tail_bytes` tells whether a tail was ignored."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise RecordingError(f"{self.path}: no such recording")
        scan = self._scan()
        self.record_count = scan.records
        self.torn_tail_bytes = scan.torn_bytes

    def _scan(self) -> _Scan:
        *_, scan = _records(self.path, scan_only=True)
        return cast(_Scan, scan)  # scan_only: every item before the last is a Record, the last the _Scan

    def __len__(self) -> int:
        return self.record_count

    def __iter__(self) -> Iterator[Record]:
        for item in _records(self.path):
            if isinstance(item, Record):
                yield item

    def messages(self):
        """Decoded messages with their receive times: (t_recv_ns, message)."""
        for record in self:
            try:
                yield record.t_recv_ns, decode(record.data)
            except ProtocolError as error:  # only possible if a file was written by something else
                raise RecordingError(f"{self.path}: record at byte {record.offset}: {error}") from None

    def duration_s(self) -> float:
        first: int | None = None
        last = 0
        for record in self:
            first = record.t_recv_ns if first is None else first
            last = record.t_recv_ns
        return 0.0 if first is None else (last - first) / 1e9


class RecordingWriter:
    """Append-only writer. Reopening an existing recording cuts a torn tail off and appends after it."""

    def __init__(self, path: str | Path, fsync_interval_s: float = FSYNC_INTERVAL_S):
        self.path = Path(path)
        self.fsync_interval_s = fsync_interval_s
        self.torn_tail_bytes = 0
        self._unsynced_ends: list[int] = []  # ends of records written since the last flush, not yet known on disk
        self._file: BinaryIO
        if self.path.exists() and self.path.stat().st_size > 0:
            scan = self._scan_existing()
            self.records = scan.records
            self.torn_tail_bytes = scan.torn_bytes
            self._file = self.path.open("r+b")
            self._file.truncate(scan.end)
            self._file.seek(scan.end)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.records = 0
            self._file = self.path.open("wb")
            self._file.write(FILE_HEADER.pack(MAGIC, FORMAT_VERSION, 0, 0))
            self._sync()
        self._last_sync_s = time.monotonic()
        self._synced: tuple[int, int] = (self.records, self._file.tell())  # (records, end offset) known to be on disk
        self.error: RecordingWriteError | None = None

    def _scan_existing(self) -> "_Scan":
        *_, scan = _records(self.path, scan_only=True)
        return cast(_Scan, scan)

    def append(self, data: bytes, t_recv_ns: int) -> None:
        """Write one record (the message must decode: use protocol.decode first, as record() does).

        Raises RecordingWriteError when the disk refuses it (ENOSPC...); the file is then cut back to its
        last whole record, and later appends raise the same error."""
        if len(data) > MAX_MESSAGE_BYTES:
            raise ProtocolError("message", f"{len(data)} bytes is over the {MAX_MESSAGE_BYTES}-byte limit")
        if self.error is not None:
            raise self.error
        record = RECORD_HEADER.pack(len(data), t_recv_ns, _crc(t_recv_ns, data)) + data
        end = (self._unsynced_ends or [self._synced[1]])[-1] + len(record)
        try:
            self._file.write(record)
            self.records += 1
            self._unsynced_ends.append(end)
            if time.monotonic() - self._last_sync_s >= self.fsync_interval_s:
                self._sync()
        except OSError as error:
            self._fail(error)

    def _fail(self, error: OSError) -> None:
        """Keep every whole record that reached the disk, cut a torn one off, and remember why."""
        try:
            self._file.close()  # flushes what it can (maybe part of a record) and closes even when that fails
        except OSError:
            pass
        records, end = self._synced
        try:
            size = os.stat(self.path).st_size
            for record_end in self._unsynced_ends:
                if record_end <= size:
                    records, end = records + 1, record_end
            fd = os.open(self.path, os.O_WRONLY)
            try:
                os.ftruncate(fd, end)
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError:
            pass  # readers skip a torn tail anyway
        self.records = records
        self.error = RecordingWriteError(
            error.errno,
            f"{self.path}: cannot write record {records + 1} "
            f"({error.strerror}); the {records} records before it "
            f"are intact",
        )
        raise self.error from error

    def _sync(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())
        self._last_sync_s = time.monotonic()
        if self._unsynced_ends:
            self._synced = (self.records, self._unsynced_ends[-1])
            self._unsynced_ends.clear()

    def close(self) -> None:
        """Sync and close; after a write error the file is already closed at its last whole record."""
        if self.error is None and not self._file.closed:
            try:
                self._sync()
            except OSError as error:
                self._fail(error)
            finally:
                if self.error is None:
                    self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def record(
    receiver,
    path: str | Path,
    duration_s: float | None = None,
    max_messages: int | None = None,
    stop: threading.Event | None = None,
    progress: bool = False,
) -> int:
    """Store what `receiver` (a protocol.sockets Subscriber or Puller) delivers until the duration, count or
    stop event is reached; returns the number of messages written. Heartbeats are stored only if the
    receiver delivers them."""
    deadline = None if duration_s is None else time.monotonic() + duration_s
    written = 0
    with (
        RecordingWriter(path) as writer,
        tqdm(total=max_messages, unit="msg", disable=not progress, desc=f"recording {Path(path).name}") as bar,
    ):
        while (max_messages is None or written < max_messages) and not (stop is not None and stop.is_set()):
            if deadline is not None and time.monotonic() >= deadline:
                break
            got = receiver.recv_with_bytes(timeout_ms=100)
            if got is None:
                continue
            _, data, t_recv_ns = got
            writer.append(data, t_recv_ns)
            written += 1
            bar.update(1)
    return written


def record_file(receiver, out: str | Path, *, overwrite: bool = False, append: bool = False, **options) -> int:
    """`record` into OUT as a command does: an existing OUT is refused unless `append` (add after its records)
    or `overwrite`; the messages go to OUT.partial, which replaces OUT only once it holds something new, so a
    run that receives nothing (or is stopped before the first message) leaves OUT as it was. Returns the
    number of messages this run added."""
    out = Path(out)
    partial = partial_path(out)
    with OutputLock(out.parent, "python -m protocol.recording record", lock_name=f".{out.name}.lock"):
        if (out.exists() or partial.exists()) and not (overwrite or append):
            what = "a recording" if out.exists() else "an unfinished recording"
            raise OutputExists(
                f"{out if out.exists() else partial}: already holds {what}; pass --append to add to it, "
                f"--overwrite to replace it, or record into another file"
            )
        earlier = 0
        partial.unlink(missing_ok=True)
        if append and out.exists():
            earlier = len(RecordingReader(out))
            shutil.copyfile(out, partial)
        try:
            with contextlib.suppress(KeyboardInterrupt):  # Ctrl-C is how a recording without --seconds ends
                record(receiver, partial, **options)
        finally:
            added = (len(RecordingReader(partial)) if partial.exists() else 0) - earlier
            if added > 0:
                commit(partial, out)
            else:
                partial.unlink(missing_ok=True)
    return added


def replay(
    path: str | Path, publisher, speed: float | None = 1.0, stop: threading.Event | None = None, progress: bool = False
) -> int:
    """Send every record through `publisher.send_bytes`, paced like the original (speed 2.0 = twice as fast)
    or as fast as possible (speed None or 0). Returns the number sent."""
    reader = RecordingReader(path)
    start_wall = time.monotonic()
    first_ns = None
    sent = 0
    with tqdm(total=len(reader), unit="msg", disable=not progress, desc=f"replaying {Path(path).name}") as bar:
        for item in reader:
            if stop is not None and stop.is_set():
                break
            if speed:
                first_ns = item.t_recv_ns if first_ns is None else first_ns
                due = start_wall + (item.t_recv_ns - first_ns) / 1e9 / speed
                while (wait := due - time.monotonic()) > 0:
                    if stop is not None and stop.wait(min(wait, 0.1)):
                        return sent
                    if stop is None:
                        time.sleep(wait)
            try:
                decode(item.data)  # a hand-made or foreign file must not feed garbage to every client
            except ProtocolError as error:
                raise RecordingError(f"{reader.path}: record at byte {item.offset}: {error}") from None
            publisher.send_bytes(item.data)
            sent += 1
            bar.update(1)
    return sent


# --- command line ---------------------------------------------------------------------------------


@click.group(cls=Group, context_settings=CONTEXT)
@config_option()
def cli() -> None:
    """Record a facecap stream to a .fcrec file, replay it, or inspect one."""


@cli.command("record", cls=Command, context_settings=CONTEXT)
@click.argument("out", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--connect", default=VERTS_ENDPOINT, metavar="ENDPOINT", help="Publisher to subscribe to.")
@click.option(
    "--topic", "topics", multiple=True, default=("verts/f32",), show_default=True, help="Topic to record (repeatable)."
)
@click.option("--seconds", type=click.FloatRange(min=0), default=None, help="Stop after this long (default: Ctrl-C).")
@click.option("--append", is_flag=True, help="Add to an existing OUT (after its last whole record).")
@click.option("--overwrite", is_flag=True, help="Replace an existing OUT (once this run has received something).")
@click.option(
    "--curve-secret",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    metavar="NAME.key_secret",
    help="CURVE: our key pair, for a CURVE publisher; needs --curve-server-key.",
)
@click.option(
    "--curve-server-key",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    metavar="NAME.key",
    help="CURVE: the publisher's public key.",
)
@log_options
@config_option()
def record_command(
    out, connect, topics, seconds, append, overwrite, curve_secret, curve_server_key, log_level, log_json
) -> None:
    """Record every message of TOPIC(s) from the --connect publisher into OUT (an existing OUT needs --append
    or --overwrite)."""
    setup_logging("recording", log_level, log_json)
    if bool(curve_secret) != bool(curve_server_key):
        raise click.UsageError("CURVE needs both --curve-secret and --curve-server-key")
    if append and overwrite:
        raise click.UsageError("--append and --overwrite exclude each other")
    curve = CurveClient.from_files(curve_secret, curve_server_key) if curve_secret else None
    with Subscriber(connect, topics, latest_only=False, curve=curve) as sub:
        count = record_file(sub, out, overwrite=overwrite, append=append, duration_s=seconds, progress=True)
        stats = sub.stats
    if not count:
        raise PeerUnavailable(f"no message arrived from {connect}; {out} left as it was")
    click.echo(
        f"{out}: {count} messages{' added' if append else ''}, gaps {stats.sequence_gaps}, "
        f"restarts {stats.restarts}, decode errors {stats.decode_errors}"
    )


@cli.command("replay", cls=Command, context_settings=CONTEXT)
@click.argument("recording", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--publish", default=VERTS_ENDPOINT, metavar="ENDPOINT", help="Endpoint to bind and publish on.")
@click.option(
    "--speed",
    type=click.FloatRange(min=0),
    default=1.0,
    show_default=True,
    help="Pace relative to the original; 0 = as fast as possible.",
)
@click.option(
    "--wait-s",
    type=click.FloatRange(min=0),
    default=1.0,
    show_default=True,
    help="Pause after binding so subscribers can connect before the first message.",
)
@log_options
@config_option()
def replay_command(recording, publish, speed, wait_s, log_level, log_json) -> None:
    """Publish RECORDING's messages again, unchanged (original stream ids, seqs and capture times)."""
    setup_logging("recording", log_level, log_json)
    with Publisher(publish) as pub:
        time.sleep(wait_s)
        sent = replay(recording, pub, speed=speed or None, progress=True)
    click.echo(f"{recording}: sent {sent} messages on {pub.endpoint}")


@cli.command("info", cls=Command, context_settings=CONTEXT)
@click.argument("recording", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@config_option()
def info_command(recording) -> None:
    """Count RECORDING's records per topic and report a torn tail."""
    reader = RecordingReader(recording)
    topics: dict[str, int] = {}
    for _, message in reader.messages():
        topics[topic_of(message)] = topics.get(topic_of(message), 0) + 1
    click.echo(
        f"{recording}: {len(reader)} records over {reader.duration_s():.3f} s; "
        + ", ".join(f"{t} {n}" for t, n in sorted(topics.items()))
        + (f"; torn tail of {reader.torn_tail_bytes} bytes ignored" if reader.torn_tail_bytes else "")
    )


if __name__ == "__main__":
    cli()

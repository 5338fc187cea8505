"""Record control (protocol 1.1): start, stop, query and circle takes on a capture node's control socket.

A supervisor's tool (or a solver forwarding for it) sends `req.record.start` {slate, take,
description}, `req.record.stop`, `req.record.state` and `req.record.circle` {slate, take, circled};
every one is answered with a `record` reply saying whether it was accepted, why not, and the take it
is about (directory, timecodes, frames). This module defines and checks the messages; recording
takes is the capture node's job and never happens here.
"""

from dataclasses import dataclass
from typing import ClassVar, cast

from protocol.errors import ProtocolError
from protocol.fields import check_token, get, read_bool, read_float, read_int, read_str
from protocol.header import Header
from protocol.timecode import Timecode

MAX_TAKE = 999_999
MAX_DESCRIPTION_BYTES = 4096
MAX_DIRECTORY_BYTES = 4096
# Refusal codes; "ok" when accepted. Clients treat a code they do not know as "failed".
RECORD_CODES = (
    "ok",
    "already-recording",  # start while a take records (the reply describes that take)
    "not-recording",  # stop while idle (the reply describes the last take)
    "no-such-take",  # circle of a slate/take this node never recorded
    "take-exists",  # start of a slate/take whose directory already exists: never overwritten
    "no-source",  # start while no frames arrive
    "disk-full",  # start refused (or a take ended) for lack of space
    "failed",  # anything else; `reason` says what
)


@dataclass
class RecordStart:
    """Start a take. take=None: the node uses the number it proposes (RecordReply.next_take)."""

    KIND: ClassVar[str] = "record.start"
    header: Header
    slate: str
    take: int | None = None
    description: str | None = None

    @property
    def kind(self) -> str:
        return self.KIND

    @property
    def topic(self) -> str:
        return f"req.{self.KIND}"


@dataclass
class RecordCircle:
    """Mark a recorded take as good (circled=True) or take the mark back."""

    KIND: ClassVar[str] = "record.circle"
    header: Header
    slate: str
    take: int
    circled: bool = True

    @property
    def kind(self) -> str:
        return self.KIND

    @property
    def topic(self) -> str:
        return f"req.{self.KIND}"


@dataclass
class RecordReply:
    """The answer to every req.record.*: the outcome, the node's state after it, and the take it concerns."""

    TOPIC: ClassVar[str] = "record"
    header: Header
    accepted: bool
    code: str  # "ok" when accepted, else one of RECORD_CODES (or a newer one)
    reason: str  # for people: "" when accepted
    recording: bool  # whether a take is recording after this request
    slate: str | None = None  # the take this reply is about; None when the node has no take yet
    take: int | None = None
    directory: str | None = None  # take directory relative to the node's day directory, "/"-separated
    tc_start: Timecode | None = None  # timecode of the take's first frame
    tc_end: Timecode | None = None  # of its last frame; None while recording
    frames: int = 0  # frames written to the take so far
    circled: bool = False
    description: str | None = None
    next_take: int = 1  # the take number this node proposes next for this slate
    disk_free_bytes: int | None = None  # free space where takes are written; None = not reported
    bytes_per_s: float | None = None  # what a take writes per second at the current frame rate; None = unknown


def _take(obj, path, *, optional) -> int | None:
    return read_int(obj, "take", path, (1, MAX_TAKE), optional=optional, default=None)


def start_to_wire(m: RecordStart) -> dict:
    return {"slate": check_token(m.slate, "body.slate"), "take": m.take, "description": m.description}


def start_from_wire(header: Header, b: dict) -> RecordStart:
    return RecordStart(
        header,
        check_token(get(b, "slate", "body", str), "body.slate"),
        _take(b, "body", optional=True),
        read_str(b, "description", "body", optional=True, max_bytes=MAX_DESCRIPTION_BYTES),
    )


def circle_to_wire(m: RecordCircle) -> dict:
    return {"slate": check_token(m.slate, "body.slate"), "take": m.take, "circled": m.circled}


def circle_from_wire(header: Header, b: dict) -> RecordCircle:
    return RecordCircle(
        header,
        check_token(get(b, "slate", "body", str), "body.slate"),
        cast(int, _take(b, "body", optional=False)),  # not optional: read_int raises when it is missing
        read_bool(b, "circled", "body", optional=True, default=True),
    )


def reply_to_wire(m: RecordReply) -> dict:
    wire = {
        "accepted": m.accepted,
        "code": m.code,
        "reason": m.reason,
        "recording": m.recording,
        "slate": m.slate,
        "take": m.take,
        "dir": m.directory,
        "tc_start": None if m.tc_start is None else m.tc_start.to_wire(),
        "tc_end": None if m.tc_end is None else m.tc_end.to_wire(),
        "frames": m.frames,
        "circled": m.circled,
        "description": m.description,
        "next_take": m.next_take,
    }
    # Optional (readers that do not know them ignore them): only when the node measures them.
    if m.disk_free_bytes is not None:
        wire["disk_free"] = m.disk_free_bytes
    if m.bytes_per_s is not None:
        wire["bytes_per_s"] = float(m.bytes_per_s)
    return wire


def reply_from_wire(header: Header, b: dict) -> RecordReply:
    accepted = read_bool(b, "accepted", "body")
    code = read_str(b, "code", "body", max_bytes=64)
    if accepted != (code == "ok"):
        raise ProtocolError(
            "body.code", f"an {'accepted' if accepted else 'refused'} request cannot have code {code!r}"
        )
    reason = read_str(b, "reason", "body", max_bytes=MAX_DESCRIPTION_BYTES)
    recording = read_bool(b, "recording", "body")
    slate = get(b, "slate", "body", str, optional=True)
    tc_start, tc_end = b.get("tc_start"), b.get("tc_end")
    return RecordReply(
        header,
        accepted,
        code,
        reason,
        recording,
        None if slate is None else check_token(slate, "body.slate"),
        _take(b, "body", optional=True),
        read_str(b, "dir", "body", optional=True, max_bytes=MAX_DIRECTORY_BYTES),
        None if tc_start is None else Timecode.from_wire(tc_start, "body.tc_start"),
        None if tc_end is None else Timecode.from_wire(tc_end, "body.tc_end"),
        read_int(b, "frames", "body", (0, 2**63 - 1)),
        read_bool(b, "circled", "body"),
        read_str(b, "description", "body", optional=True, max_bytes=MAX_DESCRIPTION_BYTES),
        read_int(b, "next_take", "body", (1, MAX_TAKE)),
        read_int(b, "disk_free", "body", (0, 2**63 - 1), optional=True, default=None),
        _rate(b),
    )


def _rate(b: dict) -> float | None:
    value = read_float(b, "bytes_per_s", "body", optional=True)
    if value is not None and not 0 <= value < 1e15:
        raise ProtocolError("body.bytes_per_s", f"expected a non-negative number of bytes per second, got {value!r}")
    return None if value is None else float(value)

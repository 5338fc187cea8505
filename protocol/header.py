"""The header every message carries (PROTOCOL.md section 4) and its wire form.

Writers put `subj` first and always write all seven entries when a subject is set, so that
`subject_prefix` is a fixed byte string a SUB socket can filter on; readers look keys up by name
and never depend on the order. It must never read a clock: callers stamp headers (sockets.make_header).
"""

from dataclasses import dataclass
from typing import Any

import msgpack

from protocol.errors import ProtocolError
from protocol.fields import I64, U64, check_token, get, read_int
from protocol.timecode import Timecode

PROTOCOL_VERSION = (1, 1)


@dataclass
class Header:
    stream: int  # random u64 chosen when the sending node starts; a new value means a restart
    seq: int  # u64, +1 per data message on this stream and topic family
    t_capture_ns: int  # capture host's monotonic clock, ns
    t_wall_ns: int = 0  # capture host's UTC wall clock, ns since the Unix epoch (0 = unknown)
    timecode: Timecode | None = None
    version: tuple[int, int] = PROTOCOL_VERSION
    subject: str | None = None  # the actor this capture/solver pair serves (1.1); None = not named


def header_to_wire(h: Header) -> dict:
    wire: dict[str, Any] = {} if h.subject is None else {"subj": check_token(h.subject, "hdr.subj")}
    wire.update(
        {
            "ver": list(h.version),
            "stream": h.stream,
            "seq": h.seq,
            "t_cap_ns": h.t_capture_ns,
            "t_wall_ns": h.t_wall_ns,
            "tc": None if h.timecode is None else h.timecode.to_wire(),
        }
    )
    return wire


def header_from_wire(h) -> Header:
    if not isinstance(h, dict):
        raise ProtocolError("hdr", f"expected a map, got {type(h).__name__}")
    ver = get(h, "ver", "hdr", list)
    if len(ver) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 65536 for v in ver):
        raise ProtocolError("hdr.ver", f"expected [major, minor] integers, got {ver!r}")
    if ver[0] != PROTOCOL_VERSION[0]:
        raise ProtocolError(
            "hdr.ver",
            f"unsupported major version {ver[0]}.{ver[1]}; this reader speaks "
            f"{PROTOCOL_VERSION[0]}.x (upgrade the older side)",
        )
    stream = read_int(h, "stream", "hdr", U64)
    seq = read_int(h, "seq", "hdr", U64)
    t_capture_ns = read_int(h, "t_cap_ns", "hdr", I64)
    t_wall_ns = read_int(h, "t_wall_ns", "hdr", I64, optional=True)
    tc = h.get("tc")
    timecode = None if tc is None else Timecode.from_wire(tc, "hdr.tc")
    subject = h.get("subj")
    return Header(
        stream=stream,
        seq=seq,
        t_capture_ns=t_capture_ns,
        t_wall_ns=t_wall_ns,
        timecode=timecode,
        version=(ver[0], ver[1]),
        subject=None if subject is None else check_token(subject, "hdr.subj"),
    )


def topic_prefix(topic: str) -> bytes:
    """Leading bytes of every message with this topic: subscribe to these on a SUB socket."""
    return b"\x83" + msgpack.packb("topic") + msgpack.packb(topic)


def subject_prefix(topic: str, subject: str) -> bytes:
    """Leading bytes of every 1.1 message of this topic from this subject (header of 7 entries, subj first)."""
    return (
        topic_prefix(topic)
        + msgpack.packb("hdr")
        + b"\x87"
        + msgpack.packb("subj")
        + msgpack.packb(check_token(subject, "subject"))
    )

"""Typed protocol messages and the msgpack codec (PROTOCOL.md sections 3-8).

Every message is ONE msgpack map of exactly three entries, written in this order:
    {"topic": str, "hdr": {...}, "body": {...}}
The fixed first entry makes the leading bytes of a message a usable ZeroMQ subscription prefix
(see `topic_prefix`), while the message stays single-part so ZMQ_CONFLATE works. Unknown keys
inside "hdr" and "body" are ignored; an unknown major version is rejected. The 1.1 additions live
beside this module (rig.py, parts.py, record.py, header.py); this one dispatches every topic.
Decoding never trusts a declared size before checking it and raises only ProtocolError.
"""

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np

from protocol.arrays import MAX_ARRAY_BYTES, WIRE_DTYPES, decode_array, encode_array
from protocol.errors import ProtocolError
from protocol.fields import I64, U64, check_hash16, get, int_list, read_int, str_map
from protocol.header import PROTOCOL_VERSION, Header, header_from_wire, header_to_wire, subject_prefix, topic_prefix
from protocol.parts import (
    HEAVY_PARTS,
    PART_DTYPES,
    DescribePart,
    DescribePartRequest,
    PartInfo,
    part_from_wire,
    part_info_to_wire,
    part_request_from_wire,
    part_request_to_wire,
    part_to_wire,
    parts_from_wire,
)
from protocol.record import (
    RecordCircle,
    RecordReply,
    RecordStart,
    circle_from_wire,
    circle_to_wire,
    reply_from_wire,
    reply_to_wire,
    start_from_wire,
    start_to_wire,
)
from protocol.rig import Rig, RigWeights, rig_from_wire, rig_to_wire, weights_from_wire, weights_to_wire
from protocol.topology import topology_hash

__all__ = ["PROTOCOL_VERSION", "Header", "subject_prefix", "topic_prefix"]  # re-exported for older imports

MAX_MESSAGE_BYTES = 2 * MAX_ARRAY_BYTES
MAX_DEPTH = 32  # containers inside containers, the top-level map counting 1 (PROTOCOL.md section 11)
VERTEX_ENCODINGS = ("f32", "f16", "pca")
TOP_LEVEL_KEYS = ("topic", "hdr", "body")


@dataclass
class Frame:
    """A preprocessed camera frame, capture -> solver: gray u8, rows x columns (e.g. 240 x 320)."""

    TOPIC: ClassVar[str] = "frame"
    header: Header
    image: np.ndarray
    crop: tuple[int, int, int, int]  # x, y, w, h in source pixels
    source_size: tuple[int, int]  # w, h of the source frame
    take: str | None = None


@dataclass
class Preview(Frame):
    """A low-rate picture for operator screens; gray (H x W) or BGR (H x W x 3) u8."""

    TOPIC: ClassVar[str] = "preview"


@dataclass
class VertexFrame:
    """Solved vertices for one input frame, solver -> clients."""

    header: Header  # stream/seq are the solver's; capture time and timecode are carried from the frame
    encoding: str  # "f32": V x 3 f32 cm; "f16": V x 3 f16 cm; "pca": K f32 coefficients
    data: np.ndarray
    solve_ns: int  # inference duration on the solver, ns
    t_publish_ns: int  # solver host's monotonic clock when published, ns
    model_id: str
    topology_hash: str  # 16 lowercase hex digits (PROTOCOL.md section 8)
    source_stream: int
    source_seq: int
    confidence: float | None = None  # out-of-distribution distance; larger = less trustworthy

    @property
    def topic(self) -> str:
        return f"verts/{self.encoding}"


@dataclass
class Heartbeat:
    """Sent on a data socket when idle; header.seq repeats the last data seq so it never looks like a gap."""

    TOPIC: ClassVar[str] = "heartbeat"
    header: Header
    node: str  # "capture" | "solver" | other sender role
    state: str  # free text such as "idle", "waiting-for-frames", "source-lost"


@dataclass
class Request:
    """A control request with no fields of its own (REQ -> REP): kind is one of REQUEST_KINDS.

    `omit` (describe only, 1.1): heavy parts to leave out of the reply, fetched later by DescribePartRequest.
    """

    header: Header
    kind: str
    omit: tuple[str, ...] = ()

    @property
    def topic(self) -> str:
        return f"req.{self.kind}"


@dataclass
class DescribeReply:
    """The solver's model. triangles/rest/basis/mean are None when the request omitted them (1.1);
    `parts` then gives their dtype and shape, and DescribePartRequest fetches their bytes."""

    TOPIC: ClassVar[str] = "describe"
    header: Header
    model_id: str
    topology_hash: str
    units: str
    triangles: np.ndarray | None  # F x 3 u32
    rest: np.ndarray | None  # V x 3 f32, the template
    basis: np.ndarray | None  # K x 3V f32: vertices = mean + coeffs @ basis (row-major x0 y0 z0 x1 ...)
    mean: np.ndarray | None  # 3V f32
    mask: np.ndarray  # V u8, 1 = animated
    crop: tuple[int, int, int, int]
    source_size: tuple[int, int]
    input_hw: tuple[int, int]
    regions: dict[str, np.ndarray] = field(default_factory=dict)  # name -> u32 vertex indices
    encodings: list[str] = field(default_factory=list)  # topics the solver publishes
    meta: dict[str, str] = field(default_factory=dict)
    rig: Rig | None = None  # the blend-shape targets rig/weights frames refer to (1.1)
    parts: dict[str, PartInfo] = field(default_factory=dict)  # dtype and shape of omitted heavy parts

    @property
    def vertex_count(self) -> int:
        return len(self.mask)

    def part_info(self, name: str) -> PartInfo:
        array = getattr(self, name)
        if array is None:
            return self.parts[name]
        return PartInfo(PART_DTYPES[name], tuple(np.shape(array)))

    def part_bytes(self, name: str) -> bytes:
        """A heavy part's little-endian bytes, row-major: what req.describe.part slices."""
        array = getattr(self, name)
        if array is None:
            raise ValueError(f"describe of {self.model_id}: part {name} was omitted")
        return np.ascontiguousarray(array, dtype=WIRE_DTYPES[PART_DTYPES[name]]).tobytes()

    def without(self, names) -> "DescribeReply":
        """A copy leaving out the named heavy parts (unknown names ignored), their dtype and shape kept in `parts`."""
        dropped = [n for n in HEAVY_PARTS if n in set(names)]
        parts = {n: self.part_info(n) for n in HEAVY_PARTS}
        omitted: dict[str, Any] = dict.fromkeys(dropped)
        return dataclasses.replace(self, **omitted, parts=parts)

    def with_part(self, name: str, data: bytes) -> "DescribeReply":
        """A copy with an omitted part filled from its fetched bytes."""
        info = self.parts[name]
        if len(data) != info.nbytes:
            raise ProtocolError(f"body.{name}", f"expected {info.nbytes} bytes for {list(info.shape)}, got {len(data)}")
        array = np.frombuffer(bytes(data), dtype=WIRE_DTYPES[info.dtype]).reshape(info.shape)
        part: dict[str, Any] = {name: array}
        return dataclasses.replace(self, **part)


@dataclass
class StatsReply:
    TOPIC: ClassVar[str] = "stats"
    header: Header
    stats: dict  # str -> int | float | str


@dataclass
class Pong:
    TOPIC: ClassVar[str] = "pong"
    header: Header
    node: str


@dataclass
class ErrorReply:
    TOPIC: ClassVar[str] = "error"
    header: Header
    code: str  # "bad-request" | "unknown-request" | "unsupported-version" | "internal"
    message: str


# Requests without fields of their own; the others are DescribePartRequest, RecordStart, RecordCircle.
REQUEST_KINDS = ("describe", "stats", "ping", "record.stop", "record.state")
REQUEST_TYPES = (Request, DescribePartRequest, RecordStart, RecordCircle)
Message = (
    Frame
    | Preview
    | VertexFrame
    | Heartbeat
    | Request
    | DescribeReply
    | StatsReply
    | Pong
    | ErrorReply
    | RigWeights
    | DescribePartRequest
    | DescribePart
    | RecordStart
    | RecordCircle
    | RecordReply
)
_TOPIC_PROPERTY = (VertexFrame, *REQUEST_TYPES)


def topic_of(message: Message) -> str:
    return message.topic if isinstance(message, _TOPIC_PROPERTY) else message.TOPIC


# --- encoding -------------------------------------------------------------------------------------


def _describe_to_wire(m: DescribeReply) -> dict:
    v11 = tuple(m.header.version) >= (1, 1)
    body: dict[str, Any] = {"model": m.model_id, "topo": check_hash16(m.topology_hash, "body.topo"), "units": m.units}
    for name in HEAVY_PARTS:
        array = getattr(m, name)
        if array is not None:
            body[name] = encode_array(np.asarray(array, dtype=WIRE_DTYPES[PART_DTYPES[name]]))
        elif not v11:
            raise ProtocolError(f"body.{name}", "a 1.0 describe carries every part; omitting needs version 1.1")
    body.update(
        {
            "mask": encode_array(np.asarray(m.mask, dtype="u1")),
            "crop": list(m.crop),
            "src_size": list(m.source_size),
            "input_hw": list(m.input_hw),
            "regions": {k: encode_array(np.asarray(v, dtype="<u4")) for k, v in m.regions.items()},
            "encodings": list(m.encodings),
            "meta": dict(m.meta),
        }
    )
    if v11:  # a 1.0 describe is written exactly as 1.0 wrote it
        body["rig"] = None if m.rig is None else rig_to_wire(m.rig)
        body["parts"] = {name: part_info_to_wire(m.part_info(name)) for name in HEAVY_PARTS}
    elif m.rig is not None:
        raise ProtocolError("body.rig", "the rig needs protocol version 1.1")
    return body


def _request_to_wire(m: Request) -> dict:
    if not m.omit:
        return {}
    if m.kind != "describe":
        raise ProtocolError("body.omit", f"only req.describe omits parts, not req.{m.kind}")
    return {"omit": list(m.omit)}


def _body_to_wire(m: Message) -> dict:
    if isinstance(m, Frame):  # Preview too
        if np.asarray(m.image).dtype != np.uint8:
            raise ProtocolError("body.image.dtype", f"images travel as u8, got {np.asarray(m.image).dtype}")
        return {"image": encode_array(m.image), "crop": list(m.crop), "src_size": list(m.source_size), "take": m.take}
    if isinstance(m, VertexFrame):
        return {
            "data": encode_array(_vertex_payload(m)),
            "solve_ns": m.solve_ns,
            "t_pub_ns": m.t_publish_ns,
            "model": m.model_id,
            "topo": check_hash16(m.topology_hash, "body.topo"),
            "src_stream": m.source_stream,
            "src_seq": m.source_seq,
            "conf": None if m.confidence is None else float(m.confidence),
        }
    if isinstance(m, RigWeights):
        return weights_to_wire(m)
    if isinstance(m, Heartbeat):
        return {"node": m.node, "state": m.state}
    if isinstance(m, Request):
        return _request_to_wire(m)
    if isinstance(m, DescribePartRequest):
        return part_request_to_wire(m)
    if isinstance(m, RecordStart):
        return start_to_wire(m)
    if isinstance(m, RecordCircle):
        return circle_to_wire(m)
    if isinstance(m, DescribeReply):
        return _describe_to_wire(m)
    if isinstance(m, DescribePart):
        return part_to_wire(m)
    if isinstance(m, RecordReply):
        return reply_to_wire(m)
    if isinstance(m, StatsReply):
        return {"stats": dict(m.stats)}
    if isinstance(m, Pong):
        return {"node": m.node}
    if isinstance(m, ErrorReply):
        return {"code": m.code, "message": m.message}
    raise TypeError(f"not a protocol message: {type(m).__name__}")


def _vertex_payload(m: VertexFrame) -> np.ndarray:
    """The array exactly as the topic says it travels: a producer may hand f32 vertices to an f16 frame."""
    if m.encoding not in VERTEX_ENCODINGS:
        raise ProtocolError("encoding", f"expected one of {list(VERTEX_ENCODINGS)}, got {m.encoding!r}")
    data = np.asarray(m.data)
    if m.encoding == "pca":
        if data.ndim != 1:
            raise ProtocolError("body.data.shape", f"pca coefficients must be 1-D (K,), got {list(data.shape)}")
        return data.astype("<f4", copy=False)
    if data.ndim != 2 or data.shape[1] != 3:
        raise ProtocolError("body.data.shape", f"vertices must be V x 3, got {list(data.shape)}")
    return data.astype("<f4" if m.encoding == "f32" else "<f2", copy=False)


def to_wire(message: Message) -> dict:
    """The message as the msgpack map it travels as (topic, hdr, body), before packing."""
    return {"topic": topic_of(message), "hdr": header_to_wire(message.header), "body": _body_to_wire(message)}


def encode(message: Message) -> bytes:
    """One single-part msgpack message; "topic" is always the first key (see topic_prefix)."""
    return msgpack.packb(to_wire(message), use_bin_type=True)


# --- decoding -------------------------------------------------------------------------------------


def _stats_map(stats: dict) -> dict:
    for key, value in stats.items():
        if not isinstance(key, str):
            raise ProtocolError("body.stats", f"keys must be strings, got {key!r}")
        if not isinstance(value, bool | int | float | str):
            raise ProtocolError(
                f"body.stats.{key}", f"expected a number, boolean or string, got {type(value).__name__}"
            )
    return dict(stats)


def _frame_body(cls, header, b):
    image = decode_array(get(b, "image", "body", dict), "body.image", dtypes={"u8"})
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3)):
        raise ProtocolError("body.image.shape", f"expected H x W or H x W x 1|3, got {list(image.shape)}")
    return cls(
        header,
        image,
        int_list(b, "crop", "body", 4),
        int_list(b, "src_size", "body", 2),
        get(b, "take", "body", str, optional=True),
    )


def _verts_body(encoding, header, b):
    raw = get(b, "data", "body", dict)
    if encoding == "pca":
        data = decode_array(raw, "body.data", dtypes={"f32"}, ndim=1)
    else:
        data = decode_array(raw, "body.data", dtypes={encoding}, ndim=2, shape=(None, 3))
    conf = get(b, "conf", "body", (float, int), optional=True)
    return VertexFrame(
        header,
        encoding,
        data,
        solve_ns=read_int(b, "solve_ns", "body", I64),
        t_publish_ns=read_int(b, "t_pub_ns", "body", I64),
        model_id=get(b, "model", "body", str),
        topology_hash=check_hash16(get(b, "topo", "body", str), "body.topo"),
        source_stream=read_int(b, "src_stream", "body", U64),
        source_seq=read_int(b, "src_seq", "body", U64),
        confidence=None if conf is None else float(conf),
    )


def _describe_part(b, parts, name, shape):
    """One heavy part: the array when present (checked against `parts` if listed there), else parts' entry."""
    raw = b.get(name)
    if raw is None:
        if name not in parts:
            raise ProtocolError(f"body.{name}", "missing (and not listed in parts)")
        info = parts[name]
        for axis, (want, got) in enumerate(zip(shape, info.shape, strict=True)):
            if want is not None and want != got:
                raise ProtocolError(f"body.parts.{name}.shape", f"axis {axis} must be {want}, got {list(info.shape)}")
        return None, info
    array = decode_array(raw, f"body.{name}", dtypes={PART_DTYPES[name]}, ndim=len(shape), shape=shape)
    info = PartInfo(PART_DTYPES[name], tuple(array.shape))
    if name in parts and parts[name] != info:
        raise ProtocolError(f"body.parts.{name}", f"lists {list(parts[name].shape)}, the array is {list(info.shape)}")
    return array, info


def _describe_body(header, b):
    raw_parts = b.get("parts")
    parts = {} if raw_parts is None else parts_from_wire(raw_parts, "body.parts")
    tris, _ = _describe_part(b, parts, "triangles", (None, 3))
    rest, rest_info = _describe_part(b, parts, "rest", (None, 3))
    n = rest_info.shape[0]
    if tris is not None and tris.size and int(tris.max()) >= n:
        raise ProtocolError("body.triangles", f"index {int(tris.max())} out of range for {n} vertices")
    basis, _ = _describe_part(b, parts, "basis", (None, 3 * n))
    mean, _ = _describe_part(b, parts, "mean", (3 * n,))
    mask = decode_array(get(b, "mask", "body", dict), "body.mask", dtypes={"u8"}, shape=(n,))
    regions = {}
    for name, arr in get(b, "regions", "body", dict, optional=True, default={}).items():
        idx = decode_array(arr, f"body.regions.{name}", dtypes={"u32"}, ndim=1)
        if idx.size and int(idx.max()) >= n:
            raise ProtocolError(f"body.regions.{name}", f"index {int(idx.max())} out of range for {n} vertices")
        regions[name] = idx
    encodings = get(b, "encodings", "body", list, optional=True, default=[])
    if not all(isinstance(e, str) for e in encodings):
        raise ProtocolError("body.encodings", "expected a list of strings")
    model = get(b, "model", "body", str)
    topo = check_hash16(get(b, "topo", "body", str), "body.topo")
    units = get(b, "units", "body", str)
    crop = int_list(b, "crop", "body", 4)
    source_size = int_list(b, "src_size", "body", 2)
    input_hw = int_list(b, "input_hw", "body", 2)
    meta = str_map(get(b, "meta", "body", dict, optional=True, default={}), "body.meta")
    raw_rig = b.get("rig")
    rig = None if raw_rig is None else rig_from_wire(raw_rig, "body.rig")
    # Readers check the hash they will compare frames against (PROTOCOL.md section 8), when they have triangles.
    if tris is not None and topology_hash(n, tris) != topo:
        raise ProtocolError("body.topo", f"{topo} is not the hash of these {n} vertices and {len(tris)} triangles")
    return DescribeReply(
        header,
        model,
        topo,
        units,
        tris,
        rest,
        basis,
        mean,
        mask,
        crop,
        source_size,
        input_hw,
        regions,
        encodings,
        meta,
        rig,
        parts,
    )


def _request_body(kind, header, b) -> Request:
    if kind != "describe":
        return Request(header, kind)  # readers ignore entries of requests without fields
    omit = get(b, "omit", "body", list, optional=True, default=[])
    if not all(isinstance(name, str) for name in omit):
        raise ProtocolError("body.omit", f"expected a list of part names, got {omit[:8]!r}")
    return Request(header, kind, tuple(omit))


_BODIES: dict[str, Callable[[Header, dict], Message]] = {
    "frame": lambda h, b: _frame_body(Frame, h, b),
    "preview": lambda h, b: _frame_body(Preview, h, b),
    **{f"verts/{e}": functools.partial(_verts_body, e) for e in VERTEX_ENCODINGS},
    RigWeights.TOPIC: weights_from_wire,
    "heartbeat": lambda h, b: Heartbeat(h, get(b, "node", "body", str), get(b, "state", "body", str)),
    **{f"req.{k}": functools.partial(_request_body, k) for k in REQUEST_KINDS},
    f"req.{DescribePartRequest.KIND}": part_request_from_wire,
    f"req.{RecordStart.KIND}": start_from_wire,
    f"req.{RecordCircle.KIND}": circle_from_wire,
    "describe": _describe_body,
    DescribePart.TOPIC: part_from_wire,
    RecordReply.TOPIC: reply_from_wire,
    "stats": lambda h, b: StatsReply(h, _stats_map(get(b, "stats", "body", dict))),
    "pong": lambda h, b: Pong(h, get(b, "node", "body", str)),
    "error": lambda h, b: ErrorReply(h, get(b, "code", "body", str), get(b, "message", "body", str)),
}
TOPICS = tuple(_BODIES)


def _note(seen: set, key) -> bool:
    seen.add(key)
    return False


def _strict_map(pairs: list) -> dict:
    """msgpack object_pairs_hook: a repeated key or a key that is not a str makes the message malformed."""
    result = dict(pairs)
    if len(result) != len(pairs):
        seen: set = set()
        repeated = next(key for key, _ in pairs if key in seen or _note(seen, key))
        raise ProtocolError("message", f"a map repeats the key {repeated!r}")
    for key in result:
        if type(key) is not str:
            raise ProtocolError("message", f"map keys must be str, got {type(key).__name__}")
    return result


def _check_depth(value, depth: int = 1) -> None:
    if depth > MAX_DEPTH:
        raise ProtocolError("message", f"containers nested deeper than {MAX_DEPTH}")
    for item in value.values() if isinstance(value, dict) else value:
        if isinstance(item, dict | list):
            _check_depth(item, depth + 1)


def decode(data: bytes | memoryview) -> Message:
    """Decode one message; anything malformed raises ProtocolError naming the field. Arrays are read-only views."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise ProtocolError("message", f"{len(data)} bytes is over the {MAX_MESSAGE_BYTES}-byte limit")
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            object_pairs_hook=_strict_map,
            max_bin_len=MAX_ARRAY_BYTES,
            max_str_len=1 << 20,
            max_array_len=1 << 16,
            max_map_len=1 << 12,
            max_ext_len=0,
        )
    except ProtocolError:
        raise
    except Exception as error:  # msgpack raises several unrelated types for bad bytes
        raise ProtocolError("message", f"not a valid msgpack message ({type(error).__name__}: {error})") from None
    if not isinstance(obj, dict):
        raise ProtocolError("message", f"expected a msgpack map, got {type(obj).__name__}")
    _check_depth(obj)
    # Exactly these three keys in this order: anything else would never match a subscription prefix,
    # so a writer that sends it is broken and its message is refused rather than half-understood.
    if list(obj) != list(TOP_LEVEL_KEYS):
        raise ProtocolError(
            "message", f"expected a map of exactly {list(TOP_LEVEL_KEYS)} in that order, got keys {list(obj)[:8]!r}"
        )
    topic = obj["topic"]
    if not isinstance(topic, str):
        raise ProtocolError("topic", f"expected a string, got {type(topic).__name__}")
    header = header_from_wire(obj["hdr"])
    body = obj["body"]
    if not isinstance(body, dict):
        raise ProtocolError("body", f"expected a map, got {type(body).__name__}")
    reader = _BODIES.get(topic)
    if reader is None:
        raise ProtocolError("topic", f"unknown topic {topic[:64]!r}")
    return reader(header, body)

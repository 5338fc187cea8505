"""The rig on the wire (protocol 1.1): the targets `describe` lists and the `rig/weights` frames.

A rig is an ordered list of named blend-shape targets, each with a range, an optional ARKit curve
name, region and symmetric partner. `rig/weights` frames carry one float32 per target in that order;
the rig hash (over the names, in order) ties a frame to the describe that explains it. This module
defines the format and checks it; solving weights is the solver's business and never happens here.
"""

import hashlib
import math
import struct
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from protocol.arrays import decode_array, encode_array
from protocol.errors import ProtocolError
from protocol.fields import I64, U64, check_hash16, get, read_float, read_int, read_str
from protocol.header import Header

# Apple ARKit's 52 ARFaceAnchor.BlendShapeLocation names, as Live Link Face and MetaHuman use them.
# Listed by face part; the order carries no meaning on the wire.
ARKIT_NAMES = (
    "eyeBlinkLeft",
    "eyeLookDownLeft",
    "eyeLookInLeft",
    "eyeLookOutLeft",
    "eyeLookUpLeft",
    "eyeSquintLeft",
    "eyeWideLeft",
    "eyeBlinkRight",
    "eyeLookDownRight",
    "eyeLookInRight",
    "eyeLookOutRight",
    "eyeLookUpRight",
    "eyeSquintRight",
    "eyeWideRight",
    "jawForward",
    "jawLeft",
    "jawRight",
    "jawOpen",
    "mouthClose",
    "mouthFunnel",
    "mouthPucker",
    "mouthLeft",
    "mouthRight",
    "mouthSmileLeft",
    "mouthSmileRight",
    "mouthFrownLeft",
    "mouthFrownRight",
    "mouthDimpleLeft",
    "mouthDimpleRight",
    "mouthStretchLeft",
    "mouthStretchRight",
    "mouthRollLower",
    "mouthRollUpper",
    "mouthShrugLower",
    "mouthShrugUpper",
    "mouthPressLeft",
    "mouthPressRight",
    "mouthLowerDownLeft",
    "mouthLowerDownRight",
    "mouthUpperUpLeft",
    "mouthUpperUpRight",
    "browDownLeft",
    "browDownRight",
    "browInnerUp",
    "browOuterUpLeft",
    "browOuterUpRight",
    "cheekPuff",
    "cheekSquintLeft",
    "cheekSquintRight",
    "noseSneerLeft",
    "noseSneerRight",
    "tongueOut",
)
_ARKIT = frozenset(ARKIT_NAMES)
MAX_TARGETS = 4096
MAX_NAME_BYTES = 256


def rig_hash(names) -> str:
    """First 16 hex digits of SHA-256 over u32le N, then per name u32le byte length + its UTF-8 bytes."""
    digest = hashlib.sha256(struct.pack("<I", len(names)))
    for name in names:
        raw = name.encode("utf-8")
        digest.update(struct.pack("<I", len(raw)) + raw)
    return digest.hexdigest()[:16]


@dataclass(frozen=True)
class RigTarget:
    name: str
    range: tuple[float, float] = (0.0, 1.0)  # [min, max] of the weight; min < max, both finite
    arkit: str | None = None  # one of ARKIT_NAMES, at most one target per curve
    region: str | None = None  # filter group, e.g. "eyes", "brows", "mouth", "jaw"
    pair: str | None = None  # name of the mirrored target (mouthSmileLeft <-> mouthSmileRight)


@dataclass(frozen=True)
class Rig:
    targets: tuple[RigTarget, ...]

    @property
    def names(self) -> list[str]:
        return [t.name for t in self.targets]

    @property
    def hash(self) -> str:
        return rig_hash(self.names)

    def __post_init__(self):
        check_rig(self, "body.rig")


def check_rig(rig: Rig, path: str) -> None:
    """Every rule of PROTOCOL.md section 5 "rig", for the encoder and the decoder alike."""
    targets = rig.targets
    where = f"{path}.targets"
    if not 1 <= len(targets) <= MAX_TARGETS:
        raise ProtocolError(where, f"expected 1 to {MAX_TARGETS} targets, got {len(targets)}")
    seen: dict = {}
    curves: dict = {}
    for index, target in enumerate(targets):
        name = target.name
        if not isinstance(name, str) or not name or len(name.encode("utf-8")) > MAX_NAME_BYTES:
            raise ProtocolError(f"{where}.name", f"target {index}: expected 1-{MAX_NAME_BYTES} bytes, got {name!r}")
        if name in seen:
            raise ProtocolError(f"{where}.name", f"target {index}: {name!r} repeats target {seen[name]}")
        seen[name] = index
        low, high = target.range
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ProtocolError(
                f"{where}.range", f"target {name!r}: expected finite [min, max], min < max, got {[low, high]}"
            )
        if target.arkit is not None:
            if target.arkit not in _ARKIT:
                raise ProtocolError(f"{where}.arkit", f"target {name!r}: {target.arkit!r} is not an ARKit curve name")
            if target.arkit in curves:
                raise ProtocolError(
                    f"{where}.arkit",
                    f"target {name!r}: ARKit curve {target.arkit!r} is already {curves[target.arkit]!r}",
                )
            curves[target.arkit] = name
        if target.region is not None and not (0 < len(target.region.encode("utf-8")) <= 64):
            raise ProtocolError(f"{where}.region", f"target {name!r}: expected 1-64 bytes, got {target.region!r}")
    by_name = {t.name: t for t in targets}
    for target in targets:
        if target.pair is None:
            continue
        partner = by_name.get(target.pair)
        if partner is None or partner is target or partner.pair != target.name:
            raise ProtocolError(
                f"{where}.pair", f"target {target.name!r}: pair {target.pair!r} must name another target paired back"
            )


def rig_to_wire(rig: Rig) -> dict:
    return {
        "hash": rig.hash,
        "targets": [
            {
                "name": t.name,
                "range": [float(t.range[0]), float(t.range[1])],
                "arkit": t.arkit,
                "region": t.region,
                "pair": t.pair,
            }
            for t in rig.targets
        ],
    }


def _target_from_wire(obj, where: str) -> RigTarget:
    if not isinstance(obj, dict):
        raise ProtocolError(where, f"expected a map per target, got {type(obj).__name__}")
    name = get(obj, "name", where, str)
    span = get(obj, "range", where, list)
    if len(span) != 2 or not all(isinstance(v, float | int) and not isinstance(v, bool) for v in span):
        raise ProtocolError(f"{where}.range", f"target {name!r}: expected [min, max] numbers, got {span!r}")
    return RigTarget(
        name,
        (float(span[0]), float(span[1])),
        get(obj, "arkit", where, str, optional=True),
        get(obj, "region", where, str, optional=True),
        get(obj, "pair", where, str, optional=True),
    )


def rig_from_wire(obj, path: str = "body.rig") -> Rig:
    if not isinstance(obj, dict):
        raise ProtocolError(path, f"expected a map, got {type(obj).__name__}")
    declared = get(obj, "hash", path, str)
    targets = get(obj, "targets", path, list)
    rig = Rig(tuple(_target_from_wire(t, f"{path}.targets") for t in targets))
    if check_hash16(declared, f"{path}.hash") != rig.hash:
        raise ProtocolError(f"{path}.hash", f"{declared} does not match the target names (they hash to {rig.hash})")
    return rig


@dataclass
class RigWeights:
    """One frame of rig weights, solver -> clients (topic rig/weights, protocol 1.1)."""

    TOPIC: ClassVar[str] = "rig/weights"
    header: Header  # stream/seq are the solver's (the seq of the solve); capture time and timecode from the frame
    weights: np.ndarray  # (N,) float32, one per target in describe's rig order, finite
    solve_ns: int  # the solver's time for this frame (network and rig solve), ns
    t_publish_ns: int  # solver host's monotonic clock when published, ns
    model_id: str
    rig_hash: str  # Rig.hash of the rig these weights belong to
    source_stream: int
    source_seq: int
    confidence: float | None = None  # the vertex frame's out-of-distribution distance


def weights_to_wire(m: RigWeights) -> dict:
    data = np.asarray(m.weights)
    if data.ndim != 1:
        raise ProtocolError("body.data.shape", f"weights must be 1-D (N,), got {list(data.shape)}")
    data = data.astype("<f4", copy=False)
    if not np.all(np.isfinite(data)):
        raise ProtocolError("body.data", "weights must be finite (no NaN or infinity)")
    return {
        "data": encode_array(data),
        "solve_ns": m.solve_ns,
        "t_pub_ns": m.t_publish_ns,
        "model": m.model_id,
        "rig": check_hash16(m.rig_hash, "body.rig"),
        "src_stream": m.source_stream,
        "src_seq": m.source_seq,
        "conf": None if m.confidence is None else float(m.confidence),
    }


def weights_from_wire(header: Header, b: dict) -> RigWeights:
    data = decode_array(get(b, "data", "body", dict), "body.data", dtypes={"f32"}, ndim=1)
    if data.size > MAX_TARGETS:
        raise ProtocolError("body.data.shape", f"at most {MAX_TARGETS} weights, got {data.size}")
    if not np.all(np.isfinite(data)):
        raise ProtocolError("body.data", "weights must be finite (no NaN or infinity)")
    conf = read_float(b, "conf", "body", optional=True)
    return RigWeights(
        header,
        data,
        solve_ns=read_int(b, "solve_ns", "body", I64),
        t_publish_ns=read_int(b, "t_pub_ns", "body", I64),
        model_id=read_str(b, "model", "body"),
        rig_hash=check_hash16(read_str(b, "rig", "body"), "body.rig"),
        source_stream=read_int(b, "src_stream", "body", U64),
        source_seq=read_int(b, "src_seq", "body", U64),
        confidence=conf,
    )


def check_weights(frame: RigWeights, rig: Rig) -> np.ndarray:
    """The frame's weights, checked against the rig a describe gave: same hash, one weight per target."""
    if frame.rig_hash != rig.hash:
        raise ProtocolError("body.rig", f"weights for rig {frame.rig_hash}, the described rig is {rig.hash}")
    if frame.weights.shape != (len(rig.targets),):
        raise ProtocolError(
            "body.data.shape",
            f"expected {len(rig.targets)} weights for the described rig, got {list(frame.weights.shape)}",
        )
    return frame.weights

"""Live Link Face UDP packets: what the Live Link Face iOS app sends and Unreal's stock Live Link Face source
reads (docs/LIVELINK.md has the layout and the sources it was established from).

    packet = LiveLinkFacePacket(device_id, "anna", frame=tc.to_frame_count(), rate_num=30, rate_den=1,
                                values=arkit_values(rig, weights))
    data = encode_packet(packet)            # bytes for one UDP datagram
    decode_packet(data) == packet           # ProtocolError naming the field for anything else

Values are 61 float32: the 52 ARKit curves in CURVES order, then head yaw/pitch/roll and left and right
eye yaw/pitch/roll. This module only encodes and decodes; it never opens a socket.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from protocol.errors import ProtocolError
from protocol.rig import ARKIT_NAMES, Rig

VERSION = 6
# The curve order of the packet: ARKit's ARFaceAnchor.BlendShapeLocation as Live Link Face lists them
# (protocol.rig.ARKIT_NAMES keeps the same order; tests check it against pylivelinkface's enumeration).
CURVES = ARKIT_NAMES
ROTATIONS = (
    "headYaw",
    "headPitch",
    "headRoll",
    "leftEyeYaw",
    "leftEyePitch",
    "leftEyeRoll",
    "rightEyeYaw",
    "rightEyePitch",
    "rightEyeRoll",
)
VALUE_COUNT = len(CURVES) + len(ROTATIONS)  # 61
MAX_STRING_BYTES = 1024


@dataclass(frozen=True)
class LiveLinkFacePacket:
    device_id: str  # 36 characters (a UUID in text form) for readers that assume the app's fixed offsets
    subject: str
    frame: int  # frame number at the rate (our timecode's frame count)
    rate_num: int
    rate_den: int
    values: tuple[float, ...]  # VALUE_COUNT float32 values
    subframe: float = 0.0
    version: int = VERSION


def _string(text: str, field: str) -> bytes:
    raw = text.encode("utf-8")
    if len(raw) > MAX_STRING_BYTES:
        raise ProtocolError(field, f"at most {MAX_STRING_BYTES} bytes, got {len(raw)}")
    return struct.pack(">i", len(raw)) + raw


def encode_packet(p: LiveLinkFacePacket) -> bytes:
    values = np.asarray(p.values, dtype=">f4")
    if values.shape != (VALUE_COUNT,):
        raise ProtocolError("values", f"expected {VALUE_COUNT} values, got {values.shape}")
    if not np.all(np.isfinite(values)):
        raise ProtocolError("values", "values must be finite")
    return b"".join(
        (
            struct.pack(">B", p.version),
            _string(p.device_id, "device_id"),
            _string(p.subject, "subject"),
            struct.pack(">ifiiB", p.frame, p.subframe, p.rate_num, p.rate_den, VALUE_COUNT),
            values.tobytes(),
        )
    )


def _read_string(data: bytes, offset: int, field: str) -> tuple[str, int]:
    if offset + 4 > len(data):
        raise ProtocolError(field, f"packet ends at byte {len(data)} before the length at byte {offset}")
    (length,) = struct.unpack_from(">i", data, offset)
    if not 0 <= length <= MAX_STRING_BYTES or offset + 4 + length > len(data):
        raise ProtocolError(field, f"length {length} at byte {offset} does not fit the {len(data)}-byte packet")
    try:
        return data[offset + 4 : offset + 4 + length].decode("utf-8"), offset + 4 + length
    except UnicodeDecodeError:
        raise ProtocolError(field, "not valid UTF-8") from None


def decode_packet(data: bytes) -> LiveLinkFacePacket:
    if len(data) < 1 or data[0] != VERSION:
        raise ProtocolError("version", f"expected version byte {VERSION}, got {data[:1].hex() or 'nothing'}")
    device_id, offset = _read_string(data, 1, "device_id")
    subject, offset = _read_string(data, offset, "subject")
    tail = offset + 17 + 4 * VALUE_COUNT
    if len(data) != tail:
        raise ProtocolError("values", f"expected {tail} bytes for {VALUE_COUNT} values, got {len(data)}")
    frame, subframe, rate_num, rate_den, count = struct.unpack_from(">ifiiB", data, offset)
    if count != VALUE_COUNT:
        raise ProtocolError("count", f"expected {VALUE_COUNT} values, the packet says {count}")
    values = np.frombuffer(data, dtype=">f4", count=VALUE_COUNT, offset=offset + 17).astype(np.float32)
    return LiveLinkFacePacket(device_id, subject, frame, rate_num, rate_den, tuple(values.tolist()), subframe, data[0])


def arkit_values(rig: Rig, weights: np.ndarray) -> np.ndarray:
    """(..., 61) float32 packet values from (..., N) rig weights: each target with an ARKit name in its curve's
    slot, every other curve and every rotation 0."""
    weights = np.asarray(weights, dtype=np.float32)
    out = np.zeros(weights.shape[:-1] + (VALUE_COUNT,), dtype=np.float32)
    slot = {name: i for i, name in enumerate(CURVES)}
    for index, target in enumerate(rig.targets):
        if target.arkit is not None:
            out[..., slot[target.arkit]] = weights[..., index]
    return out


def missing_curves(rig: Rig) -> list[str]:
    """The ARKit curves no target of the rig drives (sent as 0)."""
    driven = {t.arkit for t in rig.targets}
    return [name for name in CURVES if name not in driven]

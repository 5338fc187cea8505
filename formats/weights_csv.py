"""Rig weights as CSV takes: the Live Link Face take layout that DCC importers read, and the rig's own names.

    write_livelink_csv(path, rig, weights, timecodes)   # Timecode, BlendShapeCount, 52 ARKit + 9 rotations
    write_rig_csv(path, rig, weights, timecodes)        # Timecode, then one column per rig target, own names

The Live Link Face app's take CSV (what Blender, Maya and MotionBuilder importers of those takes read): a
header row `Timecode,BlendShapeCount,EyeBlinkLeft,...,TongueOut,HeadYaw,HeadPitch,HeadRoll,LeftEyeYaw,
LeftEyePitch,LeftEyeRoll,RightEyeYaw,RightEyePitch,RightEyeRoll`, then one row per frame: the timecode as
`HH:MM:SS:FF.mmm` (frame and thousandths of a frame), the count 61, and 61 values. Curve columns are the
ARKit names with a capital first letter, in ARKit's BlendShapeLocation order as Live Link Face sends them
(protocol.livelink.CURVES). A curve the rig has no target for is 0 in every row; head and eye rotations
are 0 (facecap's vertices are head-stabilised). Both writers go through common.atomic: a path that cannot
be written raises OutputError naming it, and nothing half-written is left.
"""

from __future__ import annotations

import csv
import io

import numpy as np

from common.atomic import atomic_write
from common.errors import OutputError
from protocol.livelink import CURVES, VALUE_COUNT, arkit_values
from protocol.rig import Rig
from protocol.timecode import Timecode

ROTATION_COLUMNS = (
    "HeadYaw",
    "HeadPitch",
    "HeadRoll",
    "LeftEyeYaw",
    "LeftEyePitch",
    "LeftEyeRoll",
    "RightEyeYaw",
    "RightEyePitch",
    "RightEyeRoll",
)


def livelink_columns() -> list[str]:
    return ["Timecode", "BlendShapeCount"] + [c[0].upper() + c[1:] for c in CURVES] + list(ROTATION_COLUMNS)


def csv_timecode(tc: Timecode) -> str:
    return f"{tc}.000"


def _write(path, rows) -> None:
    text = io.StringIO(newline="")
    csv.writer(text, lineterminator="\n").writerows(rows)
    try:
        with atomic_write(path, "w") as fh:
            fh.write(text.getvalue())
    except OSError as error:
        raise OutputError(f"{path}: cannot write the weights CSV ({error.strerror or error})") from None


def _check(rig: Rig, weights: np.ndarray, timecodes) -> np.ndarray:
    weights = np.asarray(weights, dtype=np.float32)
    if weights.ndim != 2 or weights.shape[1] != len(rig.targets) or len(timecodes) != len(weights):
        raise ValueError(
            f"weights must be (T, {len(rig.targets)}) with one timecode per row, got {weights.shape} "
            f"and {len(timecodes)} timecodes"
        )
    return weights


def write_livelink_csv(path, rig: Rig, weights: np.ndarray, timecodes) -> None:
    weights = _check(rig, weights, timecodes)
    values = arkit_values(rig, weights)  # (T, 61)
    rows: list[list] = [livelink_columns()]
    for tc, row in zip(timecodes, values, strict=True):
        rows.append([csv_timecode(tc), VALUE_COUNT, *(f"{v:.6g}" for v in row)])
    _write(path, rows)


def write_rig_csv(path, rig: Rig, weights: np.ndarray, timecodes) -> None:
    weights = _check(rig, weights, timecodes)
    rows = [["Timecode", *rig.names]]
    for tc, row in zip(timecodes, weights, strict=True):
        rows.append([csv_timecode(tc), *(f"{v:.6g}" for v in row)])
    _write(path, rows)


def needs_rig_csv(rig: Rig) -> bool:
    """Whether the Live Link layout loses something: a target without an ARKit curve, or named otherwise."""
    return any(t.arkit is None or t.arkit != t.name for t in rig.targets)


def read_weights_csv(path) -> tuple[list[str], list[str], np.ndarray]:
    """(column names after Timecode, timecodes as text, values (T, C) float32) of either CSV."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    values = np.array([[float(v) for v in row[1:]] for row in body], dtype=np.float32).reshape(len(body), -1)
    return header[1:], [row[0] for row in body], values

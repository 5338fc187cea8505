"""The synthetic actor's blend-shape rig: one target per expression control, named as ARKit names it.

    rig = synth_rig(face)                         # formats.rig.ActorRig on the face's template
    truth = true_weights(rig, face, controls)     # (T, N) rig weights of a shot's (T, C) controls

Built only through FaceModel's public interface (`control_names`, `weights(**)`, `evaluate`,
`rest_vertices`), never from its internals: a target is `evaluate(weights(control=1)) - rest`, the
deformation of that control alone at full strength. Where the face deforms non-linearly (lids and jaw
rotate, eyeballs turn, controls interact), the rig is the linear part of that motion, as a real actor's
FACS rig is the linear part of a real face; the rig floor in `trainer eval` measures what it misses.
A signed control either splits into two targets (the jaw's sideways motion: ARKit's jawLeft/jawRight,
each from its own side) or stays one target with range [-1, 1] whose delta is the central difference
(f(+1) - f(-1)) / 2, the best linear fit of a symmetric motion. Must never change the face.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from formats.rig import ActorRig
from protocol.rig import Rig, RigTarget
from trainer.synth.face import CONTROL_REGIONS, SIGNED_CONTROLS, FaceModel

RIG_NOTE = (
    "the synthetic face's controls as blend shapes: each target is one control alone at full strength,\n"
    "the linear part of a face that deforms non-linearly (trainer/synth/rig.py)"
)


@dataclass(frozen=True)
class SynthTarget:
    name: str
    control: str
    side: int = 0  # +1 / -1: this target is one side of a signed control; 0: the control as it is
    arkit: str | None = None
    pair: str | None = None
    region: str | None = None  # None: the control's region in the face model


# The controls' ARKit equivalents (Apple's ARFaceAnchor.BlendShapeLocation, as Live Link Face sends them).
# L/R are the actor's own sides, as ARKit's Left/Right are. A control not listed becomes a target of its
# own name without an ARKit curve.
KNOWN_TARGETS = (
    SynthTarget("jawOpen", "jaw_open", arkit="jawOpen", region="jaw"),
    SynthTarget("jawLeft", "jaw_side", +1, "jawLeft", "jawRight", "jaw"),
    SynthTarget("jawRight", "jaw_side", -1, "jawRight", "jawLeft", "jaw"),
    SynthTarget("jawForward", "jaw_forward", arkit="jawForward", region="jaw"),
    SynthTarget("mouthSmileLeft", "lip_corner_pull_L", arkit="mouthSmileLeft", pair="mouthSmileRight"),
    SynthTarget("mouthSmileRight", "lip_corner_pull_R", arkit="mouthSmileRight", pair="mouthSmileLeft"),
    SynthTarget("mouthPucker", "pucker", arkit="mouthPucker"),
    SynthTarget("mouthFunnel", "funnel", arkit="mouthFunnel"),
    SynthTarget("mouthShrugUpper", "upper_lip_raise", arkit="mouthShrugUpper"),
    SynthTarget("mouthShrugLower", "lower_lip_raise", arkit="mouthShrugLower"),
    SynthTarget("eyeBlinkLeft", "blink_L", arkit="eyeBlinkLeft", pair="eyeBlinkRight"),
    SynthTarget("eyeBlinkRight", "blink_R", arkit="eyeBlinkRight", pair="eyeBlinkLeft"),
    SynthTarget("browOuterUpLeft", "brow_raise_L", arkit="browOuterUpLeft", pair="browOuterUpRight"),
    SynthTarget("browOuterUpRight", "brow_raise_R", arkit="browOuterUpRight", pair="browOuterUpLeft"),
    SynthTarget("browDownLeft", "brow_lower_L", arkit="browDownLeft", pair="browDownRight"),
    SynthTarget("browDownRight", "brow_lower_R", arkit="browDownRight", pair="browDownLeft"),
    SynthTarget("cheekPuff", "cheek_puff", arkit="cheekPuff"),
)


def synth_targets(control_names) -> list[SynthTarget]:
    """The rig's targets in control order: the known ones, then one per control not listed."""
    by_control: dict[str, list[SynthTarget]] = {}
    for target in KNOWN_TARGETS:
        by_control.setdefault(target.control, []).append(target)
    out = []
    for control in control_names:
        out.extend(by_control.get(control, [SynthTarget(control, control)]))
    return out


def _range(target: SynthTarget) -> tuple[float, float]:
    return (-1.0, 1.0) if target.side == 0 and target.control in SIGNED_CONTROLS else (0.0, 1.0)


def synth_rig(face: FaceModel, name: str = "synth") -> ActorRig:
    rest = face.rest_vertices.astype(np.float64)
    targets, deltas = [], []
    for t in synth_targets(face.control_names):
        if t.side:
            delta = face.evaluate(face.weights(**{t.control: float(t.side)})) - rest
        elif t.control in SIGNED_CONTROLS:
            plus = face.evaluate(face.weights(**{t.control: 1.0}))
            minus = face.evaluate(face.weights(**{t.control: -1.0}))
            delta = (plus.astype(np.float64) - minus) / 2.0
        else:
            delta = face.evaluate(face.weights(**{t.control: 1.0})) - rest
        region = t.region or CONTROL_REGIONS.get(t.control)
        targets.append(RigTarget(t.name, _range(t), t.arkit, region, t.pair))
        deltas.append(delta)
    return ActorRig(name, Rig(tuple(targets)), np.stack(deltas).astype(np.float32))


def true_weights(rig: ActorRig, control_names, controls: np.ndarray) -> np.ndarray:
    """(T, N) float32: the weight of every rig target that a shot's (T, C) controls amount to."""
    controls = np.asarray(controls, dtype=np.float32)
    index = {name: i for i, name in enumerate(control_names)}
    by_name = {t.name: t for t in synth_targets(control_names)}
    out = np.empty((len(controls), len(rig.names)), dtype=np.float32)
    for column, name in enumerate(rig.names):
        target = by_name[name]
        value = controls[:, index[target.control]]
        out[:, column] = np.maximum(value * target.side, 0.0) if target.side else value
    return out

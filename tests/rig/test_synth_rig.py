"""The synthetic actor ships its rig (one target per control, ARKit names) and the true weights per frame."""

import numpy as np

from formats.rigsolve import RigSolve, vertex_weights
from protocol.rig import ARKIT_NAMES
from trainer.actordir import check_actor
from trainer.synth.actor import actor_plan, shot_performance
from trainer.synth.face import FaceModel
from trainer.synth.rig import synth_rig, synth_targets, true_weights

SEED = 2


def test_the_actor_has_a_valid_rig_and_true_weights_for_every_frame(rig_actor_dir, rig_actor):
    assert check_actor(rig_actor_dir, decode="none") == []
    rig = rig_actor.rig
    face = FaceModel(SEED)
    assert rig.vertex_count == face.template.vertex_count
    arkit = [t.arkit for t in rig.rig.targets if t.arkit]
    assert set(arkit) <= set(ARKIT_NAMES) and {"jawOpen", "eyeBlinkLeft", "mouthSmileRight", "cheekPuff"} <= set(arkit)
    plans = {p.name: p for p in actor_plan(0.03, SEED)}
    for shot in rig_actor.shots:
        truth = np.load(shot.path / "rig_weights.npy")
        controls = shot_performance(plans[shot.name], SEED, 30.0)[0]
        assert truth.shape == (shot.frame_count, len(rig.names))
        np.testing.assert_array_equal(truth, true_weights(rig, face.control_names, controls))
        low, high = rig.ranges.T
        assert np.all(truth >= low) and np.all(truth <= high)


def test_each_target_is_its_control_alone_at_full_strength():
    face = FaceModel(SEED)
    rig = synth_rig(face)
    rest = face.rest_vertices
    index = rig.names.index("jawOpen")
    np.testing.assert_allclose(rest + rig.deltas[index], face.evaluate(face.weights(jaw_open=1.0)), atol=1e-5)
    left, right = rig.names.index("jawLeft"), rig.names.index("jawRight")
    np.testing.assert_allclose(rest + rig.deltas[right], face.evaluate(face.weights(jaw_side=-1.0)), atol=1e-5)
    assert rig.rig.targets[left].pair == "jawRight"
    signed = [t for t in rig.rig.targets if t.range == (-1.0, 1.0)]
    assert {t.name for t in signed} == {"gaze_x", "gaze_y"}


def test_weights_of_linear_controls_are_recovered_from_ground_truth_vertices():
    """Where the face is linear in a control, the rig solve gives back the control's value (to 0.01).
    The face without its non-linear detail (wrinkles and correctives make every control a little
    non-linear), so that most controls are exactly linear."""
    face = FaceModel(SEED, detail=False)
    rig = synth_rig(face)
    rest = face.rest_vertices
    solve = RigSolve(rig.deltas, rig.ranges, rest, vertex_weights(len(rest), face.template.mask))
    sources = {t.name: t for t in synth_targets(face.control_names)}
    linear = []
    for i, target in enumerate(rig.rig.targets):
        source = sources[target.name]
        vertices = face.evaluate(face.weights(**{source.control: 0.6 * (source.side or 1)}))
        if np.abs(vertices - (rest + 0.6 * rig.deltas[i])).max() < 1e-4:  # the face is linear in this control
            linear.append(target.name)
            weights = solve.solve(vertices)
            assert abs(weights[i] - 0.6) < 0.01 and np.abs(np.delete(weights, i)).max() < 0.01, target.name
    assert len(linear) >= len(rig.names) // 2, linear

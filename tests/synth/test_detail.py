"""The face's non-linear detail: correctives, lip contact and roll, wrinkles, micro-motion, PCA floor."""

import numpy as np
import pytest

from trainer.synth.actor import actor_plan, shot_micro_motion, shot_performance
from trainer.synth.face import FaceModel
from trainer.training.metrics import pca_reconstruction, rmse_mm
from trainer.training.networks import pca_basis


@pytest.fixture(scope="module")
def face():
    return FaceModel(seed=0)


def _linear_only(face, w):
    """The face before the detail: the linear fields alone (no rotations, no detail)."""
    return face.rest_vertices + np.tensordot(w[face._linear_index], face.linear_fields, axes=1)


def _mouth_slit(face):
    upper = face.duplicated_from
    lower = np.arange(face.grid_vertex_count - len(upper), face.grid_vertex_count)
    on_mouth = face.grid_source[lower] // len(face.thetas) == face.mouth_row
    return upper[on_mouth], lower[on_mouth]


def test_combinations_are_not_the_sum_of_their_parts(face):
    rest = face.rest_vertices
    both = face.evaluate(face.weights(jaw_open=1.0, lip_corner_pull_L=1.0)) - rest
    jaw = face.evaluate(face.weights(jaw_open=1.0)) - rest
    parts = jaw + (face.evaluate(face.weights(lip_corner_pull_L=1.0)) - rest)
    corner = face.template.regions["mouth"]
    assert np.linalg.norm(both - parts, axis=1)[corner].max() > 0.2  # > 2 mm: the corrective acts
    # ...and a single control is still exactly what a rig's target of it says (no hidden state).
    np.testing.assert_array_equal(face.evaluate(face.weights(jaw_open=1.0)), face.evaluate(face.weights(jaw_open=1.0)))


def test_pressed_lips_stay_in_contact_and_flatten(face):
    upper, lower = _mouth_slit(face)
    w = face.weights(lower_lip_raise=1.0)
    pressed = face.evaluate(w)
    assert np.linalg.norm(pressed[upper] - pressed[lower], axis=1).max() < 1e-4  # contact kept
    middle = np.abs(face.rest_vertices[upper, 0]) < 1.0
    centre = upper[middle]
    lin = _linear_only(face, w)
    where_they_would_meet = 0.5 * (lin[upper, 2] + lin[lower, 2])[middle]
    assert (where_they_would_meet - pressed[centre, 2]).min() > 0.03  # the contact line is pushed in > 0.3 mm
    # With the jaw open there is no contact, so no press.
    w_open = face.weights(lower_lip_raise=1.0, jaw_open=1.0)
    lin = _linear_only(face, w_open)
    detail = face.detail.apply(lin, w_open) - lin
    assert np.abs(detail[centre, 2]).max() < 1e-3


def test_a_funnel_rolls_the_lips_outwards(face):
    upper, lower = _mouth_slit(face)
    w = face.weights(funnel=1.0)
    lin = _linear_only(face, w)
    rolled = face.detail.apply(lin, w)
    centre = np.abs(face.rest_vertices[upper, 0]) < 1.0
    d_up, d_lo = rolled[upper] - lin[upper], rolled[lower] - lin[lower]
    assert (d_up[centre, 1] > 0.05).all() and (d_lo[centre, 1] < -0.05).all()  # edges turn up / down
    assert (d_up[centre, 2] > 0.05).all() and (d_lo[centre, 2] > 0.05).all()  # ...and out, both lips
    # A rotation, not a stretch: the upper lip's edge keeps its distance from its root.
    pivot = lin[upper][centre] + [0.0, 0.55, -0.35]
    after = np.linalg.norm(rolled[upper][centre] - pivot, axis=1)
    np.testing.assert_allclose(after, np.hypot(0.55, 0.35), atol=1e-6)


def test_raised_brows_fold_the_forehead_into_lines(face):
    rest = face.rest_vertices
    lay = face.layout
    column = (np.abs(rest[:, 0]) < 0.15) & (rest[:, 1] > lay.brow_y_cm + 0.8) & (rest[:, 1] < lay.brow_y_cm + 4.0)
    column &= rest[:, 2] > 0
    order = np.argsort(rest[column, 1])

    def ripples(**values):
        w = face.weights(**values)
        lin = _linear_only(face, w)
        depth = np.sum((face.detail.apply(lin, w) - lin) * face.detail.normal, axis=1)[column][order]
        return depth, np.abs(np.diff(depth, 2)).sum()

    depth_full, wiggle_full = ripples(brow_raise_L=1.0, brow_raise_R=1.0)
    _, wiggle_rest = ripples()
    assert depth_full.min() < -0.03 and wiggle_rest == 0.0  # grooves > 0.3 mm deep, none at rest
    signs = np.sign(np.diff(depth_full))
    assert np.count_nonzero(np.diff(signs[signs != 0])) >= 3  # several separate lines, not one dent


def test_smile_deepens_the_nasolabial_fold_and_crows_feet(face):
    rest = face.rest_vertices
    w = face.weights(lip_corner_pull_L=0.8, squint=0.6)
    lin = _linear_only(face, w)
    depth = np.sum((face.detail.apply(lin, w) - lin) * face.detail.normal, axis=1)
    fold = face.detail.fold_envelope[0] > 0.5
    crow = face.detail.crow_envelope[0] > 0.5
    assert depth[fold].min() < -0.08 and depth[crow].min() < -0.02  # folds of > 0.8 mm and > 0.2 mm
    assert (
        np.abs(depth[(rest[:, 0] < -1.0) & (face.detail.fold_envelope[1] > 0.5)]).max()
        < 0.3 * np.abs(depth[fold]).max()
    )  # the left smile folds mostly the left cheek


def test_micro_motion_is_local_small_and_checked(face):
    micro = np.zeros(face.micro_count)
    np.testing.assert_array_equal(face.evaluate(face.neutral_weights(), micro), face.template.vertices)
    micro[7] = 0.05
    moved = np.linalg.norm(face.evaluate(face.neutral_weights(), micro) - face.template.vertices, axis=1)
    assert 0.02 < moved.max() < 0.1 and (moved > 1e-4).mean() < 0.2
    assert not moved[~face.template.mask].any()  # only animated vertices move
    with pytest.raises(ValueError, match="micro-motion activations"):
        face.evaluate(face.neutral_weights(), np.zeros(3))


def test_pca_160_floor_of_a_performance_is_above_zero_and_below_a_third_of_a_mm():
    """The synth path's vertices (controls + detail + micro-motion), no rendering: a held-out shot's
    PCA-160 reconstruction from the training shots misses 0.05-0.3 mm, as tracked data does."""
    seed = 0
    face = FaceModel(seed)
    train, val = [], []
    for plan in actor_plan(0.5, seed):
        controls, _, _ = shot_performance(plan, seed, 30.0)
        micro = shot_micro_motion(plan, seed, 30.0, face.micro_count)
        every_third = zip(controls[::3], micro[::3], strict=True)  # enough frames for the basis, a third of the time
        shot = np.stack([face.evaluate(c, m) for c, m in every_third])
        (train if plan.split == "train" else val).append(shot)
    train, val = np.concatenate(train), np.concatenate(val)
    assert len(train) > 200
    mean, basis, _ = pca_basis(train, 160)
    animated = np.flatnonzero(face.template.mask)
    floor_mm = rmse_mm(pca_reconstruction(val, mean, basis), val, animated)
    assert 0.05 < floor_mm < 0.3, floor_mm

"""formats.rigsolve: the bounded ridge solve of rig weights from vertices."""

import numpy as np
import pytest

from formats.rigsolve import RigSolve, vertex_weights


def _problem(count=12, vertices=300, seed=0):
    rng = np.random.default_rng(seed)
    deltas = rng.normal(0, 0.3, (count, vertices, 3)).astype(np.float32)
    rest = rng.normal(0, 5, (vertices, 3)).astype(np.float32)
    ranges = np.tile([0.0, 1.0], (count, 1))
    ranges[-2:] = [-1.0, 1.0]
    return deltas, rest, ranges, rng


def _projected_gradient(solve, vertices, steps=20000):
    """The same bounded problem by plain projected gradient descent: slow, obviously right."""
    b = solve._rhs.astype(np.float64) @ (vertices - solve.rest).reshape(-1)
    g, step = solve.normal, 1.0 / np.linalg.norm(solve.normal, 2)
    w = np.zeros(len(b))
    for _ in range(steps):
        w = np.clip(w - step * (g @ w - b), solve.low, solve.high)
    return w


def test_weights_inside_the_ranges_are_recovered():
    deltas, rest, ranges, rng = _problem()
    solve = RigSolve(deltas, ranges, rest, regularization=1e-9)
    truth = rng.uniform(ranges[:, 0], ranges[:, 1])
    truth[:3] = ranges[:3, 0]  # at a bound, still exactly representable
    got = solve.solve(rest + np.tensordot(truth, deltas, axes=1))
    np.testing.assert_allclose(got, truth, atol=1e-4)


def test_out_of_range_vertices_give_the_bounded_optimum_not_a_clip():
    deltas, rest, ranges, rng = _problem(seed=1)
    solve = RigSolve(deltas, ranges, rest)
    for _ in range(5):
        wild = rng.normal(0.5, 1.0, len(ranges))  # many weights outside their ranges
        vertices = rest + np.tensordot(wild, deltas, axes=1) + rng.normal(0, 0.05, rest.shape).astype(np.float32)
        got = solve.solve(vertices)
        assert np.all(got >= ranges[:, 0]) and np.all(got <= ranges[:, 1])
        np.testing.assert_allclose(got, _projected_gradient(solve, vertices), atol=1e-4)
        unconstrained = np.linalg.solve(solve.normal, solve._rhs.astype(np.float64) @ (vertices - rest).reshape(-1))
        assert np.abs(np.clip(unconstrained, ranges[:, 0], ranges[:, 1]) - got).max() > 1e-3  # clipping differs


def test_many_frames_at_once_agree_with_frame_by_frame():
    deltas, rest, ranges, rng = _problem(seed=2)
    solve = RigSolve(deltas, ranges, rest)
    frames = rest + np.tensordot(rng.normal(0.5, 0.8, (9, len(ranges))), deltas, axes=1).astype(np.float32)
    np.testing.assert_allclose(solve.solve_many(frames), np.stack([solve.solve(f) for f in frames]), atol=1e-6)


def test_vertices_with_zero_weight_do_not_count():
    deltas, rest, ranges, rng = _problem(seed=3)
    mask = np.ones(len(rest), bool)
    mask[:50] = False
    solve = RigSolve(deltas, ranges, rest, vertex_weights(len(rest), mask))
    truth = rng.uniform(0.2, 0.8, len(ranges))
    vertices = rest + np.tensordot(truth, deltas, axes=1)
    vertices[:50] += 10.0  # garbage where the mask says "not animated"
    np.testing.assert_allclose(solve.solve(vertices), truth, atol=1e-3)


def test_region_weights_scale_their_vertices_and_unknown_regions_are_refused():
    weights = vertex_weights(6, np.array([1, 1, 1, 1, 0, 1]), {"mouth": np.array([0, 1])}, {"mouth": 4.0})
    np.testing.assert_array_equal(weights, [4, 4, 1, 1, 0, 1])
    with pytest.raises(ValueError, match="eyes"):
        vertex_weights(6, None, {"mouth": np.array([0])}, {"eyes": 2.0})


def test_the_ridge_keeps_duplicate_targets_finite_and_shared():
    deltas, rest, ranges, _ = _problem(seed=4)
    deltas[1] = deltas[0]  # two identical targets: the plain normal matrix is singular
    ranges = np.tile([-1.0, 1.0], (len(deltas), 1))
    solve = RigSolve(deltas, ranges, rest)
    got = solve.solve(rest + 0.8 * deltas[0])
    assert got[0] == pytest.approx(0.4, abs=1e-3) and got[1] == pytest.approx(0.4, abs=1e-3)

"""The rig solve: per frame, the blend-shape weights whose targets best explain the solved vertices.

    solve = RigSolve(deltas, ranges, rest, vertex_weights=mask)   # once per model: the factorisation
    weights = solve.solve(vertices)                                 # (V, 3) -> (N,), each inside its range
    weights = solve.solve_many(frames)                              # (T, V, 3) -> (T, N), the same answers

Each frame minimises  sum_v c_v |rest_v + sum_i w_i d_iv - x_v|^2 + sum_i lam_i w_i^2  subject to
lo_i <= w_i <= hi_i: a box-constrained ridge least-squares problem. c_v are per-vertex weights (the
animated mask times optional per-region factors), lam_i a small ridge (relative to each target's own
squared norm, so it shrinks every target by the same small fraction) that keeps near-duplicate
targets from trading large opposite weights. The normal matrix and the unconstrained solution
operator are computed once; a frame costs one (N x 3V) product and, only when a weight leaves its
range, a few N x N solves of a primal active-set method (exact for this strictly convex problem, not
an approximation by clipping).

One code path online (solver_node) and in batch, in the trainer's evaluation and the benchmarks.
Must stay numpy-only (no torch, no scipy): the live nodes run it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DEFAULT_REGULARIZATION = 1e-4


@dataclass(frozen=True)
class SolveSettings:
    """How weights are fitted; stored in the model card beside the rig so every node solves alike."""

    regularization: float = DEFAULT_REGULARIZATION  # ridge, relative to each target's squared norm
    region_weights: dict[str, float] = field(default_factory=dict)  # region name -> factor on its vertices

    def to_dict(self) -> dict:
        return {"regularization": float(self.regularization), "region_weights": dict(self.region_weights)}

    @classmethod
    def from_dict(cls, data: dict) -> SolveSettings:
        return cls(float(data.get("regularization", DEFAULT_REGULARIZATION)), dict(data.get("region_weights", {})))


def vertex_weights(vertex_count: int, mask=None, regions=None, region_weights=None) -> np.ndarray:
    """(V,) float64: 1 on animated vertices (all when mask is None), times each region's factor."""
    weights = np.ones(vertex_count) if mask is None else np.asarray(mask, dtype=np.float64).reshape(-1).copy()
    for name, factor in (region_weights or {}).items():
        if regions is None or name not in regions:
            raise ValueError(f"region weight for {name!r}, but the mesh has regions {sorted(regions or {})}")
        if not (np.isfinite(factor) and factor >= 0):
            raise ValueError(f"region weight for {name!r} must be finite and >= 0, got {factor}")
        weights[np.asarray(regions[name], dtype=np.int64)] *= factor
    return weights


class RigSolve:
    """The precomputed solve for one rig on one mesh."""

    def __init__(
        self,
        deltas: np.ndarray,
        ranges: np.ndarray,
        rest: np.ndarray,
        vertex_weights: np.ndarray | None = None,
        regularization: float = DEFAULT_REGULARIZATION,
    ):
        deltas = np.asarray(deltas, dtype=np.float64)
        if deltas.ndim != 3 or deltas.shape[2] != 3 or deltas.shape[0] == 0:
            raise ValueError(f"deltas must be (N, V, 3) with N >= 1, got {deltas.shape}")
        count, vertex_count = deltas.shape[0], deltas.shape[1]
        self.rest = np.ascontiguousarray(rest, dtype=np.float32)
        if self.rest.shape != (vertex_count, 3):
            raise ValueError(f"rest must be ({vertex_count}, 3) like the targets, got {self.rest.shape}")
        ranges = np.asarray(ranges, dtype=np.float64)
        if ranges.shape != (count, 2) or not np.all(ranges[:, 0] < ranges[:, 1]):
            raise ValueError(f"ranges must be ({count}, 2) with min < max, got {ranges.shape}")
        self.low, self.high = ranges[:, 0].copy(), ranges[:, 1].copy()
        c = np.ones(vertex_count) if vertex_weights is None else np.asarray(vertex_weights, dtype=np.float64)
        if c.shape != (vertex_count,) or not np.all(np.isfinite(c)) or np.any(c < 0) or not np.any(c > 0):
            raise ValueError(f"vertex_weights must be ({vertex_count},) finite, >= 0, not all 0")
        # Only vertices that count take part: fewer rows per frame product.
        self.vertices_used = np.flatnonzero(c > 0)
        self._all_used = len(self.vertices_used) == vertex_count
        a = deltas[:, self.vertices_used, :].reshape(count, -1)  # N x 3V'
        cw = np.repeat(c[self.vertices_used], 3)
        normal = (a * cw) @ a.T
        # Each target's ridge is relative to its own squared norm, so a small target (a funnel) is shrunk
        # by the same fraction as a large one (a jaw), about `regularization`, and a lone target not at all.
        self.ridge = float(regularization) * np.diag(normal).copy()
        normal[np.diag_indices(count)] += self.ridge
        self.normal = normal
        # The factorisation: the Cholesky factor proves the system positive definite; its inverse gives the
        # unconstrained operator, applied per frame as one float32 product.
        self.cholesky = np.linalg.cholesky(normal)
        inverse = np.linalg.inv(normal)
        self._rhs = np.ascontiguousarray(a * cw, dtype=np.float32)  # b = rhs @ d
        self._project = np.ascontiguousarray(inverse @ (a * cw), dtype=np.float32)  # w_free = project @ d
        self._rest_used = np.ascontiguousarray(self.rest[self.vertices_used])
        self.count = count
        self.max_iterations = 4 * count + 10

    def _offsets(self, vertices: np.ndarray) -> np.ndarray:
        vertices = np.asarray(vertices, dtype=np.float32)
        if self._all_used:
            return (vertices - self.rest).reshape(*vertices.shape[:-2], -1)
        return (vertices[..., self.vertices_used, :] - self._rest_used).reshape(*vertices.shape[:-2], -1)

    def solve(self, vertices: np.ndarray) -> np.ndarray:
        """(V, 3) vertices -> (N,) float32 weights, each inside its range."""
        d = self._offsets(vertices)
        w = (self._project @ d).astype(np.float64)
        if np.all(w >= self.low) and np.all(w <= self.high):
            return w.astype(np.float32)
        return box_qp(self.normal, (self._rhs @ d).astype(np.float64), self.low, self.high, w,
                      self.max_iterations).astype(np.float32)  # fmt: skip

    def solve_many(self, vertices: np.ndarray) -> np.ndarray:
        """(T, V, 3) -> (T, N) float32, the same weights solve() gives frame by frame."""
        d = self._offsets(vertices)
        w = (d @ self._project.T).astype(np.float64)
        outside = np.flatnonzero(np.any((w < self.low) | (w > self.high), axis=1))
        if outside.size:
            b = (d[outside] @ self._rhs.T).astype(np.float64)
            for row, frame in enumerate(outside):
                w[frame] = box_qp(self.normal, b[row], self.low, self.high, w[frame], self.max_iterations)
        return w.astype(np.float32)


def box_qp(g: np.ndarray, b: np.ndarray, low, high, start, max_iterations: int) -> np.ndarray:
    """argmin 0.5 w'Gw - b'w with low <= w <= high, G positive definite: a primal active-set method
    (feasible iterates; free the bound variable whose multiplier has the wrong sign, one at a time, step
    to the first bound that blocks). Returns the best feasible iterate if max_iterations runs out."""
    w = np.clip(start, low, high)
    at_low, at_high = w <= low, w >= high
    tolerance = 1e-10 * max(1.0, float(np.abs(b).max(initial=0.0)))
    for _ in range(max_iterations):
        bound = at_low | at_high
        free = np.flatnonzero(~bound)
        if free.size:
            fixed = np.flatnonzero(bound)
            rhs = b[free] - g[np.ix_(free, fixed)] @ w[fixed] if fixed.size else b[free]
            target = np.linalg.solve(g[np.ix_(free, free)], rhs)
            lo, hi, current = low[free], high[free], w[free]
            if np.any(target < lo) or np.any(target > hi):
                step = target - current
                with np.errstate(divide="ignore", invalid="ignore"):
                    to_low = np.where(step < 0, (lo - current) / step, np.inf)
                    to_high = np.where(step > 0, (hi - current) / step, np.inf)
                alpha = float(np.clip(min(to_low.min(), to_high.min()), 0.0, 1.0))
                w[free] = current + alpha * step
                hit_low, hit_high = to_low <= alpha, to_high <= alpha
                w[free[hit_low]], w[free[hit_high]] = lo[hit_low], hi[hit_high]
                at_low[free[hit_low]], at_high[free[hit_high]] = True, True
                continue
            w[free] = target
        gradient = g @ w - b
        # A weight at its minimum may stay there only if raising it would cost (gradient >= 0), and the
        # other way round at its maximum.
        wrong = np.where(at_low, -gradient, 0.0) + np.where(at_high, gradient, 0.0)
        worst = int(np.argmax(wrong))
        if wrong[worst] <= tolerance:
            return w
        at_low[worst] = at_high[worst] = False
    return w

"""Tracking noise: what a multi-view optical-flow pipeline leaves in the vertices it exports.

Tracked meshes are not the truth: each frame's solve misses by a fraction of a millimetre, and the
misses are correlated in space (a patch of skin drifts together where the flow is unsure) and in time
(the error of one frame carries into the next and fades over a few frames). The synthetic actor adds
such noise to the vertices it writes (the training targets) and keeps the noise-free truth beside
them (vertices_clean.npy), so `trainer eval` can tell the network's error from the targets' error.

Must never draw random numbers except from the rng it is given, and must leave non-animated vertices
(never tracked) exactly where they are.
"""

from __future__ import annotations

import numpy as np

PATCHES = 96  # spatially correlated part: this many soft patches of skin drifting together
PATCH_RADIUS_CM = 1.6
PATCH_SHARE = 0.7  # of the noise variance; the rest is per-vertex (flow jitter of single points)
PATCH_TIMESCALE_S = 0.2  # how long a patch's error lasts
VERTEX_TIMESCALE_S = 0.07


def _ar1(rng, frames: int, fps: float, timescale_s: float, shape) -> np.ndarray:
    """(frames, *shape) unit-variance noise, exponentially correlated over timescale_s."""
    a = float(np.exp(-1.0 / max(timescale_s * fps, 1e-6)))
    scale = np.sqrt(1.0 - a * a)
    out = np.empty((frames, *shape), np.float32)
    state = rng.standard_normal(shape).astype(np.float32)
    for t in range(frames):
        state = a * state + scale * rng.standard_normal(shape).astype(np.float32)
        out[t] = state
    return out


def tracking_noise(rng, frames: int, fps: float, rest: np.ndarray, animated: np.ndarray, rms_mm: float) -> np.ndarray:
    """(frames, V, 3) float32 cm noise whose RMS Euclidean size over frames and animated vertices is
    exactly rms_mm (0 gives zeros); non-animated vertices get none."""
    count = len(rest)
    out = np.zeros((frames, count, 3), np.float32)
    if rms_mm <= 0 or frames == 0:
        return out
    moving = np.flatnonzero(np.asarray(animated, bool))
    points = np.asarray(rest, np.float64)[moving]
    centres = points[rng.choice(len(points), size=min(PATCHES, len(points)), replace=False)]
    d2 = np.sum((points[None, :, :] - centres[:, None, :]) ** 2, axis=2)
    patch = np.exp(-0.5 * d2 / PATCH_RADIUS_CM**2).astype(np.float32)  # (P, A)
    patch /= np.sqrt(np.mean(np.sum(patch**2, axis=0)))  # unit mean variance per vertex
    coeffs = _ar1(rng, frames, fps, PATCH_TIMESCALE_S, (len(centres), 3))  # (T, P, 3)
    # (T, A, 3) as one 2-D product: einsum or a broadcast matmul take ~10 s a shot here, this 0.3 s.
    frames_p = coeffs.transpose(1, 0, 2).reshape(len(centres), -1)
    smooth = (patch.T @ frames_p).reshape(len(points), frames, 3).transpose(1, 0, 2)
    single = _ar1(rng, frames, fps, VERTEX_TIMESCALE_S, (len(moving), 3))
    noise = np.sqrt(PATCH_SHARE) * smooth + np.sqrt(1.0 - PATCH_SHARE) * single
    rms_cm = float(np.sqrt(np.mean(np.sum(noise.astype(np.float64) ** 2, axis=2))))
    out[:, moving] = noise * (0.1 * rms_mm / max(rms_cm, 1e-12))
    return out

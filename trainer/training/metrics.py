"""Accuracy figures of a face model, in millimetres, as the paper defines them.

RMSE (paper, SPEC.md "Results"): sqrt of the mean over frames and animated vertices of the squared
Euclidean distance between predicted and true vertex positions. With positions in cm this is
10 * sqrt(3 * MSE) mm, where MSE is the training loss (mean over x, y, z coordinates): the paper's
0.0028 cm^2 loss is its 0.92 mm RMSE.

Temporal jitter: the RMS over frames and animated vertices of the second difference
p[t+1] - 2 p[t] + p[t-1] (mm per frame^2) within each shot, for the prediction and the ground truth;
a per-frame network that jitters shows a prediction figure well above the ground truth's.

Must never: depend on torch; every function takes plain arrays (T, V, 3) in cm.
"""

import numpy as np

CM_TO_MM = 10.0


def loss_to_rmse_mm(mse_cm2: float) -> float:
    """Training loss (per-coordinate MSE, cm^2) -> the paper's per-vertex RMSE in mm."""
    return CM_TO_MM * float(np.sqrt(3.0 * mse_cm2))


def squared_distance_cm2(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(T, V) squared Euclidean distance."""
    diff = np.asarray(pred, np.float64) - np.asarray(truth, np.float64)
    return np.einsum("tvc,tvc->tv", diff, diff)


def rmse_mm(pred, truth, vertices=None) -> float:
    d2 = squared_distance_cm2(pred, truth)
    if vertices is not None:
        d2 = d2[:, vertices]
    return CM_TO_MM * float(np.sqrt(d2.mean())) if d2.size else float("nan")


def per_frame_rmse_mm(pred, truth, vertices=None) -> np.ndarray:
    d2 = squared_distance_cm2(pred, truth)
    if vertices is not None:
        d2 = d2[:, vertices]
    return CM_TO_MM * np.sqrt(d2.mean(axis=1))


def per_vertex_error_mm(pred, truth) -> np.ndarray:
    """(T, V) Euclidean error in mm, for heat maps."""
    return CM_TO_MM * np.sqrt(squared_distance_cm2(pred, truth))


def region_rmse_mm(pred, truth, regions: dict, mask: np.ndarray) -> dict[str, float]:
    """RMSE over the animated vertices of each region (mouth, eyes, brows, rest)."""
    animated = np.asarray(mask, bool)
    out = {}
    for name, indices in regions.items():
        indices = np.asarray(indices, np.int64)
        indices = indices[animated[indices]]
        if len(indices):
            out[name] = rmse_mm(pred, truth, indices)
    return out


def jitter_mm(vertices: np.ndarray, shot_slices, animated: np.ndarray) -> float:
    """RMS second difference (mm / frame^2) within shots over animated vertices."""
    total, count = 0.0, 0
    for sl in shot_slices:
        v = np.asarray(vertices[sl], np.float64)[:, animated]
        if len(v) < 3:
            continue
        accel = v[2:] - 2 * v[1:-1] + v[:-2]
        total += float(np.einsum("tvc,tvc->", accel, accel))
        count += accel.shape[0] * accel.shape[1]
    return CM_TO_MM * float(np.sqrt(total / count)) if count else float("nan")


def pca_reconstruction(truth: np.ndarray, mean: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Best approximation of each true mesh in the PCA basis (orthonormal rows): the floor of the output layer."""
    flat = np.asarray(truth, np.float64).reshape(len(truth), -1) - mean
    recon = (flat @ basis.T.astype(np.float64)) @ basis.astype(np.float64) + mean
    return recon.reshape(truth.shape).astype(np.float32)

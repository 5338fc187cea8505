"""`trainer eval`'s rig figures, for a model whose card carries a rig (formats.rigsolve, as the solver solves).

- rig floor: vertex RMSE (mm) of the best rig fit to the ground-truth vertices: what the rig cannot show
  even from perfect vertices (the non-linear part of the face, detail beyond the targets);
- rig through the network: vertex RMSE of the rig fit to the network's vertices, against the truth;
- weight RMSE against the true weights (`shots/<name>/rig_weights.npy`, the synthetic actor writes them):
  of the weights solved from the network's vertices, and of those solved from the ground truth.
Numpy only; must never change the validation frames or the model.
"""

from __future__ import annotations

import numpy as np

from formats.rigsolve import RigSolve, SolveSettings, vertex_weights
from protocol.model_card import ModelCard
from trainer.training import metrics

TRUE_WEIGHTS = "rig_weights.npy"


def rig_solve(card: ModelCard) -> RigSolve:
    settings = SolveSettings.from_dict(card.rig_solve)
    ranges = np.array([t.range for t in card.rig.targets], dtype=np.float64)
    weights = vertex_weights(card.vertex_count, card.mask, card.regions, settings.region_weights)
    return RigSolve(card.rig_deltas, ranges, card.rest, weights, settings.regularization)


def true_val_weights(actor, val, max_val_frames: int) -> np.ndarray | None:
    """(T, N) true weights of the validation frames in `val`'s order, or None where a shot has none."""
    shots = {s.name: s for s in actor.val_shots}
    rows = []
    for name in val.shot_names:
        path = shots[name].path / TRUE_WEIGHTS if name in shots else None
        if path is None or not path.is_file():
            return None
        rows.append(np.load(path))
    full = np.concatenate(rows) if rows else np.zeros((0, 0), np.float32)
    if len(full) != len(val):  # the validation set was subsampled evenly: take the same frames
        keep = np.unique(np.linspace(0, len(full) - 1, max_val_frames).round().astype(np.int64))
        if len(keep) != len(val):
            return None
        full = full[keep]
    return full


def rig_figures(card: ModelCard, pred: np.ndarray, truth: np.ndarray, true_weights: np.ndarray | None) -> dict:
    solve = rig_solve(card)
    animated = np.flatnonzero(card.mask.astype(bool))
    deltas = card.rig_deltas

    def fit(vertices):
        weights = np.concatenate([solve.solve_many(vertices[i : i + 512]) for i in range(0, len(vertices), 512)])
        return weights, card.rest + np.tensordot(weights, deltas, axes=1)

    from_truth, floor = fit(truth)
    from_network, through = fit(pred)
    out = {
        "targets": len(card.rig.targets),
        "rig_floor_rmse_mm": metrics.rmse_mm(floor, truth, animated),
        "rig_through_network_rmse_mm": metrics.rmse_mm(through, truth, animated),
        "weights_rmse": None,
        "weights_from_truth_rmse": None,
    }
    if true_weights is not None and true_weights.shape == from_network.shape:
        out["weights_rmse"] = float(np.sqrt(np.mean((from_network - true_weights) ** 2)))
        out["weights_from_truth_rmse"] = float(np.sqrt(np.mean((from_truth - true_weights) ** 2)))
        out["weights_rmse_per_target"] = {
            t.name: float(np.sqrt(np.mean((from_network[:, i] - true_weights[:, i]) ** 2)))
            for i, t in enumerate(card.rig.targets)
        }
    return out


def report_lines(figures: dict) -> list[str]:
    lines = [
        f"Rig ({figures['targets']} targets, solved as the solver node solves them):",
        "",
        "| figure | value |",
        "|---|---|",
        f"| rig floor (best rig fit to the ground truth), mm | {figures['rig_floor_rmse_mm']:.3f} |",
        f"| rig through the network, mm | {figures['rig_through_network_rmse_mm']:.3f} |",
    ]
    if figures.get("weights_rmse") is not None:
        lines += [
            f"| weight RMSE, network vs true weights | {figures['weights_rmse']:.4f} |",
            f"| weight RMSE, solved from the ground truth | {figures['weights_from_truth_rmse']:.4f} |",
        ]
    return [*lines, ""]

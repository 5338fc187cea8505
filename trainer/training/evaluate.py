"""`trainer eval`: the exported model.onnx, run by onnxruntime as the solver runs it, on the validation shots.

Figures (all in mm, over animated vertices; definitions in `metrics`): the network's RMSE beside two
baselines on the same frames, the mean training face and the PCA-160 reconstruction of the ground truth
(the floor of the output basis); RMSE per region; temporal jitter of prediction and ground truth. Writes
eval.json, report.md and plots/{convergence,per_frame_rmse,worst_frames}.png into the run folder.

Must never: augment, or evaluate a different network than the exported file.
"""

from pathlib import Path

import numpy as np
import onnxruntime as ort
from onnxruntime.capi.onnxruntime_pybind11_state import Fail, InvalidArgument, InvalidGraph, InvalidProtobuf, NoSuchFile
from tqdm import tqdm

from common.atomic import atomic_write
from common.names import safe_name
from common.ownership import FileRecord, OutputRecord, claim_output
from formats.model_file import onnx_source, read_card
from protocol.model_card import ModelCard
from trainer.training import metrics, plots, rig_eval
from trainer.training.data import load_data, open_actor
from trainer.training.dataset import subsample_indices
from trainer.training.runs import RunError, read_metrics, read_options, write_json


def open_session(model_path) -> ort.InferenceSession:
    """An onnxruntime session of a model file; a file onnxruntime cannot load is a RunError naming it."""
    try:
        return ort.InferenceSession(onnx_source(model_path), providers=["CPUExecutionProvider"])
    except (Fail, InvalidArgument, InvalidGraph, InvalidProtobuf, NoSuchFile) as error:
        reason = str(error).split(" : ")[-1].strip()
        raise RunError(f"{model_path}: not a loadable ONNX model ({reason}); rerun `trainer export`") from None


def run_onnx(
    model_path, images: np.ndarray, batch_size: int = 64, desc: str | None = "eval"
) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, coeffs) of a model.onnx for uint8 images (T, H, W)."""
    session = open_session(model_path)
    outs_v, outs_c = [], []
    for start in tqdm(
        range(0, len(images), batch_size),
        desc=desc,
        unit="batch",
        leave=False,
        disable=desc is None,
        dynamic_ncols=True,
    ):
        batch = np.ascontiguousarray(images[start : start + batch_size])[:, None]
        v, c = session.run(["vertices", "coeffs"], {"image": batch})
        outs_v.append(v)
        outs_c.append(c)
    return np.concatenate(outs_v), np.concatenate(outs_c)


def accuracy_figures(
    pred: np.ndarray,
    truth: np.ndarray,
    pca_mean: np.ndarray,
    pca_basis: np.ndarray,
    mask: np.ndarray,
    regions: dict,
    shot_slices: list[slice],
    clean: np.ndarray | None = None,
) -> dict:
    """All figures of `trainer eval` for predictions vs ground truth (T, V, 3) cm; with `clean` (the
    noise-free truth beside tracked targets), the same against it under "vs_clean"."""
    animated = np.flatnonzero(np.asarray(mask, bool))
    mean_face = np.broadcast_to(pca_mean.reshape(1, -1, 3), truth.shape)
    floor = metrics.pca_reconstruction(truth, pca_mean, pca_basis)
    jitter_pred = metrics.jitter_mm(pred, shot_slices, animated)
    jitter_truth = metrics.jitter_mm(truth, shot_slices, animated)
    figures = {
        "frames": int(len(truth)),
        "animated_vertices": int(len(animated)),
        "rmse_mm": metrics.rmse_mm(pred, truth, animated),
        "mean_face_rmse_mm": metrics.rmse_mm(mean_face, truth, animated),
        "pca_floor_rmse_mm": metrics.rmse_mm(floor, truth, animated),
        "region_rmse_mm": metrics.region_rmse_mm(pred, truth, regions, mask),
        "jitter_mm_per_frame2": {
            "prediction": jitter_pred,
            "ground_truth": jitter_truth,
            "ratio": jitter_pred / jitter_truth if jitter_truth > 0 else float("nan"),
        },
    }
    if clean is not None:
        # Tracked targets carry the tracker's error: against the truth, the network's own error shows.
        clean_floor = metrics.pca_reconstruction(clean, pca_mean, pca_basis)
        figures["vs_clean"] = {
            "rmse_mm": metrics.rmse_mm(pred, clean, animated),
            "target_noise_rmse_mm": metrics.rmse_mm(truth, clean, animated),
            "mean_face_rmse_mm": metrics.rmse_mm(mean_face, clean, animated),
            "pca_floor_rmse_mm": metrics.rmse_mm(clean_floor, clean, animated),
            "region_rmse_mm": metrics.region_rmse_mm(pred, clean, regions, mask),
        }
    return figures


def clean_truth(actor, options) -> np.ndarray | None:
    """The validation split's noise-free truth (vertices_clean.npy of every val shot, subsampled as the
    split is), or None where a val shot has none."""
    shots = actor.val_shots
    if not shots or any(s.clean_vertices_path is None for s in shots):
        return None
    full = np.concatenate([np.asarray(s.vertices_clean(), np.float32) for s in shots])
    keep = subsample_indices(len(full), options.max_val_frames)
    return full if keep is None else full[keep]


def evaluate_run(
    run_dir,
    actor_dir=None,
    model: str = "model.onnx",
    worst: int = 3,
    log=print,
    out_dir=None,
    overwrite: bool = False,
) -> dict:
    """Figures, plots and report.md of a run's model on an actor's validation shots. The run's own report is
    only ever of the run's own actor: another actor's numbers go to RUN_DIR/eval-<actor>/ (or out_dir), and a
    report folder that holds another actor's report is refused unless overwrite."""
    run_dir = Path(run_dir)
    model_path = run_dir / model if not Path(model).is_absolute() else Path(model)
    if not model_path.is_file():
        raise RunError(f"{model_path}: not found; run `trainer export {run_dir}` first")
    options, stored_actor_dir = read_options(run_dir)
    actor_dir = actor_dir or stored_actor_dir
    card = read_card(model_path)
    actor = open_actor(actor_dir)
    suffix = "" if model == "model.onnx" else "-" + Path(model).stem
    # The run's report is of the actor its network learned (a copy or a re-tracked version of that actor_dir
    # is the same actor); another actor's numbers never go there.
    target = _report_dir(run_dir, actor, actor.name == card.actor, out_dir, card.actor, log)
    claim = claim_output(
        target,
        f"report{suffix}",
        OutputRecord("trainer eval", actor=actor.name, options={"model": model}),
        paths=[] if target == run_dir else [target / f"report{suffix}.md", target / f"eval{suffix}.json"],
        overwrite=overwrite,
    )
    _, val = load_data(actor, actor_dir, options)
    pred, _ = run_onnx(model_path, val.images, desc="eval: validation frames")
    pca_path = run_dir / "pca.npz"
    if not pca_path.is_file():
        raise RunError(f"{pca_path}: missing; it is written when training starts")
    with np.load(pca_path) as pca:
        pca_mean, pca_basis = pca["mean"], pca["basis"]
    slices = [sl for _, sl in val.shot_slices()]
    clean = clean_truth(actor, options)
    figures = accuracy_figures(pred, val.vertices, pca_mean, pca_basis, card.mask, card.regions, slices, clean)
    figures.update(
        {
            "model": str(model_path),
            "quantization": card.quantization,
            "actor_dir": str(actor_dir),
            "actor": actor.name,
            "rmse_definition": "sqrt(mean over frames and animated vertices of squared Euclidean "
            "distance), mm (Laine et al. 2017)",
            "rmse_vs_mean_face": figures["rmse_mm"] / figures["mean_face_rmse_mm"],
        }
    )
    if card.rig is not None:
        truth_weights = rig_eval.true_val_weights(actor, val, options.max_val_frames)
        figures["rig"] = rig_eval.rig_figures(card, pred, val.vertices, truth_weights)

    animated = np.flatnonzero(card.mask.astype(bool))
    per_frame = metrics.per_frame_rmse_mm(pred, val.vertices, animated)
    mean_face = np.broadcast_to(pca_mean.reshape(1, -1, 3), val.vertices.shape)
    floor = metrics.pca_reconstruction(val.vertices, pca_mean, pca_basis)
    plot_dir = target / f"plots{suffix}"  # an int8 evaluation must not overwrite the fp32 figures
    paths = {
        "per_frame_rmse": plots.per_frame_error(
            per_frame,
            val.shot_slices(),
            plot_dir / "per_frame_rmse.png",
            {
                "mean face": metrics.per_frame_rmse_mm(mean_face, val.vertices, animated),
                "PCA-160 floor": metrics.per_frame_rmse_mm(floor, val.vertices, animated),
            },
        )
    }
    records = read_metrics(run_dir)
    if records:
        paths["convergence"] = plots.convergence(records, plot_dir / "convergence.png")
    worst_frames = np.argsort(per_frame)[::-1][:worst]
    errors = metrics.per_vertex_error_mm(pred[worst_frames], val.vertices[worst_frames])
    errors[:, ~card.mask.astype(bool)] = 0.0
    labels = [f"{_frame_label(val, int(i))}: {per_frame[i]:.2f} mm" for i in worst_frames]
    paths["worst_frames"] = plots.error_heat_maps(
        card.rest, _front_triangles(card.rest, card.triangles), errors, labels, plot_dir / "worst_frames.png"
    )
    figures["plots"] = {k: str(v) for k, v in paths.items()}
    write_json(target / f"eval{suffix}.json", figures)
    report = _report(run_dir, card, figures, records)
    with atomic_write(target / f"report{suffix}.md", "wb") as fh:
        # Paths from a non-UTF-8 file system show escaped in a UTF-8 report, instead of stopping it.
        fh.write(report.encode("utf-8", "backslashreplace"))
    claim.complete([FileRecord.of(target, target / name) for name in (f"report{suffix}.md", f"eval{suffix}.json")])
    against_truth = ""
    if "vs_clean" in figures:
        c = figures["vs_clean"]
        against_truth = f"; vs noise-free truth {c['rmse_mm']:.3f} mm (target noise {c['target_noise_rmse_mm']:.3f})"
    log(
        f"eval {model_path.name}: val RMSE {figures['rmse_mm']:.3f} mm (mean face {figures['mean_face_rmse_mm']:.3f}, "
        f"PCA floor {figures['pca_floor_rmse_mm']:.3f}){against_truth} over {figures['frames']} frames; "
        + (
            f"rig floor {figures['rig']['rig_floor_rmse_mm']:.3f} mm, rig through the network "
            f"{figures['rig']['rig_through_network_rmse_mm']:.3f} mm, weight RMSE "
            f"{_number(figures['rig']['weights_rmse'], 4)}; "
            if "rig" in figures
            else ""
        )
        + f"report {target / f'report{suffix}.md'}"
    )
    return figures


def _number(value, digits: int) -> str:
    return "--" if value is None else f"{value:.{digits}f}"


def _frame_label(val, index: int) -> str:
    for name, sl in val.shot_slices():
        if sl.start <= index < sl.stop:
            return f"{name} frame {index - sl.start}"
    return f"frame {index}"


def _front_triangles(rest: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Triangles facing the camera (+Z), so the back of a closed head does not paint over the face."""
    tri = np.asarray(triangles, np.int64)
    a, b, c = rest[tri[:, 0]], rest[tri[:, 1]], rest[tri[:, 2]]
    facing = np.cross(b - a, c - a)[:, 2] > 0
    return tri[facing] if facing.sum() > len(tri) // 4 else tri


def _printable(path) -> str:
    """A path that may hold undecodable bytes (a Latin-1 share), as text that can be written and printed."""
    return str(path).encode("utf-8", "backslashreplace").decode("utf-8")


def _report_dir(run_dir: Path, actor, own_actor: bool, out_dir, trained_actor: str, log) -> Path:
    if out_dir is not None:
        return Path(out_dir)
    if own_actor:
        return run_dir
    target = run_dir / f"eval-{safe_name(actor.name)}"
    log(
        f"eval: {_printable(actor.path)} is actor {actor.name!r}, not {trained_actor!r} this run trained on; its "
        f"report goes to {_printable(target)}, the run's own report stays as it is"
    )
    return target


def _report(run_dir: Path, card: ModelCard, f: dict, records: list[dict]) -> str:
    lines = [
        f"# {run_dir.name}",
        "",
        f"Model `{f['model']}` ({card.quantization}), actor `{card.actor}`, evaluated on actor `{f['actor']}` "
        f"(`{_printable(f['actor_dir'])}`), "
        f"input {card.input_hw[0]}x{card.input_hw[1]}, {card.vertex_count} vertices "
        f"({f['animated_vertices']} animated), {f['frames']} validation frames.",
        "",
        f"RMSE: {f['rmse_definition']}.",
        "",
        "| figure | mm |",
        "|---|---|",
        f"| network, validation | {f['rmse_mm']:.3f} |",
        f"| mean face baseline | {f['mean_face_rmse_mm']:.3f} |",
        f"| PCA-160 floor | {f['pca_floor_rmse_mm']:.3f} |",
        f"| network / mean face | {100 * f['rmse_vs_mean_face']:.1f}% |",
        "",
    ]
    if "vs_clean" in f:
        c = f["vs_clean"]
        lines += [
            "Against the noise-free truth (vertices_clean.npy), which the tracked targets miss by their noise:",
            "",
            "| figure | mm |",
            "|---|---|",
            f"| network vs truth | {c['rmse_mm']:.3f} |",
            f"| tracked targets vs truth (tracking noise) | {c['target_noise_rmse_mm']:.3f} |",
            f"| mean face vs truth | {c['mean_face_rmse_mm']:.3f} |",
            f"| PCA-160 floor of the truth | {c['pca_floor_rmse_mm']:.3f} |",
            "",
        ]
        regions = f["region_rmse_mm"]
        lines += ["| region | RMSE mm vs targets | vs truth |", "|---|---|---|"]
        lines += [f"| {k} | {v:.3f} | {c['region_rmse_mm'][k]:.3f} |" for k, v in regions.items()] + [""]
    else:
        lines += ["| region | RMSE mm |", "|---|---|", *[f"| {k} | {v:.3f} |" for k, v in f["region_rmse_mm"].items()]]
        lines += [""]
    if "rig" in f:
        lines += rig_eval.report_lines(f["rig"])
    j = f["jitter_mm_per_frame2"]
    lines += [
        f"Temporal jitter (RMS second difference, mm/frame^2): prediction {j['prediction']:.4f}, "
        f"ground truth {j['ground_truth']:.4f}, ratio {j['ratio']:.2f}.",
        "",
    ]
    if records:
        total_s = sum(r["seconds"] for r in records)
        lines += [
            f"Training: {len(records)} epochs, {total_s / 60:.1f} min of steps, "
            f"{np.mean([r['frames_per_s'] for r in records]):.1f} training frames/s; final train loss "
            f"{records[-1]['train_loss_cm2']:.5f} cm^2, val loss {records[-1]['val_loss_cm2']:.5f} cm^2.",
            "",
        ]
    lines += [f"![{name}]({Path(p).parent.name}/{Path(p).name})" for name, p in f["plots"].items()]
    return "\n".join(lines) + "\n"

"""The rig output, measured in one run: `python -m bench rig` (`--seconds S`, `--minutes M` of synthetic actor).

1. Rig solve time per frame (formats.rigsolve, one BLAS thread) for 50 targets x 5040 vertices and for the
   synthetic actor's own rig, beside the network's own solve time (the paper network, batch 1, onnxruntime)
   measured in the same run: the ratio is what the rig adds to a frame. Target: <= 0.3 ms for 50 x ~5000.
2. The online node's frames/s with rig output against the same node without (latest-only, batch 1):
   target >= 95%.
3. Weights solved from the synthetic actor's ground-truth vertices against its true weights, per target,
   on held-out shots (every control moving, as performed) and on frames of one control at a time; targets
   in whose control the face is linear are marked, where the RMSE target is <= 0.01.
4. The One Euro filter on the held-out shots' weights with network-like jitter added (per frame, per
   target, sigma 0.02 of the weight): jitter (RMS second difference, the truth's own beside it) and lag
   (frames of delay at velocity peaks) for a few settings.
"""

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # "one core": set before numpy loads its BLAS

import platform  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from bench.solver import online_node_fps, template_mesh  # noqa: E402
from formats.rigsolve import RigSolve, vertex_weights  # noqa: E402
from solver_node.filtering import WEIGHT_DEFAULTS, FilterSettings, OneEuro, region_group  # noqa: E402
from solver_node.model import SolverModel, physical_core_count  # noqa: E402
from trainer.synth.actor import actor_plan, shot_performance  # noqa: E402
from trainer.synth.face import FaceModel  # noqa: E402
from trainer.synth.rig import synth_rig, synth_targets, true_weights  # noqa: E402

SETTINGS = {
    "off": "off",
    "default": "default",
    "smoother": "eyes=2:0.5,mouth=1.2:0.3,rest=0.8:0.1",
    "sharper": "eyes=8:2,mouth=5:1,rest=3:0.5",
}
JITTER_SIGMA = 0.02


def time_solve(solve: RigSolve, frames: np.ndarray, seconds: float) -> float:
    """Median ms per frame of solve.solve over the frames, repeated for about `seconds`."""
    times, deadline = [], time.perf_counter() + seconds
    while time.perf_counter() < deadline or len(times) < 50:
        for frame in frames:
            start = time.perf_counter()
            solve.solve(frame)
            times.append(time.perf_counter() - start)
    return 1000 * float(np.median(times))


def random_rig_problem(count: int, rng) -> tuple[RigSolve, np.ndarray]:
    mesh = template_mesh()
    rest = mesh.vertices
    deltas = rng.normal(0, 0.3, (count, len(rest), 3)).astype(np.float32)
    solve = RigSolve(deltas, np.tile([0.0, 1.0], (count, 1)), rest)
    truth = rng.uniform(-0.2, 1.2, (16, count))  # some outside the ranges: the active set works too
    return solve, (rest + np.tensordot(truth, deltas, axes=1)).astype(np.float32)


def held_out_performance(face, rig, minutes: float, seed: int):
    """(vertices (T, V, 3), true weights (T, N), shot boundaries) of the held-out shots."""
    vertices, weights, starts = [], [], []
    for plan in actor_plan(minutes, seed):
        if plan.split != "val":
            continue
        controls = shot_performance(plan, seed, 30.0)[0]
        starts.append(sum(len(w) for w in weights))
        weights.append(true_weights(rig, face.control_names, controls))
        vertices.append(np.stack([face.evaluate(c) for c in controls]))
    return np.concatenate(vertices), np.concatenate(weights), starts


def linear_targets(face, rig) -> set[str]:
    sources = {t.name: t for t in synth_targets(face.control_names)}
    out = set()
    for i, target in enumerate(rig.rig.targets):
        source = sources[target.name]
        moved = face.evaluate(face.weights(**{source.control: 0.6 * (source.side or 1)}))
        if np.abs(moved - (face.rest_vertices + 0.6 * rig.deltas[i])).max() < 1e-4:
            out.add(target.name)
    return out


def one_control_frames(face, rig, rng, per_target: int = 8):
    sources = {t.name: t for t in synth_targets(face.control_names)}
    vertices, truth = [], []
    for i, target in enumerate(rig.rig.targets):
        source = sources[target.name]
        for value in rng.uniform(0.1, 1.0, per_target):
            vertices.append(face.evaluate(face.weights(**{source.control: value * (source.side or 1)})))
            row = np.zeros(len(rig.names), np.float32)
            row[i] = value
            truth.append(row)
    return np.stack(vertices), np.stack(truth)


def jitter(weights: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.diff(weights, 2, axis=0) ** 2)))


def lag_frames(filtered: np.ndarray, truth: np.ndarray, max_lag: int = 8) -> float:
    """Mean over channels of the delay (frames) that best aligns the filtered velocity with the truth's at its
    peaks (the truth's fastest 5% of frames per channel)."""
    lags = []
    v_true, v_filt = np.diff(truth, axis=0), np.diff(filtered, axis=0)
    for c in range(truth.shape[1]):
        speed = np.abs(v_true[:, c])
        if speed.max() < 1e-3:
            continue
        peaks = np.flatnonzero(speed >= np.quantile(speed, 0.95))
        peaks = peaks[peaks < len(v_true) - max_lag]
        scores = [np.sum(v_true[peaks, c] * v_filt[peaks + k, c]) for k in range(max_lag + 1)]
        lags.append(int(np.argmax(scores)))
    return float(np.mean(lags)) if lags else float("nan")


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench rig", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="seconds per timing")
    parser.add_argument("--minutes", type=float, default=1.0, help="synthetic actor length (its held-out shots)")
    args = parser.parse_args(argv)
    log = lambda text: print(text, flush=True)  # noqa: E731
    from trainer.training.export import make_test_model

    rng = np.random.default_rng(0)
    cpu = platform.processor() or platform.machine()
    log(f"CPU: {cpu}, {physical_core_count()} cores, load {os.getloadavg()[0]:.1f}")
    face = FaceModel(0)
    rig = synth_rig(face)
    rest = face.rest_vertices
    mask = face.template.mask
    with tempfile.TemporaryDirectory(prefix="bench-rig-") as tmp:
        model_path, quick_path = Path(tmp) / "paper.onnx", Path(tmp) / "quick.onnx"
        make_test_model(model_path, face.template, input_hw=(240, 320), width=1.0, actor="bench-rig", rig=rig)
        make_test_model(quick_path, face.template, input_hw=(120, 160), width=0.5, actor="bench-rig", rig=rig)
        model = SolverModel(model_path, provider="cpu")
        network_fps = model.frames_per_second(1, args.seconds)
        log("\n1. rig solve per frame (one BLAS thread) beside the network's own solve (paper network, batch 1)")
        log(f"{'rig':<34}{'targets':>8}{'vertices':>9}{'ms/frame':>10}{'of network':>12}")
        random_solve, random_frames = random_rig_problem(50, rng)
        synth_solve = RigSolve(rig.deltas, rig.ranges, rest, vertex_weights(len(rest), mask))
        synth_frames = held_out_performance(face, rig, 0.2, 1)[0][:16]
        network_ms = 1000 / network_fps
        for name, solve, frames in (
            ("random, 50 targets (target <= 0.3 ms)", random_solve, random_frames),
            ("synthetic actor's rig", synth_solve, synth_frames),
        ):
            ms = time_solve(solve, frames, args.seconds)
            log(f"{name:<34}{solve.count:>8}{len(solve.vertices_used):>9}{ms:>10.3f}{ms / network_ms:>12.1%}")
        log(f"{'network (onnxruntime, paper)':<34}{'':>8}{len(rest):>9}{network_ms:>10.2f}{1:>12.0%}")

        log("\n2. online node (quick network), latest-only, batch 1: frames/s with rig/weights against without")
        runs = {}
        for rig_on in (False, True, False, True):
            result = online_node_fps(
                SolverModel(quick_path, provider="cpu"), args.seconds, rounds=3, overrides={"rig": rig_on}
            )
            runs.setdefault(rig_on, []).append(result["node"]["fps_best"])
        with_rig, without = max(runs[True]), max(runs[False])
        log(
            f"  without rig {without:.1f} frames/s, with rig {with_rig:.1f} frames/s (best windows): "
            f"{with_rig / without:.1%} (target >= 95%)"
        )

    log("\n3. weights from ground-truth vertices vs the true weights (synthetic actor, seed 0)")
    vertices, truth, starts = held_out_performance(face, rig, args.minutes, 0)
    solved = synth_solve.solve_many(vertices)
    alone_vertices, alone_truth = one_control_frames(face, rig, rng)
    alone = synth_solve.solve_many(alone_vertices)
    linear = linear_targets(face, rig)
    log(f"  held-out shots: {len(vertices)} frames; one control at a time: {len(alone_vertices)} frames")
    log("  RMSE held-out: this target's weight over the shots; alone: every weight, on the frames of this control")
    log(f"{'target':<18}{'linear':>7}{'RMSE held-out':>15}{'RMSE alone':>12}")
    active = np.argmax(alone_truth, axis=1)
    for i, name in enumerate(rig.names):
        held = float(np.sqrt(np.mean((solved[:, i] - truth[:, i]) ** 2)))
        own = float(np.sqrt(np.mean((alone[active == i] - alone_truth[active == i]) ** 2)))
        log(f"{name:<18}{'yes' if name in linear else 'no':>7}{held:>15.4f}{own:>12.4f}")
    columns = [i for i, n in enumerate(rig.names) if n in linear]
    others = [i for i, n in enumerate(rig.names) if n not in linear]
    for label, cols in (("linear targets", columns), ("the others", others)):
        held = float(np.sqrt(np.mean((solved[:, cols] - truth[:, cols]) ** 2)))
        rows = np.isin(active, cols)
        own = float(np.sqrt(np.mean((alone[rows] - alone_truth[rows]) ** 2)))
        log(f"  {label}: RMSE {held:.4f} held-out (controls interact), {own:.4f} one control at a time")

    log(f"\n4. One Euro filter on held-out weights with jitter sigma {JITTER_SIGMA} added (30 fps)")
    noisy = np.clip(solved + rng.normal(0, JITTER_SIGMA, solved.shape), synth_solve.low, synth_solve.high)
    groups = [region_group(t.region) for t in rig.rig.targets]
    times = np.arange(len(noisy)) / 30.0
    bounds = [*starts, len(noisy)]
    log(
        f"  truth's own jitter {jitter(truth):.4f}; jitter and RMSE on the jittered weights, lag on the clean ones "
        "(the filter's own delay); settings as min cut-off Hz:beta"
    )
    log(f"{'setting':<10}{'jitter':>9}{'lag frames':>12}{'RMSE vs truth':>15}  {'eyes / mouth / rest'}")
    for label, text in SETTINGS.items():
        settings = FilterSettings.parse(text, WEIGHT_DEFAULTS)

        def run(weights, settings=settings):
            if not settings.enabled:
                return weights
            out = []
            for a, b in zip(bounds[:-1], bounds[1:], strict=True):  # each shot starts the filter afresh
                out.append(OneEuro.for_channels(settings, groups).run(weights[a:b], times[a:b]))
            return np.concatenate(out)

        filtered, clean = run(noisy), run(solved)
        rmse = float(np.sqrt(np.mean((filtered - truth) ** 2)))
        described = settings.text().replace("eyes=", "").replace("mouth=", "").replace("rest=", "").replace(",", " / ")
        log(f"{label:<10}{jitter(filtered):>9.4f}{lag_frames(clean, solved):>12.2f}{rmse:>15.4f}  {described}")
    log(f"load average now {os.getloadavg()[0]:.1f}")
    return 0

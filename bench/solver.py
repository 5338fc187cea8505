"""Solver speed against this machine's own limits, measured in one run: `python -m bench solver`.

1. SGEMM peak: numpy float32 matmul GFLOP/s with all threads, measured now (the reference every other
   number is divided by, so a busy or throttled machine shows up as a lower peak rather than a lie).
2. Bare onnxruntime session (solver_node.model.SolverModel, the node's own tuning) for the paper and
   quick architectures x fp32 and static int8 QDQ x batch 1 and the best batch: frames/s, ms/frame,
   GFLOP/s (2 x multiply-adds x frames/s) and the fraction of the SGEMM peak.
3. The whole online node (frames in over a ZeroMQ socket, vertex frames out) at batch 1 against the
   bare session's batch-1 rate: target >= 90%.
Models are untrained networks of the real architectures exported by the trainer (the timing does not
depend on the weights), int8 through the trainer's calibrate function. Bounded to a few minutes.
Options: `python -m bench solver --quick-only` (skip the paper network), `--seconds S` per measurement.
"""

import argparse
import os
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import zmq

from formats.mesh import Mesh
from protocol import Frame, Header, VertexFrame
from protocol.model_card import ModelCard
from protocol.sockets import Publisher, Subscriber
from protocol.topology import topology_hash
from solver_node.model import SessionTuning, SolverModel, physical_core_count
from solver_node.online import OnlineConfig, OnlineSolver

PRESETS = {"paper": {"input_hw": (240, 320), "width": 1.0}, "quick": {"input_hw": (120, 160), "width": 0.5}}
BATCH_CANDIDATES = (4, 16, 32)
VERTEX_GRID = (72, 70)  # 5040 vertices, the paper's ~5000
CALIBRATION_FRAMES = 8  # speed does not depend on calibration quality
REFERENCE = "reference on this machine (issue 5): paper fp32 43.7 / 47 frames/s, int8 QDQ 160 / 181 (batch 1 / batched)"


def sgemm_peak_gflops(n: int = 1536, seconds: float = 1.5) -> float:
    a = np.random.default_rng(0).standard_normal((n, n), dtype=np.float32)
    b = np.random.default_rng(1).standard_normal((n, n), dtype=np.float32)
    a @ b  # first call pays for thread start-up and page faults
    best, deadline = 0.0, time.perf_counter() + seconds
    while time.perf_counter() < deadline:
        start = time.perf_counter()
        a @ b
        best = max(best, 2 * n**3 / (time.perf_counter() - start) / 1e9)
    return best


def template_mesh():
    columns, rows = VERTEX_GRID
    xs, ys = np.meshgrid(np.linspace(-7, 7, columns), np.linspace(-9, 9, rows))
    vertices = np.stack([xs, ys, 4.0 * np.exp(-(xs**2 + ys**2) / 60.0)], -1).reshape(-1, 3)
    index = np.arange(rows * columns).reshape(rows, columns)
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]
    triangles = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return Mesh(vertices.astype(np.float32), triangles.astype(np.int32))


def export_models(directory: Path, presets, log) -> dict:
    """{preset: {"fp32": path, "int8": path, "macs": multiply-adds per frame}} via trainer export + calibrate."""
    from trainer.training.export import export_model
    from trainer.training.networks import COEFF_COUNT, ConvFaceNet, multiply_adds
    from trainer.training.quantize import quantize_model

    mesh = template_mesh()
    vertex_count = len(mesh.vertices)
    triangles = mesh.triangles.astype(np.uint32)
    models = {}
    for name in presets:
        spec = PRESETS[name]
        h, w = spec["input_hw"]
        started = time.perf_counter()
        net = ConvFaceNet(vertex_count, (h, w), width=spec["width"])
        net.set_whitening(127.5, 64.0)
        # Untrained weights time exactly like trained ones. The card is a complete, valid one; its confidence
        # statistics are neutral (identity covariance) because nothing here was trained.
        card = ModelCard(
            actor=f"bench-{name}",
            model_id=f"bench-{name}-untrained",
            crop=(0, 0, w * 4, h * 4),
            source_size=(w * 4, h * 4),
            input_hw=(h, w),
            vertex_count=vertex_count,
            topology_hash=topology_hash(vertex_count, triangles),
            units="cm",
            triangles=triangles,
            rest=mesh.vertices,
            mask=np.ones(vertex_count, np.uint8),
            basis=np.zeros((COEFF_COUNT, 3 * vertex_count), np.float32),
            mean=np.zeros(3 * vertex_count, np.float32),
            coeff_mean=np.zeros(COEFF_COUNT, np.float32),
            coeff_cov=np.eye(COEFF_COUNT, dtype=np.float32),
            confidence_threshold=float("nan"),
            extra={"trained": "false"},
        )
        fp32 = directory / f"{name}.onnx"
        export_model(net, card, fp32)
        rng = np.random.default_rng(0)
        images = np.stack(
            [
                cv2.resize(rng.uniform(0, 255, (h // 8, w // 8)).astype(np.float32), (w, h))
                for _ in range(CALIBRATION_FRAMES)
            ]
        ).astype(np.uint8)
        int8 = quantize_model(fp32, directory / f"{name}_int8.onnx", images)
        macs = multiply_adds(net)
        models[name] = {"fp32": fp32, "int8": int8, "macs": macs}
        log(
            f"  exported {name}: {h}x{w}, width {spec['width']}, {macs / 1e9:.2f} G multiply-adds/frame, "
            f"{vertex_count} vertices ({time.perf_counter() - started:.0f} s incl. int8 calibration)"
        )
    return models


def bare_session_rows(models: dict, peak: float, seconds: float) -> list[dict]:
    rows = []
    for preset, entry in models.items():
        for precision in ("fp32", "int8"):
            model = SolverModel(entry["fp32"], int8_path=entry["int8"] if precision == "int8" else None, provider="cpu")
            model.warm_up((1, *BATCH_CANDIDATES))
            fps1 = model.frames_per_second(1, seconds)
            batched = {b: model.frames_per_second(b, seconds * 0.6) for b in BATCH_CANDIDATES}
            best = max(batched, key=batched.get)
            for batch, fps in ((1, fps1), (best, batched[best])):
                gflops = 2 * entry["macs"] * fps / 1e9
                rows.append(
                    {
                        "preset": preset,
                        "precision": precision,
                        "batch": batch,
                        "fps": fps,
                        "ms": 1000 / fps,
                        "gflops": gflops,
                        "peak": gflops / peak,
                    }
                )
    return rows


def _threads_cpu_s(thread_ids) -> float:
    """CPU seconds (user + system) used so far by these threads of this process (Linux /proc)."""
    ticks = os.sysconf("SC_CLK_TCK")
    total = 0
    for tid in thread_ids:
        try:
            fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += int(fields[11]) + int(fields[12])  # utime, stime (fields 14 and 15 of stat)
    return total / ticks


def online_node_fps(model_path, int8_path, seconds: float, rounds: int = 6, tuning=None, overrides=None) -> dict:
    """Node against bare session for one model, latest-only mode over TCP loopback, batch 1.

    Bare and node windows alternate; reported per side are the best window's frames/s (least disturbed
    throughput on a shared machine) and the median frame interval (robust to other processes preempting
    us, which shows up as a long tail, not as a shift of the median). The client keeps two frames in flight,
    so the node always has a fresh frame waiting while it solves and the client costs almost no CPU."""
    model = SolverModel(model_path, int8_path=int8_path, provider="cpu", tuning=tuning)
    node_context = zmq.Context()
    node_context.socket(zmq.PUB).close()  # start the node context's I/O thread before listing threads
    before = set(os.listdir("/proc/self/task"))
    # The client gets its own context (its own I/O thread), so its CPU can be told apart from the node's.
    context = zmq.Context()
    frames_pub = Publisher("tcp://127.0.0.1:*", context=context)
    client_threads = (set(os.listdir("/proc/self/task")) - before) | {str(threading.get_native_id())}
    node = OnlineSolver(
        model,
        OnlineConfig(
            frames=frames_pub.endpoint, publish="tcp://127.0.0.1:*", control="tcp://127.0.0.1:*", **(overrides or {})
        ),
        node_context,
    ).start()
    verts = Subscriber(node.endpoints["publish"], ["verts/f32"], latest_only=False, context=context)
    h, w = model.input_hw
    image = np.random.default_rng(0).integers(0, 256, (h, w), dtype=np.uint8)
    seq = 0

    def send():
        nonlocal seq
        frames_pub.send(
            Frame(
                Header(frames_pub.stream, seq, time.monotonic_ns(), time.time_ns()),
                image,
                model.card.crop,
                model.card.source_size,
            )
        )
        seq += 1

    cpu = {"node": [0.0, 0], "bare": [0.0, 0]}  # process CPU seconds, frames

    def node_window(window_s):
        send()
        send()
        cpu_start = time.process_time() - _threads_cpu_s(client_threads)
        intervals, started = [], time.perf_counter()
        last = started
        while last - started < window_s:
            if isinstance(verts.recv(500), VertexFrame):
                now = time.perf_counter()
                intervals.append(now - last)
                last = now
                send()
        cpu["node"][0] += time.process_time() - _threads_cpu_s(client_threads) - cpu_start
        cpu["node"][1] += len(intervals)
        while verts.recv(50) is not None:  # let the frames still in flight finish before the bare window
            pass
        return intervals

    def bare_window(window_s):
        batch = image[None, None]
        cpu_start = time.process_time()
        intervals, started = [], time.perf_counter()
        last = started
        while last - started < window_s:
            model.solve(batch)
            now = time.perf_counter()
            intervals.append(now - last)
            last = now
        cpu["bare"][0] += time.process_time() - cpu_start
        cpu["bare"][1] += len(intervals)
        return intervals

    try:
        while verts.recv(50) is None:  # both subscriptions joined once one frame makes the round trip
            send()
        node_windows, bare_windows = [], []
        for _ in range(rounds):
            bare_windows.append(bare_window(seconds / rounds))
            node_windows.append(node_window(seconds / rounds))
        stats = node.stats_dict()
    finally:
        node.stop()
        verts.close()
        frames_pub.close()
        context.destroy(linger=0)
        node_context.destroy(linger=0)

    def summary(windows, side):
        return {
            "fps_best": max(len(x) / sum(x) for x in windows if x),
            "fps_median_interval": 1.0 / float(np.median(np.concatenate(windows))),
            "cpu_ms_per_frame": 1000 * cpu[side][0] / max(cpu[side][1], 1),
        }

    return {"node": summary(node_windows, "node"), "bare": summary(bare_windows, "bare"), "stats": stats}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench solver", description=__doc__.splitlines()[0])
    parser.add_argument("--quick-only", action="store_true", help="skip the paper-size network")
    parser.add_argument("--seconds", type=float, default=2.0, help="seconds per measurement")
    args = parser.parse_args(argv)
    presets = ["quick"] if args.quick_only else ["paper", "quick"]
    log = lambda text: print(text, flush=True)  # noqa: E731

    t0 = time.perf_counter()
    load = os.getloadavg()[0]
    cores = physical_core_count()
    log(
        f"load average {load:.1f} on {cores} cores"
        + (
            " -- the machine is busy: every number below is shared with "
            "other work (the peak too, so the fractions stay comparable)"
            if load > cores * 0.75
            else ""
        )
    )
    with tempfile.TemporaryDirectory(prefix="bench-solver-") as tmp:
        log(f"exporting untrained {' and '.join(presets)} networks through trainer export + calibrate ...")
        models = export_models(Path(tmp), presets, log)
        peak = sgemm_peak_gflops()
        log(
            f"\nSGEMM peak now (numpy float32 matmul, all threads; onnxruntime uses {physical_core_count()} "
            f"intra-op threads): {peak:.1f} GFLOP/s"
        )
        rows = bare_session_rows(models, peak, args.seconds)
        log("\nbare onnxruntime session (SolverModel, CPU provider)")
        log(f"{'preset':<7}{'prec':<6}{'batch':>6}{'frames/s':>10}{'ms/frame':>10}{'GFLOP/s':>9}{'of peak':>9}")
        for r in rows:
            log(
                f"{r['preset']:<7}{r['precision']:<6}{r['batch']:>6}{r['fps']:>10.1f}{r['ms']:>10.2f}"
                f"{r['gflops']:>9.1f}{r['peak']:>9.0%}"
            )
        log(f"({REFERENCE}; int8 'of peak' counts int8 ops against the float32 peak)")
        log("\nsession tuning check, batch 1, frames/s (spin-waiting workers vs the default blocking ones)")
        for preset, entry in models.items():
            for precision in ("fp32", "int8"):
                int8 = entry["int8"] if precision == "int8" else None
                rates = {
                    spin: SolverModel(
                        entry["fp32"], int8_path=int8, provider="cpu", tuning=SessionTuning(spin=spin)
                    ).frames_per_second(1, args.seconds / 2)
                    for spin in (True, False)
                }
                log(f"  {preset:<6}{precision:<5} spin {rates[True]:7.1f}   no spin (default) {rates[False]:7.1f}")
        log("\nonline node (frames in over TCP, f32 vertex frames out, latest-only) vs bare session, batch 1")
        log(
            "  best-window frames/s | frames/s from the median frame interval (robust to preemption) | process CPU ms "
            "per frame (the node's threads and sockets; the client's threads are subtracted)"
        )
        log(
            f"{'preset':<7}{'prec':<6}{'node':>8}{'bare':>8}{'ratio':>7}  |{'node':>8}{'bare':>8}{'ratio':>7}  |"
            f"{'node':>7}{'bare':>7}{'ratio':>7}{'solve p50':>11}{'e2e p50':>10}{'skipped':>9}"
        )
        ratios = []
        for preset, entry in models.items():
            for precision in ("fp32", "int8"):
                result = online_node_fps(entry["fp32"], entry["int8"] if precision == "int8" else None, args.seconds)
                node, bare, stats = result["node"], result["bare"], result["stats"]
                best_ratio = node["fps_best"] / bare["fps_best"]
                median_ratio = node["fps_median_interval"] / bare["fps_median_interval"]
                cpu_ratio = bare["cpu_ms_per_frame"] / node["cpu_ms_per_frame"]
                ratios.append((best_ratio, median_ratio, cpu_ratio))
                log(
                    f"{preset:<7}{precision:<6}{node['fps_best']:>8.1f}{bare['fps_best']:>8.1f}{best_ratio:>7.0%}  |"
                    f"{node['fps_median_interval']:>8.1f}{bare['fps_median_interval']:>8.1f}{median_ratio:>7.0%}  |"
                    f"{node['cpu_ms_per_frame']:>7.1f}{bare['cpu_ms_per_frame']:>7.1f}{cpu_ratio:>7.0%}"
                    f"{stats['solve_ms_p50']:>9.2f}ms{stats['e2e_latency_ms_p50']:>8.2f}ms{stats['frames_skipped']:>9}"
                )
        log(f"load average now {os.getloadavg()[0]:.1f}")
        worst = [min(r[i] for r in ratios) for i in range(3)]
        # On a machine shared with other work, wall-clock rates favour the node (it sleeps between frames and
        # the scheduler rewards that); CPU time per frame is what bounds throughput on a dedicated machine.
        judged = worst[2] if load > cores * 0.75 else min(worst[0], worst[2])
        verdict = "meets" if judged >= 0.9 else "MISSES"
        log(
            f"\nonline node / bare session, worst case: {worst[0]:.0%} best-window frames/s, {worst[1]:.0%} "
            f"median-interval, {worst[2]:.0%} CPU per frame -> {judged:.0%} ({verdict} the >= 90% target"
            f"{'; judged on CPU per frame because the machine is busy' if load > cores * 0.75 else ''}); "
            f"bench took {time.perf_counter() - t0:.0f} s"
        )
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))

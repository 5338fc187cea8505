"""Solver speed against this machine's own limits, measured in one run: `python -m bench solver`.

1. SGEMM peak: numpy float32 matmul GFLOP/s with all threads, measured now (the reference every other
   number is divided by, so a busy or throttled machine shows up as a lower peak rather than a lie).
2. Every backend x precision this machine runs (solver_node.backends.candidates: onnxruntime and OpenVINO,
   fp32 / int8 QDQ / bf16 where the CPU has it) for the paper and quick architectures, at batch 1 and the
   best of a few batch sizes: frames/s, ms/frame, GFLOP/s (2 x multiply-adds x frames/s), the fraction of
   the SGEMM peak, and the RMSE against onnxruntime fp32 on check frames.
3. `--provider auto --precision auto` (solver_node.autoselect, no cache) per preset x mode (online batch 1,
   batch mode 16): what it chose, and its frames/s against the best forced choice of step 2 (target >= 95%).
4. The whole online node (frames in over a ZeroMQ socket, vertex frames out) at batch 1 with the auto
   choice against the best bare backend x precision of step 2 (target >= 90%), with a per-thread CPU
   profile: receive + decode, solve + encode + send, the node's ZeroMQ I/O thread, the inference workers.
Models are untrained networks of the real architectures exported by the trainer (the timing does not
depend on the weights), int8 through the trainer's calibrate function; their check frames are smooth
synthetic pictures (an untrained network has no real frames), so the RMSE column checks the arithmetic of
each backend, not a trained face. The export runs with torch; the measurements run in a child process
without it (OpenVINO's and torch's thread pools in one process have crashed). Bounded to a few minutes.
Options: `python -m bench solver --quick-only` (skip the paper network), `--seconds S` per measurement.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import zmq

from formats.mesh import Mesh
from formats.model_file import read_check_frames, write_check_frames
from protocol import Frame, Header, VertexFrame
from protocol.sockets import Publisher, Subscriber
from solver_node import autoselect, backends
from solver_node.backends import ov
from solver_node.model import SessionTuning, SolverModel, physical_core_count
from solver_node.online import OnlineConfig, OnlineSolver

PRESETS = {"paper": {"input_hw": (240, 320), "width": 1.0}, "quick": {"input_hw": (120, 160), "width": 0.5}}
BATCH_CANDIDATES = (4, 16, 32)
VERTEX_GRID = (72, 70)  # 5040 vertices, the paper's ~5000
CALIBRATION_FRAMES = 8  # speed does not depend on calibration quality
CHECK_FRAMES = 16
MODES = {"online": 1, "batch": 16}  # the batch size autoselect measures at in each mode (solver_node.cli)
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


def _smooth_frames(rng, count: int, h: int, w: int) -> np.ndarray:
    """Blurry random pictures: closer to camera frames than white noise, for calibration and the check."""
    return np.stack(
        [cv2.resize(rng.uniform(0, 255, (h // 8, w // 8)).astype(np.float32), (w, h)) for _ in range(count)]
    ).astype(np.uint8)


def export_models(directory: Path, presets, log) -> dict:
    """{preset: {"fp32": path, "int8": path, "macs": multiply-adds per frame}} via trainer export + calibrate."""
    from trainer.training.export import make_test_model
    from trainer.training.networks import ConvFaceNet, multiply_adds
    from trainer.training.quantize import quantize_model

    mesh = template_mesh()
    vertex_count = len(mesh.vertices)
    models = {}
    for name in presets:
        spec = PRESETS[name]
        h, w = spec["input_hw"]
        started = time.perf_counter()
        # Untrained weights time exactly like trained ones; make_test_model gives the output layer a real PCA of
        # face-like deformations and whitened coefficients, so the vertices (and the RMSE column) are face-sized.
        fp32 = directory / f"{name}.onnx"
        make_test_model(fp32, mesh, input_hw=(h, w), seed=0, actor=f"bench-{name}", width=spec["width"])
        images = _smooth_frames(np.random.default_rng(0), CALIBRATION_FRAMES, h, w)
        int8 = quantize_model(fp32, directory / f"{name}_int8.onnx", images)
        write_check_frames(fp32, _smooth_frames(np.random.default_rng(1), CHECK_FRAMES, h, w))
        macs = multiply_adds(ConvFaceNet(vertex_count, (h, w), width=spec["width"]))
        models[name] = {"fp32": str(fp32), "int8": str(int8), "macs": macs}
        log(
            f"  exported {name}: {h}x{w}, width {spec['width']}, {macs / 1e9:.2f} G multiply-adds/frame, "
            f"{vertex_count} vertices ({time.perf_counter() - started:.0f} s incl. int8 calibration)"
        )
    return models


def bare_rows(models: dict, peak: float, seconds: float, log) -> list[dict]:
    """Every candidate backend x precision x batch: one row per (preset, backend, precision, batch)."""
    rows = []
    for preset, entry in models.items():
        reference = SolverModel(entry["fp32"], provider="cpu", precision="fp32")
        frames = read_check_frames(entry["fp32"], reference.input_hw)
        truth = reference.solve(frames)[0]
        for provider, precision in backends.candidates(has_int8=True):
            try:
                model = SolverModel(
                    entry["fp32"],
                    provider=provider,
                    precision=precision,
                    int8_path=entry["int8"] if precision == "int8" else None,
                )
            except Exception as error:  # a candidate that cannot load here is a row saying why
                log(f"  {preset} {provider}/{precision}: cannot load ({error})")
                continue
            error_mm = autoselect.rmse_mm(model.solve(frames)[0], truth)
            model.warm_up((1, *BATCH_CANDIDATES))
            for batch in (1, *BATCH_CANDIDATES):
                fps = model.frames_per_second(batch, seconds if batch == 1 else seconds * 0.6)
                gflops = 2 * entry["macs"] * fps / 1e9
                rows.append(
                    {
                        "preset": preset,
                        "provider": provider,
                        "precision": precision,
                        "batch": batch,
                        "fps": fps,
                        "ms": 1000 / fps,
                        "gflops": gflops,
                        "peak": gflops / peak,
                        "rmse_mm": error_mm,
                        "agrees": precision == "fp32" or error_mm <= autoselect.AGREE_MM,
                    }
                )
    return rows


def best_forced(rows, preset: str, batch: int, agreeing: bool = True) -> dict:
    pool = [r for r in rows if r["preset"] == preset and r["batch"] == batch and (r["agrees"] or not agreeing)]
    return max(pool, key=lambda r: r["fps"])


def auto_rows(models: dict, rows: list[dict]) -> list[dict]:
    """autoselect's choice per preset x mode (measured afresh, no cache) against the table's best forced choice."""
    out = []
    for preset, entry in models.items():
        for mode, batch in MODES.items():
            started = time.perf_counter()
            _, choice = autoselect.choose(entry["fp32"], batch_sizes=[batch], use_cache=False)
            took = time.perf_counter() - started
            chosen = next(
                r
                for r in rows
                if (r["preset"], r["provider"], r["precision"], r["batch"])
                == (preset, choice.provider, choice.precision, batch)
            )
            best = best_forced(rows, preset, batch)
            out.append(
                {
                    "preset": preset,
                    "mode": mode,
                    "batch": batch,
                    "choice": f"{choice.provider}/{choice.precision}",
                    "fps": chosen["fps"],
                    "rmse_mm": chosen["rmse_mm"],
                    "best": f"{best['provider']}/{best['precision']}",
                    "best_fps": best["fps"],
                    "ratio": chosen["fps"] / best["fps"],
                    "seconds": took,
                }
            )
    return out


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


def _thread_cpu_table() -> dict[str, tuple[str, float]]:
    """{thread id: (name, CPU seconds so far)} for every thread of this process (Linux /proc)."""
    ticks = os.sysconf("SC_CLK_TCK")
    table = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            comm = Path(f"/proc/self/task/{tid}/comm").read_text().strip()
            fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        table[tid] = (comm, (int(fields[11]) + int(fields[12])) / ticks)
    return table


def online_node_fps(model: SolverModel, seconds: float, rounds: int = 6, overrides=None) -> dict:
    """Node against bare session for one model, latest-only mode over TCP loopback, batch 1.

    Bare and node windows alternate; reported per side are the best window's frames/s (least disturbed
    throughput on a shared machine) and the median frame interval (robust to other processes preempting
    us, which shows up as a long tail, not as a shift of the median). The client keeps two frames in flight,
    so the node always has a fresh frame waiting while it solves and the client costs almost no CPU."""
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
    node_threads = {str(t.native_id): t.name.removeprefix("solver-") for t in node._threads}
    profile: dict[str, float] = {}  # node-window CPU seconds per role

    def role(tid: str, comm: str) -> str | None:
        if tid in client_threads:
            return None
        if tid in node_threads:
            return node_threads[tid]
        return "zmq-io" if comm.startswith("ZMQbg") else "workers"

    def node_window(window_s):
        send()
        send()
        threads_start = _thread_cpu_table()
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
        for tid, (comm, used) in _thread_cpu_table().items():
            name = role(tid, comm)
            if name is not None:
                profile[name] = profile.get(name, 0.0) + used - threads_start.get(tid, (comm, 0.0))[1]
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

    frames = max(cpu["node"][1], 1)
    return {
        "node": summary(node_windows, "node"),
        "bare": summary(bare_windows, "bare"),
        "stats": stats,
        "profile_ms": {name: 1000 * used / frames for name, used in sorted(profile.items())},
    }


def cpu_line() -> str:
    fingerprint = autoselect.machine_fingerprint()
    flags = ov.cpu_flags()
    shown = [
        f for f in ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8") if f in flags
    ]
    return (
        f"CPU: {fingerprint['cpu']} ({physical_core_count()} cores for this process; {', '.join(shown) or 'no AVX'}); "
        f"onnxruntime {fingerprint['onnxruntime']}, OpenVINO {fingerprint['openvino'] or 'not installed'}"
    )


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench solver", description=__doc__.splitlines()[0])
    parser.add_argument("--quick-only", action="store_true", help="skip the paper-size network")
    parser.add_argument("--seconds", type=float, default=2.0, help="seconds per measurement")
    parser.add_argument("--models", type=Path, help=argparse.SUPPRESS)  # the child: measure models exported here
    args = parser.parse_args(argv)
    log = lambda text: print(text, flush=True)  # noqa: E731
    if args.models is None:
        presets = ["quick"] if args.quick_only else ["paper", "quick"]
        with tempfile.TemporaryDirectory(prefix="bench-solver-") as tmp:
            log(f"exporting untrained {' and '.join(presets)} networks through trainer export + calibrate ...")
            models = export_models(Path(tmp), presets, log)
            (Path(tmp) / "models.json").write_text(json.dumps(models))
            child = [sys.executable, "-m", "bench", "solver", "--models", tmp, "--seconds", str(args.seconds)]
            return subprocess.run(child, env={**os.environ, "FACECAP_CACHE_DIR": tmp}).returncode
    return measure(json.loads((args.models / "models.json").read_text()), args.seconds, log)


def measure(models: dict, seconds: float, log) -> int:
    t0 = time.perf_counter()
    load = os.getloadavg()[0]
    cores = physical_core_count()
    busy = load > cores * 0.75
    log(cpu_line())
    log(
        f"load average {load:.1f} on {cores} cores"
        + (" -- the machine is busy: every number below is shared with other work (the peak too)" if busy else "")
    )
    peak = sgemm_peak_gflops()
    log(f"\nSGEMM peak now (numpy float32 matmul, all threads): {peak:.1f} GFLOP/s")

    rows = bare_rows(models, peak, seconds, log)
    log("\nbare backends (SolverModel, the node's own tuning), every backend x precision x batch")
    log(
        f"{'preset':<7}{'backend/precision':<20}{'batch':>6}{'frames/s':>10}{'ms/frame':>10}{'GFLOP/s':>9}"
        f"{'of peak':>9}{'RMSE mm':>10}  vs fp32"
    )
    for r in rows:
        log(
            f"{r['preset']:<7}{r['provider'] + '/' + r['precision']:<20}{r['batch']:>6}{r['fps']:>10.1f}"
            f"{r['ms']:>10.2f}{r['gflops']:>9.1f}{r['peak']:>9.0%}{r['rmse_mm']:>10.4f}  "
            f"{'ok' if r['agrees'] else 'over ' + str(autoselect.AGREE_MM) + ' mm'}"
        )
    log(f"({REFERENCE}; int8/bf16 'of peak' counts their ops against the float32 peak)")

    log("\n--provider auto --precision auto (measured afresh, no cache) against the best forced choice above")
    log(
        f"{'preset':<7}{'mode':<8}{'batch':>6}  {'auto chose':<18}{'frames/s':>9}  {'best forced':<18}{'frames/s':>9}"
        f"{'auto/best':>10}{'RMSE mm':>9}{'took s':>7}"
    )
    autos = auto_rows(models, rows)
    for a in autos:
        log(
            f"{a['preset']:<7}{a['mode']:<8}{a['batch']:>6}  {a['choice']:<18}{a['fps']:>9.1f}  {a['best']:<18}"
            f"{a['best_fps']:>9.1f}{a['ratio']:>10.0%}{a['rmse_mm']:>9.4f}{a['seconds']:>7.1f}"
        )

    log("\nonline node (frames in over TCP, f32 vertex frames out, latest-only, batch 1) with the auto choice,")
    log("against its own bare session (interleaved windows) and so against the best bare backend x precision above")
    log("  (node/best = node/bare x the table's auto-choice/best at batch 1; 'best' is the table's frames/s)")
    log("  per-thread CPU ms per frame: receive = receive + decode + check; solve = solve + encode + send;")
    log("  zmq-io = the node's ZeroMQ I/O thread; workers = the inference library's intra-op threads")
    log(
        f"{'preset':<7}{'threads':>8}  {'backend/precision':<20}{'node':>8}{'bare':>8}{'best':>8}{'node/best':>10}"
        f"{'node/bare':>10}{'CPU n/b':>8}  profile (ms/frame)"
    )
    ratios = []
    for preset, entry in models.items():
        choice = next(a for a in autos if a["preset"] == preset and a["mode"] == "online")
        provider, precision = choice["choice"].split("/")
        best = best_forced(rows, preset, 1)
        for threads in sorted({0, 1} if preset == "quick" else {0}):
            model = SolverModel(
                entry["fp32"],
                provider=provider,
                precision=precision,
                int8_path=entry["int8"] if precision == "int8" else None,
                tuning=SessionTuning(intra_op_threads=threads),
            )
            result = online_node_fps(model, seconds)
            node, bare = result["node"], result["bare"]
            # Node and its own bare session are measured in interleaved windows; the best bare backend earlier in
            # the table. On a shared machine the load moves between the two, so node / best is the interleaved
            # node / bare times the table's own-choice / best (both ratios measured side by side).
            vs_bare = node["fps_best"] / bare["fps_best"]
            vs_best = vs_bare * choice["fps"] / best["fps"]
            cpu_ratio = bare["cpu_ms_per_frame"] / node["cpu_ms_per_frame"]
            if threads == 0:
                ratios.append((preset, vs_best, cpu_ratio))
            profile = " ".join(f"{k} {v:.2f}" for k, v in result["profile_ms"].items())
            log(
                f"{preset:<7}{threads or cores:>8}  {choice['choice']:<20}{node['fps_best']:>8.1f}"
                f"{bare['fps_best']:>8.1f}{best['fps']:>8.1f}{vs_best:>10.0%}{vs_bare:>10.0%}{cpu_ratio:>8.0%}"
                f"  {profile}"
            )
    log(f"load average now {os.getloadavg()[0]:.1f}")
    worst_auto = min(a["ratio"] for a in autos)
    worst_node = min(r[1] for r in ratios)
    log(
        f"\nauto / best forced, worst row: {worst_auto:.0%} ({'meets' if worst_auto >= 0.95 else 'MISSES'} >= 95%); "
        f"online node / best bare, worst row: {worst_node:.0%} ({'meets' if worst_node >= 0.9 else 'MISSES'} >= 90%; "
        f"CPU per frame node vs its bare session: {', '.join(f'{p} {c:.0%}' for p, _, c in ratios)}); "
        f"bench took {time.perf_counter() - t0:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

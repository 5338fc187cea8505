"""`solver-node farm` against `solver-node batch` on the same footage, in one run: `python -m bench farm`.

1. frames/s of batch alone (one process, every core), then of the farm with 1 worker (every core) and with
   2 workers (one core each) on a local Ray, same footage, model, batch size: ratios to batch. Farm rates
   are given twice: the whole command (Ray start, model loads included) and the job once workers are warm.
2. the cost per chunk against the chunk size: opening the input, the seek (first frame of a chunk
   against a frame decoded in sequence), decode per frame, solve, the chunk file's write, and the time
   workers sat idle per chunk (scheduling, Ray calls, the driver's assembly), as a share of chunk time.
3. a PROJECTION, not a measurement: 8 GPU workers at the paper's 870 frames/s each, from the costs measured
   in 2 (per-frame decode and per-chunk fixed costs on this CPU; the driver's assembly rate as the ceiling).
The model is the trainer's untrained `quick` network (timing does not depend on weights), fp32, CPU provider.
Options: `--frames N` of 640x480 video, `--batch B`, `--chunk-sizes 64,256,512`.
"""

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from bench.solver import export_models
from formats.model_file import read_card
from solver_node.batch import SolveInput, solve_inputs
from solver_node.farm.chunks import DEFAULT_CHUNK_FRAMES
from solver_node.farm.driver import farm_inputs
from solver_node.model import SessionTuning, SolverModel, physical_core_count

PAPER_GPU_FPS = 870.0  # SPEC: batched, batch 200, Titan X
PROJECTED_WORKERS = (1, 2, 4, 8)


def write_footage(path: Path, frames: int, size=(640, 480), fps: float = 30.0) -> Path:
    """A moving smooth pattern (compresses like camera footage, unlike noise), mp4v as OpenCV writes it."""
    w, h = size
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for i in range(frames):
        value = 128 + 60 * np.sin(xs / 37 + i / 9) * np.cos(ys / 29 - i / 13)
        writer.write(cv2.cvtColor(value.astype(np.uint8), cv2.COLOR_GRAY2BGR))
    writer.release()
    return path


def seek_cost_s(video: Path, card, starts: list[int]) -> tuple[float, float]:
    """(seconds a chunk's first frame costs beyond a frame decoded in sequence, seconds per sequential frame)."""
    source = SolveInput(video, card)
    t0 = time.perf_counter()
    count = sum(1 for _ in source.iter(0, 200))
    per_frame = (time.perf_counter() - t0) / count
    firsts = []
    for start in starts:
        t0 = time.perf_counter()
        next(source.iter(start, start + 1))
        firsts.append(time.perf_counter() - t0)
        source.close()
    return max(0.0, float(np.median(firsts)) - per_frame), per_frame


def farm_run(model, video, out, *, workers, cpus, chunk_frames, batch) -> tuple[float, object]:
    started = time.perf_counter()
    report = farm_inputs(
        model,
        [video],
        out,
        address="local",
        chunk_frames=chunk_frames,
        batch_size=batch,
        precision="fp32",
        provider="cpu",
        workers=workers,
        cpus_per_worker=cpus,
        progress=False,
    )
    return time.perf_counter() - started, report


def chunk_costs(report, seek_s: float) -> dict:
    stats = report.chunk_stats
    n = len(stats)
    mean = {key: sum(s[key] for s in stats) / n for key in ("open_s", "decode_s", "solve_s", "write_s", "total_s")}
    # Idle between one chunk's end and the next one's start on the same worker: scheduling, Ray's calls and the
    # driver's assembly. The tail (workers done while the last chunk still runs) is the footage's length not
    # dividing evenly among the workers, reported apart.
    by_worker: dict[str, list] = {}
    for s in stats:
        by_worker.setdefault(s["where"], []).append((s["began_at"], s["ended_at"]))
    gaps = []
    for spans in by_worker.values():
        spans.sort()
        gaps += [later[0] - earlier[1] for earlier, later in zip(spans, spans[1:], strict=False)]
    idle = sum(max(0.0, g) for g in gaps) / n
    frames = sum(s["frames"] for s in stats) / n
    fixed = mean["open_s"] + seek_s + mean["write_s"] + idle
    return {
        **mean,
        "frames": frames,
        "seek_s": seek_s,
        "idle_s": idle,
        "fixed_s": fixed,
        "share": fixed / (mean["total_s"] + idle),
        "decode_per_frame_s": max(0.0, mean["decode_s"] - seek_s) / frames,
        "assemble_per_frame_s": report.assemble_s / max(1, report.frames_out),
    }


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench farm", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--frames", type=int, default=2048, help="frames of 640x480 footage (2048: whole rounds of every chunk size)"
    )
    parser.add_argument("--batch", type=int, default=8, help="frames per onnxruntime run (batch and farm)")
    parser.add_argument("--chunk-sizes", default=f"64,256,{DEFAULT_CHUNK_FRAMES}", help="chunk sizes to cost")
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.chunk_sizes.split(",")]
    log = lambda text: print(text, flush=True)  # noqa: E731
    cores = physical_core_count()
    log(f"{platform.processor() or platform.machine()}, {cores} cores, load average {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory(prefix="bench-farm-") as tmp:
        tmp = Path(tmp)
        model = export_models(tmp, ["quick"], log)["quick"]["fp32"]
        card = read_card(model)
        video = write_footage(tmp / "shot.mp4", args.frames)
        log(f"footage: {args.frames} frames 640x480 mp4v; model quick fp32 {card.input_hw}; batch {args.batch}")

        solver = SolverModel(model, provider="cpu", tuning=SessionTuning(intra_op_threads=cores))
        solver.warm_up({1, args.batch})
        t0 = time.perf_counter()
        solve_inputs(solver, [video], tmp / "batch", batch_size=args.batch, progress=False)
        batch_fps = args.frames / (time.perf_counter() - t0)

        rows = [("batch (1 process)", batch_fps, batch_fps)]
        reports = {}
        for workers in (1, 2):
            wall, report = farm_run(
                model,
                video,
                tmp / f"farm{workers}",
                workers=workers,
                cpus=cores / workers,
                chunk_frames=DEFAULT_CHUNK_FRAMES,
                batch=args.batch,
            )
            reports[workers] = report
            rows.append(
                (f"farm, {workers} worker{'s' * (workers > 1)}", args.frames / wall, args.frames / report.run_s)
            )
        same = (tmp / "farm2" / "shot.pc2").read_bytes() == (tmp / "batch" / "shot.pc2").read_bytes()
        log(f"\n{'':<20}{'frames/s':>10}{'x batch':>9}{'warm frames/s':>15}{'x batch':>9}")
        for name, whole, warm in rows:
            log(f"{name:<20}{whole:>10.1f}{whole / batch_fps:>9.2f}{warm:>15.1f}{warm / batch_fps:>9.2f}")
        ratio = rows[2][2] / batch_fps
        log(
            f"2 workers / batch (warm): {ratio:.2f} ({'meets' if ratio >= 0.9 else 'MISSES'} the >= 0.9 goal); "
            f"farm output bytes identical to batch: {same}"
        )

        log(
            "\ncost per chunk, 2 workers (ms; seek = first frame of a chunk beyond a frame in sequence; "
            "idle = a worker's wait between two of its chunks)"
        )
        log(
            f"{'chunk':>6}{'chunks':>7}{'open':>7}{'seek':>7}{'decode':>8}{'solve':>8}{'write':>7}{'idle':>7}"
            f"{'fixed':>7}{'of chunk':>10}"
        )
        costs = {}
        for size in sizes:
            starts = list(range(size, args.frames, size))[:8] or [0]
            seek_s, _ = seek_cost_s(video, card, starts)
            if size == DEFAULT_CHUNK_FRAMES:
                report = reports[2]
            else:
                report = farm_run(
                    model, video, tmp / f"farm-c{size}", workers=2, cpus=cores / 2, chunk_frames=size, batch=args.batch
                )[1]
            c = costs[size] = chunk_costs(report, seek_s)
            ms = {k: 1000 * c[k] for k in ("open_s", "seek_s", "decode_s", "solve_s", "write_s", "idle_s", "fixed_s")}
            log(
                f"{report.chunk_frames:>6}{report.chunks:>7}{ms['open_s']:>7.1f}{ms['seek_s']:>7.1f}"
                f"{ms['decode_s']:>8.1f}{ms['solve_s']:>8.1f}{ms['write_s']:>7.1f}{ms['idle_s']:>7.1f}"
                f"{ms['fixed_s']:>7.1f}{c['share']:>10.1%}"
            )
        default = costs.get(DEFAULT_CHUNK_FRAMES) or costs[max(costs)]
        log(
            f"chunk overhead at the default {DEFAULT_CHUNK_FRAMES} frames: {default['share']:.1%} of chunk time "
            f"({'meets' if default['share'] < 0.02 else 'MISSES'} the < 2% goal)"
        )

        log(
            f"\nPROJECTION (not measured): GPU workers solving at the paper's {PAPER_GPU_FPS:.0f} frames/s each, "
            f"chunks of {DEFAULT_CHUNK_FRAMES},\nwith this machine's measured per-frame decode "
            f"({1000 * default['decode_per_frame_s']:.2f} ms, 640x480) and per-chunk fixed cost "
            f"({1000 * default['fixed_s']:.1f} ms); the driver's assembly "
            f"({1000 * default['assemble_per_frame_s']:.3f} ms/frame) is the ceiling"
        )
        ceiling = 1.0 / max(default["assemble_per_frame_s"], 1e-9)
        log(f"{'workers':>8}{'decode serial':>15}{'decode overlapped':>19}{'x linear':>10}")
        for workers in PROJECTED_WORKERS:
            rates = []
            for overlapped in (False, True):
                per_frame = (
                    max(default["decode_per_frame_s"], 1 / PAPER_GPU_FPS)
                    if overlapped
                    else default["decode_per_frame_s"] + 1 / PAPER_GPU_FPS
                )
                chunk_s = DEFAULT_CHUNK_FRAMES * per_frame + default["fixed_s"]
                rates.append(min(workers * DEFAULT_CHUNK_FRAMES / chunk_s, ceiling))
            log(f"{workers:>8}{rates[0]:>15.0f}{rates[1]:>19.0f}{rates[1] / (workers * PAPER_GPU_FPS):>10.2f}")
        log("(decode serial: the worker as written, decode then solve per batch; overlapped: decode on a thread)")
    return 0

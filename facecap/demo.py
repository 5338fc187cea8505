"""`facecap demo`: the whole chain on the built-in synthetic actor, as a person would run it.

    synth actor (cached) -> trainer fit quick (cached) -> export + calibrate + eval (cached)
    -> capture-node replaying a held-out shot at its frame rate -> solver-node online
    -> recorder client + viewer -> summary

Every step is a real command in a real process talking over real sockets; this module only
sequences them, caches their outputs under the work dir, and reads their results back.
"""

import hashlib
import json
import logging
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np

import trainer
from common.errors import FacecapError
from facecap.processes import Node, node_argv, stop_all
from facecap.recorder import describe_solver
from formats.pointcache import read_pc2
from formats.take import TakeReader
from protocol.sockets import ControlClient
from trainer.actordir import load_actor

log = logging.getLogger("facecap.demo")

TC_START = "01:00:00:00"  # the replayed shot's first frame; the viewer matches its reference by timecode


class DemoError(FacecapError):
    """A demo step failed; the message names the step and where its output is."""


@dataclass
class DemoOptions:
    workdir: Path
    minutes: float = 2.0
    seed: int = 0
    width: int = 600
    height: int = 800
    preset: str = "quick"
    shot: str | None = None  # held-out shot to replay; default: the longest val shot
    int8: bool = True
    base_port: int = 5550
    window: bool = False


def _run(step: str, argv: list[str], log_dir: Path) -> None:
    """Run one set-up step to completion, its output streaming to the console (progress bars) and a log."""
    log.info("%s: %s", step, " ".join(Path(a).name if i == 0 else a for i, a in enumerate(argv)))
    started = time.monotonic()
    result = subprocess.run(argv)
    if result.returncode != 0:
        raise DemoError(f"{step} failed (exit {result.returncode}); see the output above")
    log.info("%s: done in %.1f s", step, time.monotonic() - started)


def _tool(name: str) -> str:
    return str(Path(sys.executable).with_name(name))


def _stamp_matches(path: Path, want: dict) -> bool:
    try:
        return json.loads(path.read_text()) == want
    except (OSError, json.JSONDecodeError):
        return False


def ensure_actor(opts: DemoOptions) -> Path:
    actor = opts.workdir / "actor"
    stamp = opts.workdir / "actor.stamp.json"
    want = {"minutes": opts.minutes, "seed": opts.seed, "width": opts.width, "height": opts.height}
    if (actor / "actor.toml").exists() and _stamp_matches(stamp, want):
        log.info("synthetic actor: cached at %s", actor)
        return actor
    if actor.exists():
        shutil.rmtree(actor)
    _run(
        "synthesize actor",
        [
            _tool("trainer"),
            "synth",
            str(actor),
            "--minutes",
            str(opts.minutes),
            "--seed",
            str(opts.seed),
            "--width",
            str(opts.width),
            "--height",
            str(opts.height),
        ],
        opts.workdir,
    )
    _run("check actor", [_tool("trainer"), "check", str(actor)], opts.workdir)
    stamp.write_text(json.dumps(want))
    return actor


def _preset_digest(preset: str) -> str | None:
    """A changed preset file must retrain: the cache is keyed by its content, not only its name."""
    path = Path(trainer.__file__).parent / "presets" / f"{preset}.toml"
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else None


def ensure_model(opts: DemoOptions, actor: Path) -> Path:
    runs = opts.workdir / "runs"
    stamp = opts.workdir / "run.stamp.json"
    want = {
        "actor": json.loads((opts.workdir / "actor.stamp.json").read_text()),
        "preset": opts.preset,
        "preset_sha256": _preset_digest(opts.preset),
        "seed": opts.seed,
        "int8": opts.int8,
    }
    try:
        cached = json.loads(stamp.read_text())
    except (OSError, json.JSONDecodeError):
        cached = {}
    if cached.get("options") == want and (Path(cached.get("run_dir", "/nonexistent")) / "model.onnx").exists():
        log.info("model: cached run %s", cached["run_dir"])
        return Path(cached["run_dir"])
    before = set(runs.glob("*")) if runs.exists() else set()
    _run(
        f"fit ({opts.preset})",
        [
            _tool("trainer"),
            "fit",
            str(actor),
            "--preset",
            opts.preset,
            "--seed",
            str(opts.seed),
            "--runs-dir",
            str(runs),
            "--no-export",  # the steps after training run below, each once, each timed in the log
            "--no-eval",
        ],
        opts.workdir,
    )
    new = sorted(set(runs.glob("*")) - before)
    if not new:
        raise DemoError(f"trainer fit wrote no run folder under {runs}")
    run_dir = new[-1]
    _run("export", [_tool("trainer"), "export", str(run_dir)], opts.workdir)
    _run("evaluate", [_tool("trainer"), "eval", str(run_dir), str(actor)], opts.workdir)
    if opts.int8:
        _run("calibrate int8", [_tool("trainer"), "calibrate", str(run_dir)], opts.workdir)
    stamp.write_text(json.dumps({"options": want, "run_dir": str(run_dir)}))
    return run_dir


def pick_shot(actor_dir: Path, name: str | None):
    actor = load_actor(actor_dir)
    if name is not None:
        for shot in actor.shots:
            if shot.name == name:
                return actor, shot
        raise DemoError(f"{actor_dir}: no shot named {name!r}; shots: {[s.name for s in actor.shots]}")
    return actor, max(actor.val_shots, key=lambda s: s.frame_count)


def run_chain(opts: DemoOptions, actor_dir: Path, run_dir: Path) -> dict:
    """Start solver, recorder, viewer and capture; replay one held-out shot; return the summary numbers."""
    actor, shot = pick_shot(actor_dir, opts.shot)
    live = opts.workdir / "live"
    if live.exists():
        shutil.rmtree(live)
    live.mkdir(parents=True)
    port = opts.base_port
    ep = {
        "frames": f"tcp://127.0.0.1:{port}",
        "preview": f"tcp://127.0.0.1:{port + 1}",
        "verts": f"tcp://127.0.0.1:{port + 10}",
        "control": f"tcp://127.0.0.1:{port + 11}",
    }
    model = run_dir / "model.onnx"
    int8 = run_dir / "model_int8.onnx"
    solver_opts = {
        "model": model,
        "connect": ep["frames"],
        "publish": ep["verts"],
        "control": ep["control"],
        "encodings": "f32,f16,pca",
    }
    if opts.int8 and int8.exists():
        solver_opts["int8"] = int8
    nodes = [Node("solver", node_argv("solver-node online", solver_opts), live / "solver.log").start()]
    try:
        describe = describe_solver(ep["control"], timeout_s=120)
        log.info("solver up: model %s, %d vertices", describe.model_id, describe.rest.shape[0])
        screenshot = live / "viewer.png"
        viewer_opts = {
            "connect": ep["verts"],
            "control": ep["control"],
            "preview": ep["preview"],
            "reference": shot.vertices_path,
            "reference_start_tc": TC_START,
            "frames": min(90, shot.frame_count // 2),
            "timeout_s": shot.frame_count / actor.fps + 30,
        }
        if not (opts.window and os.environ.get("DISPLAY")):
            viewer_opts["screenshot"] = screenshot
        nodes.append(Node("viewer", node_argv("viewer", viewer_opts), live / "viewer.log").start())
        take = live / "take"
        capture_opts = {
            "source": f"synth:{actor_dir}:{shot.name}",
            "model": model,
            "publish": ep["frames"],
            "preview": ep["preview"],
            "take": take,
            "realtime": True,
            "no_progress": True,
            "timecode": "start",
            "tc_start": TC_START,
            "tc_rate": str(int(actor.fps)),
        }
        # The recorder subscribes before capture starts, so the first frames are not lost to the
        # subscription handshake; the capture node then binds and the solver's SUB connects to it.
        recording = live / "recording"
        recorder = Node(
            "recorder",
            node_argv(
                "facecap record",
                {
                    "connect": ep["verts"],
                    "control": ep["control"],
                    "out": recording,
                    "frames": shot.frame_count,
                    "idle_stop_s": 5.0,
                },
            ),
            live / "recorder.log",
        ).start()
        nodes.append(recorder)
        describe_solver(ep["control"], timeout_s=30)  # the recorder describes too: give it its turn
        time.sleep(0.5)
        capture = Node("capture", node_argv("capture-node run", capture_opts), live / "capture.log").start()
        nodes.append(capture)
        log.info("replaying held-out shot %r (%d frames at %g fps)", shot.name, shot.frame_count, actor.fps)
        code = capture.wait(shot.frame_count / actor.fps + 120)
        if code != 0:
            raise DemoError(f"capture-node exited {code}:\n{capture.log_tail()}")
        recorder.wait(60)

        with ControlClient(ep["control"], timeout_ms=2000) as client:
            solver_stats = client.stats().stats
        nodes[1].wait(60)
    finally:
        stop_all(nodes[::-1])
    index = recording / "frames.json"
    if recorder.process.returncode != 0 or not index.exists():
        raise DemoError(f"the recorder failed:\n{recorder.log_tail()}\nsolver log:\n{nodes[0].log_tail()}")
    # Offline, as on the farm: every frame of the take, in order, then a review strip against the truth.
    batch = live / "batch"
    _run(
        "batch-solve the take",
        [
            _tool("solver-node"),
            "batch",
            "--model",
            str(model),
            str(take),
            "--out",
            str(batch),
            "--formats",
            "pc2,npy,usd",
            "--no-progress",
        ],
        live,
    )
    strip = live / "strip.png"
    _run(
        "review strip",
        [
            _tool("viewer"),
            "strip",
            str(batch / "take.pc2"),
            "--mesh",
            str(recording / "mesh.obj"),
            "--reference",
            str(shot.vertices_path),
            "--out",
            str(strip),
            "--frames",
            "6",
            "--views",
            "0,60",
        ],
        live,
    )
    summary = summarize(actor, shot, take, json.loads(index.read_text()), solver_stats, screenshot, run_dir, live)
    summary["batch_rmse_mm"] = round(stream_rmse_mm(actor, shot, batch / "take.pc2", np.arange(shot.frame_count)), 3)
    summary["paths"].update(
        {"batch_cache": str(batch / "take.pc2"), "batch_usd": str(batch / "take.usdc"), "review_strip": str(strip)}
    )
    (live / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    return summary


def stream_rmse_mm(actor, shot, cache_path, seqs: np.ndarray) -> float:
    """Paper's RMSE (animated vertices, Euclidean, mm) of a cache whose i-th sample is shot frame seqs[i]."""
    truth = shot.vertices()
    got = np.asarray(read_pc2(cache_path))
    inside = seqs < len(truth)
    mask = actor.template.mask
    err_cm = np.linalg.norm(got[inside][:, mask] - truth[seqs[inside]][:, mask], axis=-1)
    return float(np.sqrt(np.mean(err_cm**2))) * 10


def summarize(actor, shot, take, result, solver_stats, screenshot, run_dir, live) -> dict:
    seqs = np.asarray(result["source_seq"], dtype=np.int64)
    taken = TakeReader(take)
    summary = {
        "shot": shot.name,
        "shot_frames": shot.frame_count,
        "frames_captured": taken.frame_count,
        "frames_recorded_in_take": taken.frame_count,
        "frames_solved": solver_stats["frames_solved"],
        "frames_skipped": solver_stats["frames_skipped"],
        "frames_lost_before_solver": solver_stats.get("frames_lost"),
        "frames_received": result["frames"],
        "sequence_gaps": result["sequence_gaps"],
        "latency_ms_p50": round(result["latency_ms_p50"], 2),
        "latency_ms_p99": round(result["latency_ms_p99"], 2),
        "stream_rmse_mm": round(stream_rmse_mm(actor, shot, result["cache_path"], seqs), 3),
        "solver_stats": solver_stats,
        "paths": {
            "viewer_screenshot": str(screenshot),
            "plots": str(run_dir / "plots"),
            "report": str(run_dir / "report.md"),
            "cache": result["cache_path"],
            "stream": result["stream_path"],
            "take": str(take),
            "logs": str(live),
        },
    }
    return summary


def print_summary(summary: dict) -> None:
    s = summary
    lines = [
        "",
        "================ facecap demo summary ================",
        f"held-out shot         {s['shot']} ({s['shot_frames']} frames)",
        f"frames captured       {s['frames_captured']} (all recorded in the take)",
        f"frames solved         {s['frames_solved']}   skipped (stale, latest-only): {s['frames_skipped']}",
        f"frames received       {s['frames_received']}   sequence gaps: {s['sequence_gaps']}",
        f"end-to-end latency    p50 {s['latency_ms_p50']} ms   p99 {s['latency_ms_p99']} ms"
        " (capture stamp -> recorder)",
        f"stream RMSE vs truth  {s['stream_rmse_mm']} mm over received frames (live, latest-only)",
        f"batch RMSE vs truth   {s['batch_rmse_mm']} mm over every frame of the take (solver-node batch)",
        *(f"{name:<22}{path}" for name, path in s["paths"].items()),
        "======================================================",
    ]
    click.echo("\n".join(lines))


def demo(opts: DemoOptions) -> dict:
    opts.workdir.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    actor = ensure_actor(opts)
    run_dir = ensure_model(opts, actor)
    summary = run_chain(opts, actor, run_dir)
    summary["wall_s"] = round(time.monotonic() - started, 1)
    print_summary(summary)
    click.echo(f"demo wall time {summary['wall_s']} s")
    return summary

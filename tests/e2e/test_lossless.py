"""The whole chain in lossless mode with real processes: capture-node (synthetic actor shot, --fast, PUSH) ->
solver-node online --lossless (PULL) -> facecap record (SUB) -> PC2; then solver-node batch on the take.

Frames in equal vertex frames out, in order, and the recorder's cache is bit for bit the batch solve of
the capture's take: both run the same model.onnx on the same CPU provider, one frame per run, on the same
uint8 images (the take holds exactly what was pushed), so nothing may differ, not even rounding.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from formats.mesh import read_obj
from formats.pointcache import read_pc2
from formats.take import TakeReader
from tests.e2e.chain import (
    solver_stats,
    start,
    start_solver,
    stop,
    wait_exit,
)
from tests.ports import free_port, tcp


def venv_script(name: str) -> str:
    return str(Path(sys.executable).with_name(name))


def test_lossless_chain_frames_in_equal_frames_out_and_equal_the_batch_solve(
    actor_dir, actor, model_path, shot, logs, tmp_path
):
    frames = shot.frame_count
    push = tcp(free_port())
    solver, publish, control = start_solver("solver", logs, model_path, push, lossless=True, connect_pattern="pull")
    recorder = capture = None
    try:
        recorder = start(
            "recorder",
            "facecap record",
            {"connect": publish, "control": control, "out": str(tmp_path / "rec"), "frames": frames, "idle_stop_s": 20},
            logs,
        )
        # ready = its subscription reached the solver (a solver heartbeat arrived): no frame is lost to it
        recorder.wait_ready(60)
        take = tmp_path / "take"
        capture = start(
            "capture",
            "capture-node run",
            {
                "source": f"synth:{actor_dir}:{shot.name}",
                "model": str(model_path),
                "fast": True,
                "lossless": push,
                "take": str(take),
                "publish": "",
                "preview": "",
                "no_progress": True,
                "tc_start": "01:00:00:00",
            },
            logs,
        )
        assert wait_exit(capture, 60) == 0, capture.log_tail(40)
        assert wait_exit(recorder, 60) == 0, recorder.log_tail(40)
        stats = solver_stats(control)
    finally:
        stop(capture, recorder, solver)

    assert f"captured {frames}, published 0, recorded {frames}, pushed {frames}" in capture.log_tail(40)
    assert (stats["frames_received"], stats["frames_solved"], stats["frames_skipped"]) == (frames, frames, 0)
    assert stats["drops_bad_message"] == 0 and stats["frames_lost"] == 0 and stats["solve_errors"] == 0

    reader = TakeReader(take)
    assert reader.state == "closed" and reader.frame_count == frames
    index = json.loads((tmp_path / "rec" / "frames.json").read_text())
    assert index["frames"] == frames and index["sequence_gaps"] == 0 and index["decode_errors"] == 0
    assert index["source_seq"] == list(range(frames))  # every frame, once, in order
    recorded = read_pc2(tmp_path / "rec" / "vertices.pc2")
    assert recorded.shape == (frames, actor.template.vertex_count, 3)
    assert len(read_obj(tmp_path / "rec" / "mesh.obj").vertices) == actor.template.vertex_count

    batch = subprocess.run(
        [
            venv_script("solver-node"),
            "batch",
            "--model",
            str(model_path),
            str(take),
            "--out",
            str(tmp_path / "batch"),
            "--formats",
            "pc2",
            "--batch",
            "1",
            "--provider",
            "cpu",
            "--precision",
            "fp32",
            "--threads",
            "1",
            "--no-spin",
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert batch.returncode == 0, batch.stderr[-3000:]
    solved = read_pc2(tmp_path / "batch" / "take.pc2")
    assert solved.shape == recorded.shape
    assert np.array_equal(recorded, solved), f"max difference {np.abs(recorded - solved).max()} cm"
    assert np.isfinite(recorded).all() and recorded.std(axis=0).max() > 0  # real, moving faces, not a constant

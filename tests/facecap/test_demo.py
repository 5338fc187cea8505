"""`facecap demo` on a tiny synthetic actor: the README's first command, end to end, in real processes.

Same code path as `make demo` (synth -> fit -> eval -> calibrate -> capture -> solver -> recorder +
viewer), with the CI presets so it takes about a minute; a second run reuses every cached step.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from tests.ports import port_block

FACECAP = str(Path(sys.executable).with_name("facecap"))


def test_demo_runs_the_whole_chain_and_a_second_run_reuses_the_cache(tmp_path):
    work = tmp_path / "demo"
    args = [
        FACECAP,
        "demo",
        "--workdir",
        str(work),
        "--minutes",
        "0.05",
        "--width",
        "300",
        "--height",
        "400",
        "--preset",
        "tiny",
    ]
    first = subprocess.run([*args, "--base-port", str(port_block(12))], capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stdout[-4000:] + first.stderr[-4000:]
    assert "facecap demo summary" in first.stdout
    summary = json.loads((work / "live" / "summary.json").read_text())
    assert summary["frames_captured"] == summary["shot_frames"] > 0
    # Live (latest-only) mode may skip a stale frame under load, but never invents or reorders one.
    solved, received = summary["frames_solved"], summary["frames_received"]
    assert 0.5 * summary["shot_frames"] <= received == solved <= summary["shot_frames"]
    assert summary["sequence_gaps"] == 0
    assert np.isfinite(summary["stream_rmse_mm"]) and summary["stream_rmse_mm"] > 0
    assert 0 < summary["latency_ms_p50"] <= summary["latency_ms_p99"]
    picture = np.asarray(Image.open(summary["paths"]["viewer_screenshot"]))
    assert picture.ndim == 3 and picture.std() > 5  # a rendered face and HUD, not a blank frame
    # Offline path: every frame of the take solved in batch, and a review strip rendered from it.
    assert np.isfinite(summary["batch_rmse_mm"]) and summary["batch_rmse_mm"] > 0
    from formats.pointcache import read_pc2
    from formats.usd import read_usd

    np.testing.assert_array_equal(read_usd(summary["paths"]["batch_usd"])[0], read_pc2(summary["paths"]["batch_cache"]))
    strip = np.asarray(Image.open(summary["paths"]["review_strip"]))
    assert strip.shape[1] > strip.shape[0] and strip.std() > 5
    for plot in ("convergence.png", "per_frame_rmse.png", "worst_frames.png"):
        assert (Path(summary["paths"]["plots"]) / plot).exists()

    second = subprocess.run([*args, "--base-port", str(port_block(12))], capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stdout[-4000:] + second.stderr[-4000:]
    assert "synthetic actor: cached" in second.stdout and "model: cached" in second.stdout

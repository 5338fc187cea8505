"""`--provider auto --precision auto`: a real short timed run of every backend x precision, in child processes
(OpenVINO never shares a process with the fixtures' torch; see test_openvino.py)."""

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import zmq

from protocol.sockets import ControlClient
from solver_node.autoselect import AGREE_MM, CACHE_FILE

REPO = Path(__file__).resolve().parents[2]

CHOOSE = """
import json, sys, time
from dataclasses import asdict
from solver_node import autoselect, backends
started = time.perf_counter()
model, choice = autoselect.choose(sys.argv[1], batch_sizes=[int(b) for b in sys.argv[2].split(",")], budget_s=1.0)
print("RESULT " + json.dumps({
    "provider": choice.provider, "precision": choice.precision, "cached": choice.cached,
    "trials": [dict(asdict(t), score=t.score, agrees=t.agrees()) for t in choice.trials],
    "candidates": backends.candidates(has_int8=True), "stats": model.stats_fields(),
    "model_provider": model.provider, "model_precision": model.precision, "seconds": time.perf_counter() - started,
}))
"""


def child_env(cache: Path) -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO), "FACECAP_CACHE_DIR": str(cache)}


def choose_in_child(model: Path, cache: Path, batches: str = "1") -> dict:
    result = subprocess.run(
        [sys.executable, "-c", CHOOSE, str(model), batches],
        cwd=REPO,
        env=child_env(cache),
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(next(x for x in result.stdout.splitlines() if x.startswith("RESULT "))[7:])


def test_auto_takes_the_fastest_candidate_that_agrees_and_caches_it(model_dir, tmp_path):
    cache = tmp_path / "cache"
    out = choose_in_child(model_dir / "model.onnx", cache, "1,4")
    print(json.dumps(out["trials"], indent=1))
    table = {(t["provider"], t["precision"]): t for t in out["trials"]}
    assert set(table) == {tuple(c) for c in out["candidates"]}  # every candidate measured (or its failure named)
    assert ("cpu", "fp32") in table and ("cpu", "int8") in table
    for trial in out["trials"]:
        assert trial["error"] == "", trial
        assert trial["rmse_mm"] is not None and set(trial["fps"]) == {"1", "4"}
        assert trial["agrees"] == (trial["precision"] == "fp32" or trial["rmse_mm"] <= AGREE_MM)
    chosen = table[(out["provider"], out["precision"])]
    assert chosen["agrees"] and chosen["rmse_mm"] <= AGREE_MM
    assert chosen["score"] == max(t["score"] for t in out["trials"] if t["agrees"])
    assert (out["model_provider"].startswith("OpenVINO")) == (out["provider"] == "openvino")
    assert out["model_precision"] == out["precision"] and out["stats"]["precision"] == out["precision"]
    assert out["stats"]["backend_choice"].startswith(f"{out['provider']}/{out['precision']} (measured)")
    # the next start reads the choice back instead of measuring again
    assert (cache / CACHE_FILE).is_file()
    again = choose_in_child(model_dir / "model.onnx", cache, "1,4")
    assert again["cached"] and (again["provider"], again["precision"]) == (out["provider"], out["precision"])
    assert again["trials"] == out["trials"] or [t["fps"] for t in again["trials"]] == [t["fps"] for t in out["trials"]]
    # another batch size is another measurement
    assert not choose_in_child(model_dir / "model.onnx", cache, "2")["cached"]


def test_without_check_frames_no_reduced_precision_is_taken(model_dir, tmp_path):
    for name in ("model.onnx", "model_int8.onnx"):  # a model exported before check frames existed
        shutil.copy(model_dir / name, tmp_path / name)
    out = choose_in_child(tmp_path / "model.onnx", tmp_path / "cache")
    assert out["precision"] == "fp32"
    for trial in out["trials"]:
        assert (trial["error"] == "no check frames") == (trial["precision"] != "fp32"), trial


def test_online_node_reports_its_choice_in_stats(model_dir, tmp_path):
    endpoints = [f"ipc://{tmp_path}/{name}" for name in ("frames", "verts", "control")]
    command = [sys.executable, "-m", "solver_node.cli", "online", "--model", str(model_dir / "model.onnx")]
    for flag, endpoint in zip(("--connect", "--publish", "--control"), endpoints, strict=True):
        command += [flag, endpoint]
    process = subprocess.Popen(command, cwd=REPO, env=child_env(tmp_path / "cache"), stderr=subprocess.PIPE, text=True)
    context = zmq.Context()
    try:
        stats = ControlClient(endpoints[2], timeout_ms=5000, retries=6, context=context).stats().stats
        assert stats["backend_choice"].startswith(f"{stats['precision']}") is False  # starts with provider/...
        provider, precision = stats["backend_choice"].split(" ", 1)[0].split("/")
        assert precision == stats["precision"] and (provider == "openvino") == (stats["backend"] == "openvino")
        assert "(measured)" in stats["backend_choice"] and "cpu/fp32" in stats["backend_choice"]
    finally:
        process.send_signal(signal.SIGTERM)
        try:
            _, stderr = process.communicate(timeout=20)
        finally:
            if process.poll() is None:
                process.kill()
        context.destroy(linger=0)
    assert "solver backends measured" in stderr, stderr[-2000:]

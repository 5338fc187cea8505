"""The OpenVINO backend on the real exported model, run in a child process.

OpenVINO's thread pool and torch's (the fixtures export with torch) in one process have crashed pytest, and the
solver node never has torch loaded anyway: each test runs the backends in a fresh `python -c` that imports
only the solver, as the node does, and hands its measurements back as JSON.
"""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from trainer.training.export import ROUND_TRIP_TOLERANCE_CM

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(importlib.util.find_spec("openvino") is None, reason="openvino not installed")

COMPARE = """
import json, sys
import numpy as np
from formats.model_file import read_check_frames
from solver_node.backends import LoadOptions, ModelError
from solver_node.backends.ov import OpenVinoBackend, has_bf16
from solver_node.model import SolverModel

directory = sys.argv[1]
fp32 = SolverModel(directory + "/model.onnx", provider="cpu")
images = read_check_frames(directory + "/model.onnx", fp32.input_hw)
want_v, want_c = fp32.solve(images)
out = {"bf16_here": has_bf16()}

def decoded(coeffs):
    return coeffs @ fp32.card.basis + fp32.card.mean

def compare(name, vertices, coeffs):
    motion_want, motion_got = want_v - want_v.mean(0), vertices - vertices.mean(0)
    out[name] = {
        "max_cm": float(np.abs(vertices - want_v).max()),
        "coeffs_max": float(np.abs(coeffs - want_c).max()),
        "decode_max_cm": float(np.abs(vertices.reshape(len(coeffs), -1) - decoded(coeffs)).max()),
        "correlation": float(np.corrcoef(motion_want.ravel(), motion_got.ravel())[0, 1]),
        "error": float(np.abs(vertices - want_v).mean()),
        "spread": float(np.abs(motion_want).mean()),
    }

for precision in ("fp32", "int8"):
    model = SolverModel(directory + "/model.onnx", provider="openvino", precision=precision,
                        int8_path=directory + "/model_int8.onnx" if precision == "int8" else None)
    out[precision + "_provider"] = model.provider
    out[precision + "_quantization"] = model.quantization
    compare(precision, *model.solve(images))
    single, _ = model.solve(images[:1])
    out[precision + "_single_max_cm"] = float(np.abs(single[0] - model.solve(images)[0][0]).max())
host = OpenVinoBackend(directory + "/model.onnx", "fp32", LoadOptions(threads=1), host_head=True)
compare("host_head", *host.run(np.ascontiguousarray(images[:, None])))
try:
    bf16 = SolverModel(directory + "/model.onnx", provider="openvino", precision="bf16")
    compare("bf16", *bf16.solve(images))
except ModelError as error:
    out["bf16_error"] = str(error)
print("RESULT " + json.dumps(out))
"""


def run_child(code: str, *args, timeout_s: float = 120) -> dict:
    result = subprocess.run(
        [sys.executable, "-c", code, *args],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    line = next(x for x in result.stdout.splitlines() if x.startswith("RESULT "))
    return json.loads(line[len("RESULT ") :])


def test_openvino_matches_onnxruntime_on_the_exported_model(model_dir):
    out = run_child(COMPARE, str(model_dir))
    print(json.dumps(out, indent=1))
    assert out["fp32_provider"] == out["int8_provider"] == "OpenVINO-CPU"
    assert out["fp32_quantization"] == "fp32" and out["int8_quantization"] == "int8-qdq"
    # fp32: the export's own round-trip bound (onnxruntime against torch), here OpenVINO against onnxruntime
    for name in ("fp32", "host_head"):
        assert out[name]["max_cm"] <= ROUND_TRIP_TOLERANCE_CM, (name, out[name])
        assert out[name]["decode_max_cm"] <= 1e-3  # coefficients still decode to the vertices (export test)
    assert out["fp32_single_max_cm"] <= ROUND_TRIP_TOLERANCE_CM  # batch 1 and batch N agree
    # int8: the criterion the onnxruntime int8 test uses -- it follows fp32's frame-to-frame motion
    assert out["int8"]["correlation"] > 0.8 and out["int8"]["error"] < out["int8"]["spread"], out["int8"]
    if out["bf16_here"]:
        assert out["bf16"]["correlation"] > 0.8 and out["bf16"]["error"] < out["bf16"]["spread"], out["bf16"]
    else:
        assert "AVX-512 BF16 or AMX" in out["bf16_error"]

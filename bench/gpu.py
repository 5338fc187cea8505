"""The GPU check, for the day a GPU is lent: `scripts/gpu-check.sh` (sets up its own environment, then runs
`python -m bench gpu`). Never run by CI; on a machine without CUDA it stops with one line, unless
`--cpu-smoke`, which runs every step on the CPU with a small network to check the script itself.

Prints, for the paper network (240x320, 2.17 G multiply-adds/frame):
1. frames/s at batch 1 and 200 per onnxruntime provider x precision -- TensorRT fp16, TensorRT on the QDQ
   int8 model, CUDA fp32 -- and the provider onnxruntime actually used (SolverModel refuses a silent CPU
   fallback), against the paper's 287 frames/s online and 870 batched (Titan X, 2016) and the 10x target;
2. torch on CUDA (fp32 and fp16 autocast, channels-last) at the same batch sizes, a reference that needs no
   onnxruntime GPU build;
3. `trainer fit --preset paper` seconds per epoch with bf16 mixed precision on a small synthetic actor, the
   training frames/s, and the projected 200-epoch time for the paper's ~10-minute actor (18000 frames).
Bounded to about 6 minutes on one H100 (two TensorRT engine builds are most of it).
"""

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from bench.solver import CALIBRATION_FRAMES, PRESETS, _smooth_frames, template_mesh
from solver_node import backends
from solver_node.model import SolverModel

PAPER_ONLINE_FPS, PAPER_BATCHED_FPS = 287.0, 870.0  # Laine et al. 2017, Titan X
BATCHES = (1, 200)
PAPER_ACTOR_FRAMES = 18000  # 10 minutes at 30 fps
EPOCHS = 200
TRAINER = [sys.executable, "-m", "trainer.cli"]  # this interpreter's trainer, whatever PATH holds


def onnxruntime_rows(fp32: Path, int8: Path, batches, seconds: float, cpu_smoke: bool, log) -> list[dict]:
    wanted = (
        [("cpu", "fp32"), ("cpu", "int8")]
        if cpu_smoke
        else [("tensorrt", "fp16"), ("tensorrt", "int8"), ("cuda", "fp32")]
    )
    rows = []
    for provider, precision in wanted:
        if not backends.provider_available(provider):
            log(f"  {provider}/{precision}: not in this onnxruntime build ({backends.PROVIDERS})")
            continue
        started = time.perf_counter()
        try:
            model = SolverModel(
                fp32,
                provider=provider,
                precision=precision,
                int8_path=int8 if precision == "int8" else None,
            )
            model.warm_up(batches, repeats=3)  # TensorRT builds (or loads) its engine here
        except Exception as error:  # one provider failing must not hide the others' rows
            log(f"  {provider}/{precision}: failed ({type(error).__name__}: {str(error)[:300]})")
            continue
        built = time.perf_counter() - started
        for batch in batches:
            fps = model.frames_per_second(batch, seconds)
            rows.append(
                {"what": f"onnxruntime {provider}/{precision}", "used": model.provider, "batch": batch, "fps": fps}
            )
        log(f"  {provider}/{precision}: loaded and warmed in {built:.0f} s on {model.provider}")
    return rows


def torch_rows(spec, vertex_count: int, batches, seconds: float, device: str) -> list[dict]:
    import torch  # the reference rows only; the solver rows above need no torch

    from trainer.training.networks import ConvFaceNet

    h, w = spec["input_hw"]
    net = ConvFaceNet(vertex_count, (h, w), width=spec["width"]).to(device).eval()
    if device == "cuda":
        net = net.to(memory_format=torch.channels_last)
    rows = []
    for dtype in (torch.float32, torch.float16):
        if dtype == torch.float16 and device != "cuda":
            continue
        for batch in batches:
            images = torch.randint(0, 256, (batch, 1, h, w), dtype=torch.uint8, device=device)
            with torch.inference_mode(), torch.autocast(device, dtype=dtype, enabled=dtype != torch.float32):
                for _ in range(3):
                    net(images)
                if device == "cuda":
                    torch.cuda.synchronize()
                runs, start = 0, time.perf_counter()
                while runs < 3 or time.perf_counter() - start < seconds:
                    net(images)
                    runs += 1
                if device == "cuda":
                    torch.cuda.synchronize()
            fps = runs * batch / (time.perf_counter() - start)
            name = {torch.float32: "fp32", torch.float16: "fp16 autocast"}[dtype]
            rows.append({"what": f"torch {name}", "used": device, "batch": batch, "fps": fps})
    return rows


def fit_epoch(directory: Path, device: str, cpu_smoke: bool, log) -> dict:
    """`trainer synth` + `trainer fit --preset paper --epochs 2`: the second epoch's time and frames/s."""
    actor = directory / "actor"
    synth = [*TRAINER, "synth", str(actor), "--minutes", "0.1" if cpu_smoke else "1", "--seed", "0"]
    synth += ["--width", "480", "--height", "640", "--no-progress"]
    preset = "quick" if cpu_smoke else "paper"
    fit = [*TRAINER, "fit", str(actor), "--preset", preset, "--epochs", "2", "--device", device]
    fit += ["--runs-dir", str(directory / "runs")] + (["--amp"] if device == "cuda" else [])
    started = time.perf_counter()
    subprocess.run(synth, check=True, capture_output=True, text=True)
    log(f"  synthetic actor in {time.perf_counter() - started:.0f} s")
    result = subprocess.run(fit, capture_output=True, text=True)
    text = result.stdout + result.stderr
    epochs = re.findall(r"epoch (\d+)/2: .*?([\d.]+) frames/s, ([\d.]+) s", text)
    if result.returncode != 0 or len(epochs) < 2:
        raise RuntimeError(f"trainer fit failed (exit {result.returncode}): {text[-1500:]}")
    _, fps, seconds = epochs[-1]
    return {"preset": preset, "fps": float(fps), "epoch_s": float(seconds)}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench gpu", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="seconds per measurement")
    parser.add_argument("--cpu-smoke", action="store_true", help="run every step on the CPU, small network")
    parser.add_argument("--skip-fit", action="store_true", help="only the inference rows")
    args = parser.parse_args(argv)
    log = lambda text: print(text, flush=True)  # noqa: E731
    import torch  # the GPU check needs torch anyway (export, reference rows, training)

    from trainer.training.export import make_test_model
    from trainer.training.quantize import quantize_model

    if not args.cpu_smoke and not torch.cuda.is_available():
        log("bench gpu: torch sees no CUDA device; this check is for a GPU machine (--cpu-smoke tests the script)")
        return 2
    device = "cpu" if args.cpu_smoke else "cuda"
    t0 = time.perf_counter()
    log(
        f"device: {torch.cuda.get_device_name(0) if device == 'cuda' else 'CPU (smoke run)'}; "
        f"torch {torch.__version__}, "
        f"onnxruntime {ort.__version__} with {ort.get_available_providers()}"
    )
    preset = "quick" if args.cpu_smoke else "paper"
    spec = PRESETS[preset]
    batches = (1, 16) if args.cpu_smoke else BATCHES
    mesh = template_mesh()
    with tempfile.TemporaryDirectory(prefix="bench-gpu-") as tmp:
        directory = Path(tmp)
        h, w = spec["input_hw"]
        fp32 = directory / "model.onnx"
        make_test_model(fp32, mesh, input_hw=(h, w), seed=0, actor="bench-gpu", width=spec["width"])
        int8 = quantize_model(
            fp32, directory / "model_int8.onnx", _smooth_frames(np.random.default_rng(0), CALIBRATION_FRAMES, h, w)
        )
        log(f"exported the {preset} network and its int8 model in {time.perf_counter() - t0:.0f} s")
        rows = onnxruntime_rows(fp32, int8, batches, args.seconds, args.cpu_smoke, log)
        rows += torch_rows(spec, len(mesh.vertices), batches, args.seconds / 2, device)
        log(
            f"\n{preset} network, frames/s "
            f"(paper: {PAPER_ONLINE_FPS:.0f} online at batch 1, {PAPER_BATCHED_FPS:.0f} batched)"
        )
        log(f"{'what':<32}{'provider used':<28}{'batch':>6}{'frames/s':>10}{'vs paper':>10}")
        for r in rows:
            paper = PAPER_ONLINE_FPS if r["batch"] == 1 else PAPER_BATCHED_FPS
            log(f"{r['what']:<32}{r['used']:<28}{r['batch']:>6}{r['fps']:>10.0f}{r['fps'] / paper:>9.1f}x")
        batched = [r["fps"] for r in rows if r["batch"] == batches[-1] and r["what"].startswith("onnxruntime")]
        if batched and not args.cpu_smoke:
            best = max(batched)
            verdict = "meets" if best >= 10 * PAPER_BATCHED_FPS else "MISSES"
            log(
                f"best onnxruntime batched: {best:.0f} frames/s = {best / PAPER_BATCHED_FPS:.1f}x the paper "
                f"({verdict} >= 10x)"
            )
        if not args.skip_fit:
            log("\ntrainer fit (bf16 autocast on CUDA), second epoch of two on a synthetic actor:")
            try:
                fit = fit_epoch(directory, device, args.cpu_smoke, log)
            except (RuntimeError, subprocess.CalledProcessError) as error:  # the inference rows above still stand
                detail = getattr(error, "stderr", "") or str(error)
                log(f"  trainer synth/fit failed: {detail[-1500:]}")
                return 1
            projected_h = EPOCHS * PAPER_ACTOR_FRAMES / fit["fps"] / 3600
            log(
                f"  --preset {fit['preset']}: {fit['epoch_s']:.1f} s/epoch, {fit['fps']:.0f} training frames/s -> "
                f"{EPOCHS} epochs of a {PAPER_ACTOR_FRAMES}-frame actor in {projected_h:.2f} h"
            )
    log(f"\nbench gpu took {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

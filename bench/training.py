"""Training throughput on this CPU: fp32 against bf16 autocast, channels-last and torch.compile.

    python -m bench training                   # quick and paper networks, every variant
    python -m bench training --steps 6 --compile

Each variant runs the training step of `trainer fit` (forward, the paper's masked MSE, backward, Adam)
on batches of the preset's size and input, and prints frames/s and the ratio to fp32 measured in the
same run, the CPU's bf16 support (lscpu flags avx512_bf16 / amx_bf16) and a projected paper run
(15,173 frames x 200 epochs, SPEC). Random pictures and targets: speed does not depend on the values.
"""

from __future__ import annotations

import platform
import time
from pathlib import Path

import click
import numpy as np
import torch

from trainer.training.networks import ConvFaceNet
from trainer.training.options import load_options
from trainer.training.precision import cpu_bf16_flags

PAPER_FRAMES = 15173
PAPER_EPOCHS = 200
VERTICES = 6959
ANIMATED = 5200


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def time_steps(options, variant: str, steps: int, seed: int = 0) -> float:
    """frames/s of `steps` training steps (after two warm-up steps) for one variant."""
    torch.manual_seed(seed)
    net = ConvFaceNet(VERTICES, options.input_hw, options.width, dropout=options.dropout)
    channels_last = "channels-last" in variant
    if channels_last:
        net = net.to(memory_format=torch.channels_last)
    step_net = torch.compile(net) if "compile" in variant else net
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-4)
    rng = np.random.default_rng(seed)
    batch = options.batch_size
    images = torch.from_numpy(rng.integers(0, 255, (batch, 1, *options.input_hw), dtype=np.uint8))
    if channels_last:
        images = images.contiguous(memory_format=torch.channels_last)
    animated = torch.arange(ANIMATED)
    target = torch.from_numpy(rng.normal(size=(batch, ANIMATED, 3)).astype(np.float32))
    bf16 = "bf16" in variant
    net.train()

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            vertices, _ = step_net(images)
        loss = torch.mean(torch.square(vertices.float().index_select(1, animated) - target))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    for _ in range(2):
        step()
    started = time.perf_counter()
    for _ in range(steps):
        step()
    return steps * batch / (time.perf_counter() - started)


@click.command()
@click.option("--steps", type=click.IntRange(min=1), default=8, show_default=True, help="Timed steps per variant.")
@click.option("--presets", default="quick,paper", show_default=True, help="Comma-separated presets.")
@click.option("--compile/--no-compile", "use_compile", default=False, help="Also time torch.compile (slow to build).")
@click.option("--threads", type=click.IntRange(min=1), default=None, help="torch threads [default: the preset's].")
def cli(steps, presets, use_compile, threads):
    flags = cpu_bf16_flags()
    print(f"CPU: {_cpu_name()}, {torch.get_num_threads()} torch threads; bf16 hardware: {', '.join(flags) or 'none'}")
    variants = ["fp32", "fp32 channels-last", "bf16 autocast", "bf16 autocast channels-last"]
    if use_compile:
        variants.append("fp32 compile")
    print(f"{'preset':8s} {'variant':30s} {'frames/s':>9s} {'vs fp32':>8s}")
    for preset in presets.split(","):
        options = load_options(preset.strip())
        torch.set_num_threads(threads or max(1, options.threads))
        reference = None
        for variant in variants:
            rate = time_steps(options, variant, steps if preset != "paper" else max(1, steps // 4))
            reference = reference or rate
            print(f"{preset:8s} {variant:30s} {rate:9.1f} {rate / reference:7.2f}x", flush=True)
            if preset == "paper" and variant == "fp32":
                epoch_s = PAPER_FRAMES / rate
                print(
                    f"{'':8s} paper epoch ({PAPER_FRAMES} frames): {epoch_s / 60:.1f} min; "
                    f"{PAPER_EPOCHS} epochs: {epoch_s * PAPER_EPOCHS / 3600:.0f} h projected on this CPU"
                )


def main(argv: list[str]) -> int:
    return cli.main(args=argv, prog_name="python -m bench training", standalone_mode=False) or 0

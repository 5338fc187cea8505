"""`trainer synth OUT_DIR`: write a synthetic actor_dir (click command; registered in trainer/cli.py).

Must never import torch; GL is only touched once the command runs.
"""

from __future__ import annotations

import click

from common.cli import CONTEXT, Command, config_option
from trainer.synth.actor import TRACKING_NOISE_MM, describe, synthesize_actor


@click.command(cls=Command, context_settings=CONTEXT)
@click.argument("out_dir", type=click.Path(file_okay=False, path_type=str))
@click.option(
    "--minutes",
    type=click.FloatRange(min=0.001),
    default=5.0,
    metavar="M",
    help="Minutes of footage (at --fps); the paper trains on 5-10.",
)
@click.option("--seed", type=int, default=0, help="Random seed: the face's proportions and every performance.")
@click.option("--width", type=click.IntRange(min=64), default=1200, metavar="PX", help="Centre-camera frame width.")
@click.option("--height", type=click.IntRange(min=64), default=1600, metavar="PX", help="Centre-camera frame height.")
@click.option("--fps", type=click.FloatRange(min=1.0), default=30.0, help="Frame rate of the shots.")
@click.option(
    "--val-fraction",
    type=click.FloatRange(0.01, 0.49),
    default=0.1,
    help="Share of frames in held-out validation shots.",
)
@click.option("--name", default=None, help="Actor name in actor.toml [default: OUT_DIR's name].")
@click.option(
    "--codec",
    type=click.Choice(["h264", "ffv1"]),
    default="h264",
    show_default=True,
    help="Frame video codec: h264 at a head-cam recorder's bit rate (as real footage comes), ffv1 lossless.",
)
@click.option(
    "--bit-rate-mbps",
    type=click.FloatRange(min=0.1),
    default=None,
    metavar="MBPS",
    help="H.264 bit rate [default: a head-cam recorder's, ~20 Mbit/s at 1200x1600, scaled by frame size].",
)
@click.option(
    "--tracking-noise-mm",
    type=click.FloatRange(min=0.0),
    default=TRACKING_NOISE_MM,
    show_default=True,
    metavar="MM",
    help="RMS of the tracking noise in the written vertices (0: exact); the truth goes to vertices_clean.npy.",
)
@click.option("--overwrite/--no-overwrite", default=False, help="Replace an existing actor in OUT_DIR.")
@click.option("--progress/--no-progress", default=True, help="Show a progress bar.")
@config_option()
def synth(
    out_dir,
    minutes,
    seed,
    width,
    height,
    fps,
    val_fraction,
    name,
    codec,
    bit_rate_mbps,
    tracking_noise_mm,
    overwrite,
    progress,
):
    """Write a synthetic actor (rendered centre-camera frames + ground-truth vertices) to OUT_DIR."""
    summary = synthesize_actor(
        out_dir,
        minutes,
        seed,
        source_size=(width, height),
        fps=fps,
        name=name,
        val_fraction=val_fraction,
        codec=codec,
        overwrite=overwrite,
        progress=progress,
        tracking_noise_mm=tracking_noise_mm,
        bit_rate=int(bit_rate_mbps * 1e6) if bit_rate_mbps else None,
    )
    click.echo(describe(summary))

"""`trainer check ACTOR_DIR` and `trainer contact-sheet ACTOR_DIR --out sheet.png` (click commands).

check prints every problem at once (file, shot, frame, field) and exits 1 if there is any; on a
clean actor it prints a summary of the data. Must never import torch (these start instantly).
"""

from __future__ import annotations

import os
import sys
from collections import Counter

# Damaged files are reported as problems with file and frame; FFmpeg's own log lines about the same
# damage would only bury that report. Must be set before OpenCV opens its first video.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

import dataclasses
import json

import click  # noqa: E402
from tqdm import tqdm

from common.atomic import atomic_write
from common.cli import CONTEXT, Command, Size, config_option  # noqa: E402
from common.errors import ExitCode  # noqa: E402
from common.names import describe_renaming  # noqa: E402
from common.ownership import refuse_existing  # noqa: E402
from formats.preprocess import PAPER_OUT_HW  # noqa: E402
from trainer.actordir.actor import check_actor, count_frames_to_decode, load_actor
from trainer.actordir.contact_sheet import write_contact_sheet
from trainer.actordir.sanity import vertex_notes

DECODE_CHOICES = ("all", "ends", "none")


@click.command(cls=Command, context_settings=CONTEXT)
@click.argument("actor_dir", type=click.Path(file_okay=False, path_type=str))
@click.option(
    "--decode",
    type=click.Choice(DECODE_CHOICES),
    default="all",
    help="Decode every frame (finds truncation anywhere), only the first and last frame of each shot, or none.",
)
@click.option("--progress/--no-progress", default=True, help="Show a progress bar while decoding.")
@click.option(
    "--json",
    "json_out",
    type=click.Path(dir_okay=False, allow_dash=True, path_type=str),
    default=None,
    help="Also write the problems as JSON (a list of {file, shot, frame, field, code, message}) to this file, "
    "'-' for stdout.",
)
@config_option()
def check(actor_dir, decode, progress, json_out):
    """Validate ACTOR_DIR and report every problem at once (exit status 1 if any)."""
    total = count_frames_to_decode(actor_dir, decode)
    bar = tqdm(
        total=total,
        unit="frame",
        desc="decoding",
        disable=not progress or total == 0,
        file=sys.stderr,
        dynamic_ncols=True,
    )
    try:
        problems = check_actor(actor_dir, decode=decode, progress=bar.update)
    finally:
        bar.close()
    if json_out:
        _write_json(json_out, actor_dir, problems)
        if json_out == "-":
            raise click.exceptions.Exit(ExitCode.INPUT if problems else ExitCode.OK)
    if problems:
        click.echo(f"{actor_dir}: {len(problems)} problem(s):", err=False)
        for problem in problems:
            click.echo(f"  - {problem}")
        raise click.exceptions.Exit(ExitCode.INPUT)
    actor = load_actor(actor_dir, decode="none")
    click.echo(summary(actor))

    notes = vertex_notes(actor)
    renamed = describe_renaming(actor.name, "actor.toml, field name:")
    if renamed:
        notes.append(renamed)
    if notes:
        click.echo(f"  {len(notes)} note(s) (legal data, but look before training):")
        for note in notes:
            click.echo(f"    - {note}")


def _write_json(target: str, actor_dir: str, problems) -> None:
    text = json.dumps(
        {"actor_dir": actor_dir, "ok": not problems, "problems": [dataclasses.asdict(p) for p in problems]}, indent=1
    )
    if target == "-":
        click.echo(text)
        return

    with atomic_write(target, "w") as fh:
        fh.write(text + "\n")


def summary(actor) -> str:
    frames_by_kind = Counter()
    for shot in actor.shots:
        frames_by_kind[shot.kind] += shot.frame_count
    total = actor.frame_count
    mix = ", ".join(
        f"{kind} {frames_by_kind[kind]} ({100 * frames_by_kind[kind] / total:.0f}%)" for kind in sorted(frames_by_kind)
    )
    train = sum(s.frame_count for s in actor.train_shots)
    val = sum(s.frame_count for s in actor.val_shots)
    mesh = actor.template
    regions = ", ".join(f"{n} {len(i)}" for n, i in mesh.regions.items()) or "none"
    lines = []
    crop_aspect = actor.crop.w / actor.crop.h
    input_aspect = PAPER_OUT_HW[1] / PAPER_OUT_HW[0]
    if abs(crop_aspect / input_aspect - 1) > 0.05:
        # Not an error (training and production stretch alike) but usually an unintended crop.
        lines.append(
            f"  note: crop aspect {crop_aspect:.3f} (w/h) differs from the {PAPER_OUT_HW[1]}x{PAPER_OUT_HW[0]} input's "
            f"{input_aspect:.3f}: the face is stretched {input_aspect / crop_aspect:.2f}x horizontally"
        )
    return "\n".join(
        [
            f"{actor.path}: OK, actor {actor.name!r}",
            f"  {len(actor.shots)} shots: {len(actor.train_shots)} train ({train} frames), "
            f"{len(actor.val_shots)} val ({val} frames)",
            f"  {total} frames = {total / actor.fps / 60:.2f} min at {actor.fps:g} fps; by kind: {mix}",
            f"  source {actor.source_size[0]}x{actor.source_size[1]} px, crop {actor.crop.as_tuple()} (x, y, w, h)",
            f"  template {mesh.vertex_count} vertices ({int(mesh.mask.sum())} animated), "
            f"{len(mesh.triangles)} triangles; regions: {regions}",
            *lines,
        ]
    )


@click.command("contact-sheet", cls=Command, context_settings=CONTEXT)
@click.argument("actor_dir", type=click.Path(exists=True, file_okay=False, path_type=str))
@click.option(
    "--out",
    "out_path",
    type=click.Path(dir_okay=False, path_type=str),
    default="contact_sheet.png",
    help="PNG to write.",
)
@click.option("--per-kind", type=click.IntRange(1, 16), default=4, help="Sample frames per shot kind.")
@click.option(
    "--input-hw",
    type=Size("rows-columns", min_px=8),
    default="240x320",
    help="Network input size for the preprocessed column.",
)
@click.option("--thumb-height", type=click.IntRange(64, 2000), default=320, help="Height of each raw thumbnail (px).")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out picture.")
@config_option()
def contact_sheet(actor_dir, out_path, per_kind, input_hw, thumb_height, overwrite):
    """Save a PNG of sample frames per shot kind: raw (crop drawn) beside the preprocessed network input."""
    refuse_existing(out_path, overwrite=overwrite)
    actor = load_actor(actor_dir)  # an ActorDirError lists every problem, as `trainer check` would
    write_contact_sheet(actor, out_path, per_kind=per_kind, out_hw=tuple(input_hw), thumb_height=thumb_height)
    click.echo(f"wrote {out_path}")

"""Generate a synthetic actor_dir: the embedded default for the demo, the tests and accuracy figures.

Shots of all four kinds in the paper's mix (~5% range-of-motion + ~5% FACS, ~30% pangrams, ~60%
in-character; 100-2000 frames each, scaled down for short actors), with ~10% of the frames in
held-out validation shots (pangram and in-character, like the production material). Frames come
from the centre-camera renderer with small head motion and LED flicker; vertices are the
head-stabilised ground truth. Everything goes through trainer.actordir.ActorWriter.

    trainer synth actors/synth --minutes 5 --seed 0          # 9000 frames at 1200x1600
    trainer synth /tmp/tiny --minutes 0.05 --width 300 --height 400   # a few seconds

Must stay deterministic for a seed (same seed, same options: same vertices and same pixels on the
same GL implementation), and must never leave a half-written shot (ActorWriter's partial dirs).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from formats.preprocess import Crop
from formats.rig import write_rig
from trainer.actordir import ActorWriter
from trainer.synth.face import CONTROL_NAMES, FaceModel
from trainer.synth.headcam import EXPOSURE_S, HeadCam, headcam_bit_rate
from trainer.synth.performance import (
    SHOT_KINDS,
    generate_controls,
    generate_head_motion,
    generate_light_gain,
    generate_micro_motion,
)
from trainer.synth.render import CameraRenderer, HeadPose
from trainer.synth.rig import RIG_NOTE, synth_rig, true_weights
from trainer.synth.tracking import tracking_noise

KIND_SHARE = {"rom": 0.05, "facs": 0.05, "pangram": 0.30, "in_character": 0.60}
VAL_KIND_SHARE = {"pangram": 1.0 / 3.0, "in_character": 2.0 / 3.0}
SHOT_FRAMES_RANGE = (100, 2000)
TRACKING_NOISE_MM = 0.2  # RMS left by multi-view optical-flow tracking (~0.1-0.3 mm)
HEAD_MOTION_AMOUNT = {"rom": 0.6, "facs": 0.6, "pangram": 0.8, "in_character": 1.0}


@dataclass(frozen=True)
class ShotPlan:
    name: str
    kind: str
    split: str
    frames: int
    index: int  # feeds the shot's own random stream


@dataclass
class SynthSummary:
    out_dir: Path
    frames: int
    shots: list[ShotPlan]
    seconds: float
    frames_per_s: float
    render_s: float = 0.0
    write_s: float = 0.0
    crop: tuple[int, int, int, int] = (0, 0, 0, 0)
    source_size: tuple[int, int] = (0, 0)
    disk_bytes: int = 0
    notes: dict = field(default_factory=dict)


def shot_length_range(total_frames: int) -> tuple[int, int]:
    """The paper's 100-2000 frames per shot, scaled down so a short actor still has every kind."""
    low = int(np.clip(total_frames // 14, 6, SHOT_FRAMES_RANGE[0]))
    high = int(np.clip(total_frames // 4, low, SHOT_FRAMES_RANGE[1]))
    return low, high


def _split_budget(rng, budget: int, low: int, high: int) -> list[int]:
    lengths = []
    remaining = max(budget, low)
    while remaining > 0:
        length = int(rng.integers(low, high + 1))
        if remaining - length < low:
            length = remaining
        lengths.append(length)
        remaining -= length
    return lengths


def plan_shots(total_frames: int, rng: np.random.Generator, val_fraction: float = 0.1) -> list[ShotPlan]:
    """Shot names, kinds, splits and lengths for an actor of about total_frames frames."""
    if total_frames < 1:
        raise ValueError(f"an actor needs at least one frame, got {total_frames}")
    if not 0.0 < val_fraction < 0.5:
        raise ValueError(f"val_fraction must be in (0, 0.5), got {val_fraction}")
    low, high = shot_length_range(total_frames)
    val_budget = max(int(round(val_fraction * total_frames)), low)
    plans: list[tuple[str, str, int]] = []
    for kind in SHOT_KINDS:
        budget = int(round(KIND_SHARE[kind] * total_frames))
        val_share = int(round(VAL_KIND_SHARE.get(kind, 0.0) * val_budget))
        if val_budget < 2 * low:  # too short for two validation shots: one in-character shot
            val_share = val_budget if kind == "in_character" else 0
        if val_share:
            val_share = max(val_share, low)
        for length in _split_budget(rng, budget - val_share, low, high):
            plans.append((kind, "train", length))
        if val_share:
            for length in _split_budget(rng, val_share, low, high):
                plans.append((kind, "val", length))
    counters = dict.fromkeys(SHOT_KINDS, 0)
    out = []
    for index, (kind, split, length) in enumerate(plans):
        counters[kind] += 1
        out.append(ShotPlan(f"{kind}_{counters[kind]:02d}", kind, split, length, index))
    return out


def actor_plan(minutes: float, seed: int, fps: float = 30.0, val_fraction: float = 0.1) -> list[ShotPlan]:
    """The shots synthesize_actor writes for these options."""
    total = max(int(round(minutes * 60.0 * fps)), 1)
    return plan_shots(total, np.random.default_rng([seed, 0x5407]), val_fraction)


def shot_performance(plan: ShotPlan, seed: int, fps: float):
    """(controls (T, C), head motion (T, 7), light gain (T,)) of one planned shot: its own random
    stream, so any shot can be regenerated alone."""
    rng = np.random.default_rng([seed, 0x5407, plan.index])
    controls = generate_controls(plan.kind, plan.frames, fps, rng)
    head = generate_head_motion(plan.frames, fps, rng, HEAD_MOTION_AMOUNT[plan.kind])
    gain = generate_light_gain(plan.frames, fps, rng)
    return controls, head, gain


def shot_micro_motion(plan: ShotPlan, seed: int, fps: float, count: int) -> np.ndarray:
    """(T, count) micro-motion activations of one planned shot, from a stream of its own (the
    controls, head motion and light of a shot do not change with the face's micro-motion)."""
    return generate_micro_motion(plan.frames, fps, np.random.default_rng([seed, 0x5407, plan.index, 1]), count)


def shot_tracking_noise(plan: ShotPlan, seed: int, fps: float, face: FaceModel, rms_mm: float) -> np.ndarray:
    """(T, V, 3) cm tracking noise of one planned shot (a stream of its own)."""
    rng = np.random.default_rng([seed, 0x5407, plan.index, 2])
    return tracking_noise(rng, plan.frames, fps, face.rest_vertices, face.template.mask, rms_mm)


def sensor_stream(plan: ShotPlan, seed: int) -> np.random.Generator:
    """The head-cam sensor's noise of one planned shot (a stream of its own)."""
    return np.random.default_rng([seed, 0x5407, plan.index, 3])


def image_motion_px(renderer: CameraRenderer, head: np.ndarray, fps: float) -> np.ndarray:
    """(T, 2) px: how far the face moves in the picture during each frame's exposure (motion blur)."""
    lay = renderer.face.layout
    centre = np.array([0.0, 0.5 * (lay.eye_y_cm + lay.mouth_y_cm), lay.face_front_z_cm - 1.0])
    track = np.stack([renderer.project(centre, HeadPose.from_array(h)) for h in head])
    velocity = np.gradient(track, axis=0) if len(track) > 1 else np.zeros_like(track)
    return velocity * (EXPOSURE_S * fps)


def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def synthesize_actor(
    out_dir,
    minutes: float,
    seed: int = 0,
    source_size=(1200, 1600),
    fps: float = 30.0,
    name: str | None = None,
    val_fraction: float = 0.1,
    codec: str = "h264",
    overwrite: bool = False,
    progress: bool = True,
    tracking_noise_mm: float = TRACKING_NOISE_MM,
    bit_rate: int | None = None,
) -> SynthSummary:
    """Write a synthetic actor_dir of about `minutes` of footage; returns what was written and how fast.

    The vertices written are what a tracker would export (the truth plus tracking_noise_mm RMS of
    correlated noise); the truth goes to each shot's vertices_clean.npy when there is noise. Frames
    are what the head-cam records (trainer.synth.headcam): codec "h264" at a head-cam recorder's bit
    rate (bit_rate bits/s, default headcam_bit_rate), "ffv1" lossless."""
    if not minutes > 0:
        raise ValueError(f"minutes must be > 0, got {minutes}")
    if not tracking_noise_mm >= 0:
        raise ValueError(f"tracking_noise_mm must be >= 0, got {tracking_noise_mm}")
    width, height = int(source_size[0]), int(source_size[1])
    out_dir = Path(out_dir)
    started = time.perf_counter()
    plans = actor_plan(minutes, seed, fps, val_fraction)
    face = FaceModel(seed)
    renderer = CameraRenderer(face, width, height)
    headcam = HeadCam(width, height)
    crop = Crop(*renderer.crop)
    notes = (
        f"synthetic actor (trainer.synth), seed {seed}; {face.template.vertex_count} vertices, "
        f"controls: {', '.join(CONTROL_NAMES)}"
    )
    render_s = write_s = 0.0
    frames_written = 0
    bar = tqdm(total=sum(p.frames for p in plans), unit="frame", desc="synth", disable=not progress, file=sys.stderr)
    try:
        with ActorWriter(
            out_dir,
            name or out_dir.name or "synth",
            fps,
            (width, height),
            crop,
            face.template,
            notes=notes,
            codec=codec,
            overwrite=overwrite,
            bit_rate=(bit_rate or headcam_bit_rate((width, height), fps)) if codec == "h264" else None,
        ) as writer:
            rig = synth_rig(face, name or out_dir.name or "synth")
            write_rig(out_dir, rig, RIG_NOTE)
            for plan in plans:
                controls, head, gain = shot_performance(plan, seed, fps)
                micro = shot_micro_motion(plan, seed, fps, face.micro_count)
                bar.set_postfix_str(plan.name)
                with writer.add_shot(plan.name, plan.kind, plan.split, notes=f"seed {seed}, shot {plan.index}") as shot:
                    shot.save_array("rig_weights.npy", true_weights(rig, face.control_names, controls))
                    truth = np.stack([face.evaluate(c, m) for c, m in zip(controls, micro, strict=True)])
                    noise = shot_tracking_noise(plan, seed, fps, face, tracking_noise_mm)
                    if tracking_noise_mm > 0:
                        shot.save_array("vertices_clean.npy", truth)
                    motion = image_motion_px(renderer, head, fps)
                    sensor_rng = sensor_stream(plan, seed)
                    for t in range(plan.frames):
                        tic = time.perf_counter()
                        # The camera sees the real face; only the exported vertices carry the tracker's error.
                        picture = renderer.render(truth[t], HeadPose.from_array(head[t]), float(gain[t]))
                        frame = headcam.process(picture, motion[t], sensor_rng)
                        toc = time.perf_counter()
                        shot.append(frame, truth[t] + noise[t])
                        write_s += time.perf_counter() - toc
                        render_s += toc - tic
                        frames_written += 1
                        bar.update(1)
    finally:
        bar.close()
        renderer.release()
    seconds = time.perf_counter() - started
    summary = SynthSummary(
        out_dir=out_dir,
        frames=frames_written,
        shots=plans,
        seconds=seconds,
        frames_per_s=frames_written / max(seconds, 1e-9),
        render_s=render_s,
        write_s=write_s,
        crop=crop.as_tuple(),
        source_size=(width, height),
        disk_bytes=_dir_bytes(out_dir),
    )
    return summary


def describe(summary: SynthSummary) -> str:
    """The closing lines a person reads after `trainer synth`."""
    kinds = {k: sum(p.frames for p in summary.shots if p.kind == k) for k in SHOT_KINDS}
    val = sum(p.frames for p in summary.shots if p.split == "val")
    mix = ", ".join(f"{k} {100.0 * n / max(summary.frames, 1):.0f}%" for k, n in kinds.items())
    w, h = summary.source_size
    return (
        f"wrote {summary.frames} frames in {len(summary.shots)} shots ({mix}; val {val} frames in "
        f"{sum(p.split == 'val' for p in summary.shots)} shots) to {summary.out_dir}\n"
        f"source {w}x{h}, crop {','.join(map(str, summary.crop))}, {summary.disk_bytes / 1e6:.1f} MB on disk\n"
        f"generation: {summary.seconds:.1f} s, {summary.frames_per_s:.2f} frames/s "
        f"(render {summary.render_s:.1f} s, encode+write {summary.write_s:.1f} s)"
    )

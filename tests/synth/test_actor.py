"""A tiny synthetic actor written through `trainer synth` and read back through trainer.actordir."""

import numpy as np
import pytest
from click.testing import CliRunner

from formats.preprocess import Crop
from trainer.actordir import check_actor, load_actor
from trainer.cli import main as trainer_main
from trainer.synth.actor import (
    SHOT_FRAMES_RANGE,
    TRACKING_NOISE_MM,
    actor_plan,
    image_motion_px,
    plan_shots,
    sensor_stream,
    shot_micro_motion,
    shot_performance,
    shot_tracking_noise,
)
from trainer.synth.face import FaceModel
from trainer.synth.headcam import HeadCam
from trainer.synth.render import CameraRenderer, HeadPose

SEED = 5
SIZE = (240, 320)
FPS = 30.0
MINUTES = 0.03  # ~60 frames: every kind, a validation shot, a few seconds to render


@pytest.fixture(scope="module")
def actor_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    config = root / "synth.toml"
    config.write_text(f"seed = {SEED}\nminutes = 2.0\nwidth = {SIZE[0]}\nheight = {SIZE[1]}\n")
    out = root / "tiny"
    # --minutes overrides the config file's 2.0; the rest comes from the file.
    result = CliRunner().invoke(
        trainer_main,
        ["synth", str(out), "--config", str(config), "--minutes", str(MINUTES), "--codec", "ffv1", "--no-progress"],
    )
    assert result.exit_code == 0, result.output
    assert (
        "frames/s" in result.output
        and f"wrote {sum(p.frames for p in actor_plan(MINUTES, SEED, FPS))} frames" in result.output
    )
    return out


def test_tiny_actor_passes_trainer_check(actor_dir):
    assert check_actor(actor_dir) == []
    actor = load_actor(actor_dir)
    assert actor.source_size == SIZE and actor.fps == FPS and actor.units == "cm"
    assert {s.kind for s in actor.shots} == {"rom", "facs", "pangram", "in_character"}
    assert actor.val_shots and actor.train_shots
    assert sum(s.frame_count for s in actor.shots) == sum(p.frames for p in actor_plan(MINUTES, SEED, FPS))
    face = FaceModel(SEED)
    assert actor.template.vertex_count == face.template.vertex_count >= 5000
    np.testing.assert_array_equal(actor.template.triangles, face.template.triangles)
    assert set(actor.template.regions) == {"mouth", "eyes", "brows", "rest"}
    x, y, w, h = actor.crop.as_tuple()
    assert x + w <= SIZE[0] and y + h <= SIZE[1] and abs(w / h - 4 / 3) < 0.02


def test_shots_hold_the_ground_truth_and_the_rendered_frames(actor_dir):
    actor = load_actor(actor_dir)
    face = FaceModel(SEED)
    plans = {p.name: p for p in actor_plan(MINUTES, SEED, FPS)}
    shot = next(s for s in actor.shots if s.kind == "pangram")
    controls, head, gain = shot_performance(plans[shot.name], SEED, FPS)
    micro = shot_micro_motion(plans[shot.name], SEED, FPS, face.micro_count)
    stored = np.asarray(shot.vertices())
    expected = np.stack([face.evaluate(c, m) for c, m in zip(controls, micro, strict=True)])
    np.testing.assert_array_equal(shot.vertices_clean(), expected)  # head-stabilised truth, no head motion
    noise = shot_tracking_noise(plans[shot.name], SEED, FPS, face, TRACKING_NOISE_MM)
    np.testing.assert_array_equal(stored, expected + noise)  # the targets are tracked: truth + tracking noise
    noise_mm = 10 * np.sqrt(np.mean(np.sum((stored - expected)[:, face.template.mask] ** 2, axis=2)))
    assert abs(noise_mm - TRACKING_NOISE_MM) < 1e-3
    renderer = CameraRenderer(face, *SIZE)
    camera = HeadCam(*SIZE)
    try:
        assert Crop(*renderer.crop) == actor.crop
        motion = image_motion_px(renderer, head, FPS)
        sensor = sensor_stream(plans[shot.name], SEED)  # sequential: every frame in order
        with shot.open_frames() as frames:
            for t, frame in enumerate(frames.iter()):
                picture = renderer.render(expected[t], HeadPose.from_array(head[t]), float(gain[t]))
                again = camera.process(picture, motion[t], sensor)
                if t in (0, shot.frame_count - 1):
                    # Lossless video, deterministic render and sensor: the head-cam picture exactly.
                    np.testing.assert_array_equal(frame, again)
    finally:
        renderer.release()


def test_existing_actor_is_not_overwritten(actor_dir):
    result = CliRunner().invoke(trainer_main, ["synth", str(actor_dir), "--minutes", "0.01", "--no-progress"])
    assert result.exit_code != 0 and "already holds an actor" in result.output


def test_plan_follows_the_papers_mix_for_a_full_actor():
    plans = plan_shots(9000, np.random.default_rng(0))  # 5 minutes at 30 fps
    total = sum(p.frames for p in plans)
    assert abs(total - 9000) <= SHOT_FRAMES_RANGE[0]
    share = {k: sum(p.frames for p in plans if p.kind == k) / total for k in ("rom", "facs", "pangram", "in_character")}
    assert 0.07 < share["rom"] + share["facs"] < 0.13
    assert 0.25 < share["pangram"] < 0.35 and 0.55 < share["in_character"] < 0.65
    val = sum(p.frames for p in plans if p.split == "val") / total
    assert 0.08 < val < 0.13
    assert {p.kind for p in plans if p.split == "val"} <= {"pangram", "in_character"}
    assert all(SHOT_FRAMES_RANGE[0] <= p.frames <= SHOT_FRAMES_RANGE[1] for p in plans)
    assert len({p.name for p in plans}) == len(plans)
    assert plans == plan_shots(9000, np.random.default_rng(0))

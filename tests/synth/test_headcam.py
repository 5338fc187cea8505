"""The head-cam's picture: defocus, vignetting, motion blur, sensor noise, and H.264 at a recorder's rate."""

import numpy as np
import pytest

from formats.media import open_frames
from trainer.actordir import check_actor, load_actor
from trainer.synth.actor import actor_plan, synthesize_actor
from trainer.synth.headcam import HeadCam, headcam_bit_rate

SIZE = (240, 320)


def _flat(value=128):
    return np.full((SIZE[1], SIZE[0], 3), value, np.uint8)


def test_sensor_noise_grows_with_light_and_corners_are_darker():
    camera = HeadCam(*SIZE)
    rng = np.random.default_rng(0)
    dark = camera.process(_flat(30), (0.0, 0.0), rng).astype(float)
    bright = camera.process(_flat(200), (0.0, 0.0), rng).astype(float)
    centre = (slice(140, 180), slice(100, 140))
    assert 1.0 < dark[centre].std() < bright[centre].std() < 6.0  # read noise, then shot noise on top
    assert abs(bright[centre].mean() - 200) < 3
    corner = bright[:20, :20].mean()
    assert 0.65 * 200 < corner < 0.85 * 200  # vignetting
    a = camera.process(_flat(), (0.0, 0.0), np.random.default_rng(4))
    np.testing.assert_array_equal(a, camera.process(_flat(), (0.0, 0.0), np.random.default_rng(4)))


def test_fast_motion_smears_along_the_motion_and_slow_motion_does_not():
    camera = HeadCam(*SIZE)
    assert camera.blur_kernel((0.2, 0.1)) is None
    kernel = camera.blur_kernel((6.0, 0.0))
    assert abs(kernel.sum() - 1.0) < 1e-6
    rows, cols = np.nonzero(kernel > 1e-3)
    assert np.ptp(cols) >= 6 and np.ptp(rows) <= 1  # a horizontal line ~6 px long
    edge = _flat(40)
    edge[:, SIZE[0] // 2 :] = 220
    still = camera.process(edge, (0.0, 0.0), np.random.default_rng(1)).astype(float)
    moving = camera.process(edge, (8.0, 0.0), np.random.default_rng(1)).astype(float)

    def ramp_px(image):  # columns between dark and bright: the edge's width
        profile = image[150:170].mean(axis=(0, 2))
        return np.count_nonzero((profile > 70) & (profile < 190))

    assert ramp_px(moving) >= ramp_px(still) + 4


@pytest.fixture(scope="module")
def h264_actor(tmp_path_factory):
    out = tmp_path_factory.mktemp("h264") / "actor"
    synthesize_actor(out, 0.02, seed=3, source_size=SIZE, progress=False)  # the default: H.264
    return out


def test_h264_actor_is_read_frame_exact_by_both_readers_at_a_recorders_bit_rate(h264_actor):
    assert check_actor(h264_actor) == []
    actor = load_actor(h264_actor)
    plans = {p.name: p.frames for p in actor_plan(0.02, 3)}
    total_bytes, total_frames = 0, 0
    for shot in actor.shots:
        assert shot.frames_path.name == "video.mp4"
        decoded = {}
        for backend in ("opencv", "pyav"):
            with open_frames(shot.frames_path, backend=backend) as frames:
                decoded[backend] = np.stack(list(frames.iter()))
        assert len(decoded["opencv"]) == len(decoded["pyav"]) == plans[shot.name] == shot.frame_count
        np.testing.assert_array_equal(decoded["opencv"], decoded["pyav"])  # H.264 decoding is exact
        total_bytes += shot.frames_path.stat().st_size
        total_frames += shot.frame_count
    bits_per_s = 8 * total_bytes / (total_frames / 30.0)
    assert 0.3 < bits_per_s / headcam_bit_rate(SIZE, 30.0) < 1.6

"""Performance curves: shapes, ranges, smoothness over time, per-kind character, determinism."""

import numpy as np
import pytest

from trainer.synth.face import CONTROL_NAMES, SIGNED_CONTROLS
from trainer.synth.performance import (
    HEAD_ROTATION_DEG,
    HEAD_TRANSLATION_CM,
    HEAD_ZOOM,
    SHOT_KINDS,
    generate_controls,
    generate_head_motion,
    generate_light_gain,
)

FPS = 30.0
INDEX = {n: i for i, n in enumerate(CONTROL_NAMES)}


def _lag1(x):
    return np.corrcoef(x[:-1], x[1:])[0, 1]


@pytest.mark.parametrize("kind", SHOT_KINDS)
def test_controls_are_in_range_smooth_and_deterministic(kind):
    curves = generate_controls(kind, 600, FPS, np.random.default_rng(7))
    assert curves.shape == (600, len(CONTROL_NAMES)) and curves.dtype == np.float32
    lower = np.array([-1.0 if n in SIGNED_CONTROLS else 0.0 for n in CONTROL_NAMES])
    assert np.all(curves >= lower) and np.all(curves <= 1.0)
    active = [i for i in range(curves.shape[1]) if curves[:, i].std() > 0.02]
    assert len(active) >= 8, f"{kind}: only {len(active)} controls move"
    for i in active:  # not independent noise per frame: consecutive frames are strongly correlated
        assert _lag1(curves[:, i]) > 0.8, f"{kind}: {CONTROL_NAMES[i]} jumps from frame to frame"
    np.testing.assert_array_equal(curves, generate_controls(kind, 600, FPS, np.random.default_rng(7)))
    assert not np.array_equal(curves, generate_controls(kind, 600, FPS, np.random.default_rng(8)))


def test_kinds_have_their_character():
    rng = np.random.default_rng(0)
    rom = generate_controls("rom", 1800, FPS, rng)
    assert rom[:, INDEX["jaw_open"]].max() > 0.8  # extreme poses are reached...
    held = np.mean(np.abs(np.diff(rom, axis=0)).max(axis=1) < 0.005)
    assert held > 0.2  # ...and held
    facs = generate_controls("facs", 1800, FPS, rng)
    big = np.abs(facs) > 0.5
    big[:, [INDEX["blink_L"], INDEX["blink_R"]]] = False  # spontaneous blinks ride along
    assert np.all(big.sum(axis=1) <= 1)  # one action unit at a time
    speech = generate_controls("pangram", 1800, FPS, rng)
    jaw = speech[:, INDEX["jaw_open"]]
    crossings = np.sum(np.diff(np.sign(jaw - np.median(jaw))) != 0) / (1800 / FPS) / 2.0
    assert 1.5 < crossings < 10.0, f"jaw opens {crossings:.1f} times/s; speech syllables are ~2-8/s"
    story = generate_controls("in_character", 1800, FPS, rng)
    for curves in (speech, story):
        blinks = np.sum(np.diff((curves[:, INDEX["blink_L"]] > 0.5).astype(int)) == 1)
        assert 5 <= blinks <= 40  # ~every 2-6 s over 60 s
    assert story[:, INDEX["gaze_x"]].std() > speech[:, INDEX["gaze_x"]].std()


def test_head_motion_is_small_and_smooth():
    motion = generate_head_motion(3000, FPS, np.random.default_rng(1))
    assert motion.shape == (3000, 7)
    assert np.abs(motion[:, :3]).max() <= HEAD_TRANSLATION_CM
    assert np.abs(motion[:, 3:6]).max() <= HEAD_ROTATION_DEG
    assert np.abs(motion[:, 6] - 1.0).max() <= HEAD_ZOOM
    assert motion[:, :3].std() > 0.15 * HEAD_TRANSLATION_CM  # it does move
    for j in range(7):
        assert _lag1(motion[:, j]) > 0.95


def test_flicker_is_a_few_percent_beating_at_the_alias_frequency():
    gain = generate_light_gain(3000, FPS, np.random.default_rng(2))
    assert 0.9 < gain.min() and gain.max() < 1.1
    assert 0.01 < gain.std() < 0.05
    # 100 Hz LED ripple sampled at 30 fps aliases to |100 - 3 * 30| = 10 Hz.
    spectrum = np.abs(np.fft.rfft(gain - gain.mean()))
    freqs = np.fft.rfftfreq(len(gain), 1.0 / FPS)
    assert abs(freqs[np.argmax(spectrum)] - 10.0) < 0.1


def test_bad_kind_is_refused():
    with pytest.raises(ValueError, match="shot kind must be one of"):
        generate_controls("improv", 10, FPS, np.random.default_rng(0))

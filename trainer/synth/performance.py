"""Performances for the synthetic actor: control curves per shot kind, head motion, LED flicker.

Every curve is smooth over time the way a face moves (eased transitions and holds, coarticulated
visemes, blinks, saccades, slow noise), never independent noise per frame: the network is judged
on temporal stability, so the training data must have real temporal structure.

Shot kinds (SPEC, "Training set composition"): rom (extreme poses held and transitioned), facs
(single action units in turn), pangram (speech-like viseme sequences in an emotional tone), and
in_character (talking, reacting, listening; mixed emotions, blinks, gaze shifts).

Must never draw random numbers except from the rng it is given (determinism for a seed).
"""

from __future__ import annotations

import numpy as np

from trainer.synth.detail import MICRO_AMPLITUDE_CM
from trainer.synth.face import CONTROL_NAMES, SIGNED_CONTROLS

SHOT_KINDS = ("rom", "facs", "pangram", "in_character")
HEAD_MOTION_FIELDS = ("tx_cm", "ty_cm", "tz_cm", "rx_deg", "ry_deg", "rz_deg", "zoom")
HEAD_TRANSLATION_CM = 1.0
HEAD_ROTATION_DEG = 3.0
HEAD_ZOOM = 0.03
JOLT_RISE_S = 0.12  # a quick head move takes this long
MAINS_HZ = 50.0
FLICKER_DEPTH = 0.05  # peak-to-mean light modulation of the LEDs before the exposure averages it
EXPOSURE_S = 0.004

_INDEX = {name: i for i, name in enumerate(CONTROL_NAMES)}
_LOWER = np.array([-1.0 if n in SIGNED_CONTROLS else 0.0 for n in CONTROL_NAMES])


def pose(**values) -> np.ndarray:
    """A control vector from keyword values; `both_*` sets the _L and _R pair."""
    out = np.zeros(len(CONTROL_NAMES))
    for name, value in values.items():
        names = [f"{name[5:]}_L", f"{name[5:]}_R"] if name.startswith("both_") else [name]
        for n in names:
            if n not in _INDEX:
                raise KeyError(f"unknown control {n!r}; controls: {', '.join(CONTROL_NAMES)}")
            out[_INDEX[n]] = value
    return out


ROM_POSES = [
    pose(jaw_open=1.0),
    pose(jaw_open=0.25, jaw_side=1.0),
    pose(jaw_open=0.25, jaw_side=-1.0),
    pose(jaw_open=0.15, jaw_forward=1.0),
    pose(pucker=1.0),
    pose(funnel=1.0, jaw_open=0.2),
    pose(both_lip_corner_pull=1.0, squint=0.4),
    pose(both_lip_corner_pull=0.9, jaw_open=0.5, squint=0.5),
    pose(both_brow_raise=1.0, gaze_y=0.15),
    pose(both_blink=1.0, squint=1.0, both_brow_lower=0.5),
    pose(both_brow_lower=1.0, sneer=0.3),
    pose(cheek_puff=1.0),
    pose(sneer=1.0, upper_lip_raise=0.6),
    pose(upper_lip_raise=1.0, lower_lip_raise=0.2),
    pose(lower_lip_raise=1.0),
    pose(jaw_open=1.0, both_brow_raise=1.0, upper_lip_raise=0.6),
    pose(gaze_x=1.0),
    pose(gaze_x=-1.0),
    pose(gaze_y=1.0, both_brow_raise=0.3),
    pose(gaze_y=-1.0),
    pose(lip_corner_pull_L=1.0, brow_raise_L=0.6),
    pose(lip_corner_pull_R=1.0, brow_raise_R=0.6),
]

# Mouth shapes of speech (visemes), as control targets.
VISEMES = {
    "AA": pose(jaw_open=0.6),
    "AE": pose(jaw_open=0.45, both_lip_corner_pull=0.25),
    "EE": pose(jaw_open=0.15, both_lip_corner_pull=0.45),
    "IH": pose(jaw_open=0.25, both_lip_corner_pull=0.2),
    "OH": pose(jaw_open=0.4, funnel=0.6),
    "OO": pose(jaw_open=0.15, pucker=0.8),
    "MBP": pose(lower_lip_raise=0.35),
    "FV": pose(lower_lip_raise=0.6, upper_lip_raise=0.25, jaw_open=0.08),
    "TH": pose(jaw_open=0.22),
    "TDN": pose(jaw_open=0.18, both_lip_corner_pull=0.1),
    "KG": pose(jaw_open=0.3),
    "S": pose(jaw_open=0.08, both_lip_corner_pull=0.25),
    "SH": pose(jaw_open=0.12, funnel=0.5),
    "R": pose(jaw_open=0.2, pucker=0.4),
    "W": pose(jaw_open=0.1, pucker=0.9),
    "L": pose(jaw_open=0.3),
}
_VOWELS = ("AA", "AE", "EE", "IH", "OH", "OO")
_CONSONANTS = tuple(v for v in VISEMES if v not in _VOWELS)

# Emotional tones (pangrams are read in several; in-character material mixes them).
EMOTIONS = {
    "neutral": pose(),
    "happy": pose(both_lip_corner_pull=0.45, squint=0.3, both_brow_raise=0.1),
    "angry": pose(both_brow_lower=0.7, sneer=0.3, squint=0.3),
    "sad": pose(both_brow_raise=0.35, both_brow_lower=0.2, lower_lip_raise=0.3),
    "surprised": pose(both_brow_raise=0.8, jaw_open=0.2),
    "disgusted": pose(sneer=0.7, upper_lip_raise=0.4, both_brow_lower=0.3),
    "fearful": pose(both_brow_raise=0.6, both_brow_lower=0.3, jaw_open=0.1, both_lip_corner_pull=0.15),
    "contempt": pose(lip_corner_pull_L=0.5, brow_raise_L=0.2),
}


def _ease(t):
    """Minimum-jerk ease from 0 to 1 (zero velocity and acceleration at both ends)."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * t * (10.0 + t * (-15.0 + 6.0 * t))


def keyframe_curve(times_s, values, frames: int, fps: float) -> np.ndarray:
    """Eased interpolation through (time, value-vector) keys; held before the first, after the last."""
    times_s = np.asarray(times_s, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    t = np.arange(frames) / fps
    if len(times_s) == 1:
        return np.repeat(values[:1], frames, axis=0)
    k = np.clip(np.searchsorted(times_s, t, side="right") - 1, 0, len(times_s) - 2)
    span = np.maximum(times_s[k + 1] - times_s[k], 1e-9)
    a = _ease((t - times_s[k]) / span)[:, None]
    return values[k] * (1.0 - a) + values[k + 1] * a


def smooth_noise(rng, frames: int, fps: float, timescale_s: float, dims: int = 1) -> np.ndarray:
    """(frames, dims) Gaussian-filtered noise with unit standard deviation and the given timescale."""
    sigma = max(timescale_s * fps, 0.5)
    radius = int(np.ceil(3.0 * sigma))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    kernel /= np.sqrt(np.sum(kernel**2))  # unit output variance for unit white noise
    white = rng.standard_normal((frames + 2 * radius, dims))
    out = np.stack([np.convolve(white[:, d], kernel, mode="valid") for d in range(dims)], axis=1)
    return out[:frames]


def blink_curve(rng, frames: int, fps: float, mean_interval_s: float = 3.5) -> np.ndarray:
    """(frames,) lid closure: fast close (~100 ms), brief hold, slower open (~200 ms)."""
    out = np.zeros(frames)
    t = np.arange(frames) / fps
    start = rng.uniform(0.2, mean_interval_s)
    while start < frames / fps:
        close, hold, reopen = rng.uniform(0.07, 0.12), rng.uniform(0.0, 0.05), rng.uniform(0.15, 0.25)
        depth = rng.uniform(0.85, 1.0)
        rising = _ease((t - start) / close)
        falling = 1.0 - _ease((t - start - close - hold) / reopen)
        out = np.maximum(out, depth * np.minimum(rising, falling) * (t >= start))
        start += close + hold + reopen + max(0.4, rng.gamma(2.0, mean_interval_s / 2.0))
    return out


def gaze_curve(rng, frames: int, fps: float, spread_x: float, spread_y: float) -> np.ndarray:
    """(frames, 2) gaze: fixations held 0.4-2.5 s joined by ~50 ms saccades, plus slight drift."""
    keys_t, keys_v = [0.0], [np.array([rng.normal(0, spread_x / 2), rng.normal(0, spread_y / 2)])]
    t = 0.0
    while t < frames / fps:
        t += rng.uniform(0.4, 2.5)
        target = np.array([rng.uniform(-spread_x, spread_x), rng.uniform(-spread_y, spread_y)])
        keys_t += [t, t + rng.uniform(0.035, 0.07)]
        keys_v += [keys_v[-1], target]
    curve = keyframe_curve(keys_t, keys_v, frames, fps)
    return curve + 0.02 * smooth_noise(rng, frames, fps, 0.3, 2)


def _poses_in_turn(rng, poses, frames, fps, ramp_s, hold_s, rest_s, intensity):
    """Each pose ramps in, holds, ramps out and rests, in turn, until the shot is full."""
    keys_t, keys_v = [0.0], [np.zeros(len(CONTROL_NAMES))]
    t = rng.uniform(0.1, 0.4)
    order = rng.permutation(len(poses))
    i = 0
    while t < frames / fps:
        target = poses[order[i % len(poses)]] * rng.uniform(*intensity)
        ramp, hold = rng.uniform(*ramp_s), rng.uniform(*hold_s)
        keys_t += [t, t + ramp, t + ramp + hold, t + 2 * ramp + hold]
        keys_v += [np.zeros(len(CONTROL_NAMES)), target, target, np.zeros(len(CONTROL_NAMES))]
        t += 2 * ramp + hold + rng.uniform(*rest_s)
        i += 1
        if i % len(poses) == 0:
            order = rng.permutation(len(poses))
    return keyframe_curve(keys_t, keys_v, frames, fps)


def _speech(rng, frames, fps, tone: np.ndarray):
    """Viseme keys at phoneme rate (~12/s) grouped into words and phrases, coarticulated."""
    keys_t, keys_v = [0.0], [np.zeros(len(CONTROL_NAMES))]
    emphasis = np.zeros(frames)
    t = rng.uniform(0.1, 0.3)
    tt = np.arange(frames) / fps
    while t < frames / fps:
        for _ in range(rng.integers(1, 6)):  # words in a phrase
            for p in range(rng.integers(2, 7)):  # phonemes in a word, alternating roughly C-V
                names = _VOWELS if p % 2 else _CONSONANTS
                name = names[rng.integers(len(names))]
                keys_t.append(t)
                keys_v.append(VISEMES[name] * rng.uniform(0.7, 1.15))
                t += rng.uniform(0.06, 0.14)
            if rng.random() < 0.3:  # a stressed word lifts the brows
                emphasis = np.maximum(emphasis, rng.uniform(0.2, 0.5) * np.exp(-0.5 * ((tt - t + 0.15) / 0.15) ** 2))
            t += rng.uniform(0.0, 0.08)
        keys_t.append(t + 0.05)
        keys_v.append(VISEMES["MBP"] * rng.uniform(0.0, 0.5))
        t += rng.uniform(0.2, 0.6)  # breath between phrases
        keys_t.append(t)
        keys_v.append(np.zeros(len(CONTROL_NAMES)))
        t += 0.05
    mouth = keyframe_curve(keys_t, keys_v, frames, fps)
    # Coarticulation: neighbouring visemes blend (about 30 ms).
    sigma = 0.03 * fps
    radius = int(np.ceil(3 * sigma))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    kernel /= kernel.sum()
    padded = np.pad(mouth, ((radius, radius), (0, 0)), mode="edge")
    mouth = np.stack([np.convolve(padded[:, c], kernel, mode="valid") for c in range(mouth.shape[1])], axis=1)
    curve = mouth + tone[None, :]
    curve[:, _INDEX["brow_raise_L"]] += emphasis
    curve[:, _INDEX["brow_raise_R"]] += emphasis
    return curve


def _tone_curve(rng, frames, fps, names, segment_s):
    """Slowly changing emotional tone: eased transitions between emotions every few seconds."""
    keys_t, keys_v = [], []
    t = 0.0
    while True:
        emotion = EMOTIONS[names[rng.integers(len(names))]] * rng.uniform(0.5, 1.0)
        keys_t += [t, t + rng.uniform(*segment_s)]
        keys_v += [emotion, emotion]
        t = keys_t[-1] + rng.uniform(0.3, 0.8)
        if keys_t[-2] > frames / fps:
            break
    return keyframe_curve(keys_t, keys_v, frames, fps)


def generate_controls(kind: str, frames: int, fps: float, rng: np.random.Generator) -> np.ndarray:
    """(frames, C) float32 control curves (CONTROL_NAMES order) for one shot of `kind`."""
    if kind not in SHOT_KINDS:
        raise ValueError(f"shot kind must be one of {', '.join(SHOT_KINDS)}, got {kind!r}")
    if frames < 1 or not fps > 0:
        raise ValueError(f"need frames >= 1 and fps > 0, got frames={frames}, fps={fps}")
    c = len(CONTROL_NAMES)
    blink = blink_curve(rng, frames, fps, mean_interval_s={"rom": 5.0, "facs": 5.0}.get(kind, 3.5))
    if kind == "rom":
        curve = _poses_in_turn(rng, ROM_POSES, frames, fps, (0.5, 1.0), (0.5, 1.2), (0.1, 0.5), (0.85, 1.0))
        gaze = np.zeros((frames, 2))
    elif kind == "facs":
        singles = []
        for name in CONTROL_NAMES:
            singles.append(pose(**{name: 1.0}))
            if name in SIGNED_CONTROLS:
                singles.append(pose(**{name: -1.0}))
        curve = _poses_in_turn(rng, singles, frames, fps, (0.4, 0.7), (0.5, 0.9), (0.2, 0.4), (0.7, 1.0))
        gaze = np.zeros((frames, 2))
        # No spontaneous blinks while an eye action is being held.
        eye_busy = np.max(np.abs(curve[:, [_INDEX[n] for n in ("blink_L", "blink_R", "squint")]]), axis=1)
        blink *= eye_busy < 0.05
    elif kind == "pangram":
        tone_name = list(EMOTIONS)[rng.integers(len(EMOTIONS))]
        tone = EMOTIONS[tone_name] * rng.uniform(0.5, 1.0)
        curve = _speech(rng, frames, fps, tone)
        gaze = gaze_curve(rng, frames, fps, 0.15, 0.1)
    else:
        tone = _tone_curve(rng, frames, fps, list(EMOTIONS), (1.0, 4.0))
        talk = _speech(rng, frames, fps, np.zeros(c))
        # Talking in some stretches, listening or reacting in others.
        talking = keyframe_curve(*_on_off_keys(rng, frames, fps, (1.5, 5.0), (0.8, 3.0)), frames, fps)[:, 0]
        curve = tone + talk * talking[:, None]
        gaze = gaze_curve(rng, frames, fps, 0.6, 0.35)
    curve = curve + 0.03 * smooth_noise(rng, frames, fps, 0.6, c)
    curve[:, _INDEX["blink_L"]] = np.maximum(curve[:, _INDEX["blink_L"]], blink * rng.uniform(0.95, 1.0))
    curve[:, _INDEX["blink_R"]] = np.maximum(curve[:, _INDEX["blink_R"]], blink * rng.uniform(0.95, 1.0))
    curve[:, _INDEX["gaze_x"]] += gaze[:, 0]
    curve[:, _INDEX["gaze_y"]] += gaze[:, 1]
    return np.clip(curve, _LOWER, 1.0).astype(np.float32)


def _on_off_keys(rng, frames, fps, on_s, off_s):
    keys_t, keys_v = [0.0], [[float(rng.random() < 0.6)]]
    t = 0.0
    while t < frames / fps:
        state = 1.0 - keys_v[-1][0]
        t += rng.uniform(*(on_s if state == 0.0 else off_s))
        keys_t += [t, t + 0.3]
        keys_v += [keys_v[-1], [state]]
    return keys_t, keys_v


def generate_micro_motion(frames: int, fps: float, rng: np.random.Generator, count: int) -> np.ndarray:
    """(frames, count) activations of the face's small motions beyond the controls (detail.MicroMotion):
    slow tone changes plus quicker twitches, each shape on its own, in cm at the shape's peak."""
    slow = smooth_noise(rng, frames, fps, 1.5, count)
    quick = smooth_noise(rng, frames, fps, 0.25, count)
    return (MICRO_AMPLITUDE_CM * (0.8 * slow + 0.6 * quick)).astype(np.float32)


def _head_jolts(rng, frames: int, fps: float, mean_interval_s: float = 6.0) -> np.ndarray:
    """(frames, 7) quick head moves (a nod, a glance, a shrug) in units of the motion limits: each
    reaches its offset in ~0.12 s and relaxes over ~1 s; fast enough to smear in the exposure."""
    out = np.zeros((frames, 7))
    time_s = np.arange(frames) / fps
    start = rng.exponential(mean_interval_s)
    while start < frames / fps:
        direction = rng.normal(size=6)
        offset = rng.uniform(0.3, 0.6) * direction / np.linalg.norm(direction)
        rise = _ease((time_s - start) / JOLT_RISE_S)
        relax = np.exp(-np.maximum(time_s - start - JOLT_RISE_S, 0.0) / 1.0)
        out[:, :6] += (rise * relax)[:, None] * offset
        start += 0.5 + rng.exponential(mean_interval_s)
    return out


def generate_head_motion(frames: int, fps: float, rng: np.random.Generator, amount: float = 1.0) -> np.ndarray:
    """(frames, 7) smooth small head motion: tx, ty, tz (cm), rx, ry, rz (degrees), zoom (factor).

    Within about +-1 cm, +-3 degrees and +-3% zoom (SPEC: augmentation must cover at least this)."""
    slow = smooth_noise(rng, frames, fps, 1.2, 7)
    sway = smooth_noise(rng, frames, fps, 0.35, 7)
    motion = np.clip(np.tanh(0.45 * (0.85 * slow + 0.5 * sway)) + _head_jolts(rng, frames, fps), -1.0, 1.0) * amount
    limits = np.array([HEAD_TRANSLATION_CM] * 3 + [HEAD_ROTATION_DEG] * 3 + [HEAD_ZOOM])
    out = motion * limits
    out[:, 6] += 1.0
    return out.astype(np.float32)


def generate_light_gain(
    frames: int,
    fps: float,
    rng: np.random.Generator,
    mains_hz: float = MAINS_HZ,
    flicker_depth: float = FLICKER_DEPTH,
    exposure_s: float = EXPOSURE_S,
) -> np.ndarray:
    """(frames,) light gain per frame: LEDs flicker at twice the mains frequency; each exposure averages
    that over exposure_s, and sampling at fps aliases it into a slow beat (100 Hz at 30 fps: 10 Hz).
    Plus a per-shot level (ageing bulbs, +-2%) and a slow drift."""
    flicker_hz = 2.0 * mains_hz * (1.0 + rng.normal(0.0, 2e-4))  # the grid frequency wanders slightly
    phase = rng.uniform(0.0, 2.0 * np.pi)
    t = np.arange(frames) / fps
    attenuation = np.sinc(flicker_hz * exposure_s)  # mean of a cosine over the exposure window
    flicker = flicker_depth * attenuation * np.cos(2.0 * np.pi * flicker_hz * (t + 0.5 * exposure_s) + phase)
    level = 1.0 + rng.uniform(-0.02, 0.02)
    drift = 0.004 * smooth_noise(rng, frames, fps, 4.0)[:, 0]
    return (level * (1.0 + flicker + drift)).astype(np.float32)

"""Tracking noise in the synthetic actor's vertices: size, correlation in time and space, truth kept."""

import numpy as np
import pytest

from trainer.synth.face import FaceModel
from trainer.synth.tracking import tracking_noise


@pytest.fixture(scope="module")
def face():
    return FaceModel(seed=0)


def _noise(face, rms_mm, frames=60, seed=1):
    return tracking_noise(np.random.default_rng(seed), frames, 30.0, face.rest_vertices, face.template.mask, rms_mm)


def test_noise_has_the_asked_size_and_spares_untracked_vertices(face):
    noise = _noise(face, 0.2)
    mask = face.template.mask
    rms_mm = 10.0 * np.sqrt(np.mean(np.sum(noise[:, mask].astype(np.float64) ** 2, axis=2)))
    assert abs(rms_mm - 0.2) < 1e-4
    assert not noise[:, ~mask].any()
    assert not _noise(face, 0.0).any()
    np.testing.assert_array_equal(noise, _noise(face, 0.2))  # deterministic for an rng seed


def test_noise_is_correlated_in_time_and_space_like_a_trackers(face):
    noise = _noise(face, 0.2, frames=120)[:, face.template.mask]
    flat = noise.reshape(len(noise), -1)
    lag1 = np.mean(flat[1:] * flat[:-1]) / np.mean(flat**2)
    lag30 = np.mean(flat[30:] * flat[:-30]) / np.mean(flat**2)
    assert lag1 > 0.6 and abs(lag30) < 0.3  # lasts a few frames, not a second
    rest = face.rest_vertices[face.template.mask]
    near = np.argsort(np.linalg.norm(rest - rest[100], axis=1))[1:6]  # neighbours within a few mm
    far = np.argsort(np.linalg.norm(rest - rest[100], axis=1))[-5:]
    corr_near = np.mean(noise[:, near] * noise[:, 100:101]) / np.mean(noise[:, 100] ** 2)
    corr_far = np.mean(noise[:, far] * noise[:, 100:101]) / np.mean(noise[:, 100] ** 2)
    assert corr_near > 0.4 and abs(corr_far) < 0.2  # patches of skin err together

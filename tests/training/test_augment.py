import numpy as np
import pytest
import torch

from trainer.training.augment import AugmentRanges, augment, sample_rng
from trainer.training.data import predict
from trainer.training.dataset import EpochSampler, FrameSet, TrainFrames
from trainer.training.networks import ConvFaceNet


def _picture():
    y, x = np.mgrid[0:48, 0:64]
    return ((x * 3 + y * 2) % 256).astype(np.uint8)


def test_strength_zero_is_identity_and_draws_are_reproducible():
    image, ranges = _picture(), AugmentRanges()
    assert augment(image, 0.0, ranges, sample_rng(0, 0, 5)) is image
    a = augment(image, 1.0, ranges, sample_rng(0, 3, 5))
    b = augment(image, 1.0, ranges, sample_rng(0, 3, 5))
    c = augment(image, 1.0, ranges, sample_rng(0, 4, 5))
    assert a.dtype == np.uint8 and a.shape == image.shape
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    small = np.abs(augment(image, 0.1, ranges, sample_rng(0, 3, 5)).astype(int) - image).mean()
    large = np.abs(a.astype(int) - image).mean()
    assert 0 < small < large


def test_brightness_only_scales_pixels():
    ranges = AugmentRanges(translate_frac=0, rotate_deg=0, zoom_frac=0, contrast_frac=0, brightness_frac=0.2)
    image = np.full((20, 30), 100, np.uint8)
    values = {int(augment(image, 1.0, ranges, sample_rng(1, 0, i))[0, 0]) for i in range(30)}
    assert min(values) >= 80 and max(values) <= 120 and len(values) > 5


def test_sampler_visits_every_frame_and_ramps_strength():
    sampler = EpochSampler(100, seed=1, aug_rampup_epochs=2)
    first = list(sampler)
    assert sorted(i for i, _, _ in first) == list(range(100))
    strengths = [s for _, _, s in first]
    np.testing.assert_allclose(strengths, np.arange(100) / 200)  # linear from 0 over the first 2 epochs
    sampler.set_epoch(1)
    second = list(sampler)
    assert [i for i, _, _ in second] != [i for i, _, _ in first]
    assert second[0][2] == pytest.approx(0.5)
    sampler.set_epoch(2)
    assert all(s == 1.0 for _, _, s in sampler)
    sampler.set_epoch(1)
    assert list(sampler) == second  # same order after a resume


def test_dataset_applies_the_strength_it_is_given():
    images = np.stack([_picture()] * 4)
    frames = TrainFrames(images, AugmentRanges(), seed=0)
    clean, index = frames[(2, 0, 0.0)]
    assert index == 2 and clean.dtype == torch.uint8 and clean.shape == (1, 48, 64)
    np.testing.assert_array_equal(clean[0].numpy(), images[2])
    assert not np.array_equal(frames[(2, 0, 1.0)][0][0].numpy(), images[2])


def test_validation_prediction_is_never_augmented():
    torch.manual_seed(0)
    net = ConvFaceNet(20, (48, 64), width=0.1)
    val = FrameSet(np.stack([_picture(), 255 - _picture()]), np.zeros((2, 20, 3), np.float32), ["v"], [0])
    net.train()  # predict must switch dropout off itself
    v1, c1 = predict(net, val.images, torch.device("cpu"))
    v2, c2 = predict(net, val.images, torch.device("cpu"))
    np.testing.assert_array_equal(c1, c2)
    with torch.no_grad():
        direct = net.eval()(torch.from_numpy(val.images[:, None]))[1].numpy()
    np.testing.assert_allclose(c1, direct, atol=1e-6)


def test_spawned_workers_reopen_the_cache_instead_of_copying_it(tmp_path):
    import pickle

    path = tmp_path / "frames.npy"
    np.save(path, np.random.default_rng(0).integers(0, 256, (50, 48, 64), dtype=np.uint8))
    cache = np.load(path, mmap_mode="r")
    frames = TrainFrames(cache, AugmentRanges(), seed=0)
    blob = pickle.dumps(frames)
    assert len(blob) < 2000  # the path, not 150 KB of pixels
    copy = pickle.loads(blob)
    assert isinstance(copy.images, np.memmap)
    np.testing.assert_array_equal(copy[(7, 0, 0.0)][0][0].numpy(), cache[7])

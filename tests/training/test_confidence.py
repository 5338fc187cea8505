import numpy as np
import pytest

from trainer.training.confidence import calibrate_threshold, coefficient_stats, mahalanobis


def test_mahalanobis_of_a_known_gaussian():
    rng = np.random.default_rng(0)
    scales = np.linspace(0.5, 5, 160)
    train = rng.standard_normal((20000, 160)) * scales + 3.0
    mean, cov = coefficient_stats(train)
    np.testing.assert_allclose(mean, 3.0, atol=0.15)
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), scales, rtol=0.15)  # shrinkage lifts the smallest
    val = rng.standard_normal((5000, 160)) * scales + 3.0
    d = mahalanobis(val, mean, cov)
    assert np.median(d) == pytest.approx(np.sqrt(160), rel=0.05)  # chi distribution with 160 dof
    threshold = calibrate_threshold(val, mean, cov)
    assert np.mean(d > threshold) == pytest.approx(0.01, abs=0.003)
    far = mahalanobis(np.full((1, 160), 3.0) + 10 * scales, mean, cov)
    assert far[0] > 5 * threshold


def test_few_frames_still_give_an_invertible_covariance():
    coeffs = np.random.default_rng(1).standard_normal((50, 160))
    _, cov = coefficient_stats(coeffs)
    assert np.all(np.linalg.eigvalsh(cov.astype(np.float64)) > 0)
    with pytest.raises(ValueError, match="T >= 2"):
        coefficient_stats(coeffs[:1])

"""Post-hoc covariance calibration (dbicp_ros.covariance.calibration): the fit recovers a
known block scaling, with and without a mean, and refuses bad input."""
from __future__ import annotations

import numpy as np
import pytest

from dbicp_ros.covariance.calibration import OffsetExceedsErrors, apply_std_scale, fit_block_std_scale
from dbicp_ros.evaluation.metrics import evaluate


def random_covariances(rng, count: int) -> np.ndarray:
    """SPD 6x6 covariances with translation ~cm and rotation ~mrad scales and correlations."""
    factors = rng.normal(size=(count, 6, 6)) * np.array([0.02] * 3 + [0.002] * 3)[:, None]
    return factors @ np.swapaxes(factors, 1, 2) + np.diag([1e-5] * 3 + [1e-7] * 3)


def draw(rng, cov: np.ndarray) -> np.ndarray:
    return np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(len(cov), 6)))


@pytest.mark.parametrize("with_mean", [False, True])
def test_fit_recovers_a_known_block_scaling(with_mean):
    rng = np.random.default_rng(3)
    true_cov = random_covariances(rng, 20000)
    mean = rng.normal(scale=0.01, size=(len(true_cov), 6)) if with_mean else None
    xi = draw(rng, true_cov) + (0.0 if mean is None else mean)
    true_scale = np.array([1.6] * 3 + [0.7] * 3)   # the predicted covariance is off by these
    predicted = apply_std_scale(true_cov, 1.0 / true_scale)
    fitted = fit_block_std_scale(xi, predicted, mean)
    np.testing.assert_allclose(fitted, true_scale, rtol=0.02)
    before = evaluate(xi, predicted, mean=mean)
    after = evaluate(xi, apply_std_scale(predicted, fitted), mean=mean)
    assert before["dm_t"] > 1.5 and before["dm_r"] < 0.75
    assert abs(after["dm_t"] - 1.0) < 0.02 and abs(after["dm_r"] - 1.0) < 0.02
    assert abs(after["coverage95_full"] - 0.95) < 0.01
    assert after["nll"] < before["nll"]
    # At the likelihood optimum the two stationarity conditions add up to mean D^2 = 6.
    assert after["dm_full"] == pytest.approx(1.0, abs=1e-4)


def test_the_fit_with_an_offset_calibrates_the_sum():
    """A fixed part added after the scaling (the failure model's growth): the factors make
    D cov D + offset calibrated, not D cov D alone."""
    rng = np.random.default_rng(5)
    true_cov = random_covariances(rng, 20000)
    offset = 0.5 * random_covariances(rng, 20000)
    xi = draw(rng, true_cov + offset)
    true_scale = np.array([1.5] * 3 + [0.8] * 3)
    predicted = apply_std_scale(true_cov, 1.0 / true_scale)
    fitted = fit_block_std_scale(xi, predicted, offset=offset)
    np.testing.assert_allclose(fitted, true_scale, rtol=0.03)
    after = evaluate(xi, apply_std_scale(predicted, fitted) + offset)
    assert abs(after["dm_t"] - 1.0) < 0.03 and abs(after["dm_r"] - 1.0) < 0.03
    without = fit_block_std_scale(xi, predicted)  # ignoring the offset over-states the factors
    assert np.all(without > fitted)
    with pytest.raises(ValueError, match="offset"):
        fit_block_std_scale(xi, predicted, offset=offset[:10])
    with pytest.raises(OffsetExceedsErrors, match="translation errors"):  # the offset alone is 100 x the errors
        fit_block_std_scale(xi, predicted, offset=100.0 * (true_cov + offset))


def test_a_calibrated_covariance_is_left_alone():
    rng = np.random.default_rng(4)
    cov = random_covariances(rng, 20000)
    np.testing.assert_allclose(fit_block_std_scale(draw(rng, cov), cov), np.ones(6), rtol=0.02)


def test_apply_std_scale_is_d_cov_d():
    rng = np.random.default_rng(5)
    cov = random_covariances(rng, 3)
    scale = np.array([2.0, 2.0, 2.0, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(apply_std_scale(cov, scale), np.diag(scale) @ cov @ np.diag(scale))
    with pytest.raises(ValueError, match="6 positive"):
        apply_std_scale(cov, [1.0] * 5)
    with pytest.raises(ValueError, match="6 positive"):
        apply_std_scale(cov, [1.0] * 5 + [-1.0])


def test_bad_input_is_refused():
    rng = np.random.default_rng(6)
    cov = random_covariances(rng, 10)
    xi = draw(rng, cov)
    with pytest.raises(ValueError, match="shape"):
        fit_block_std_scale(xi[:, :5], cov)
    with pytest.raises(ValueError, match="shape"):
        fit_block_std_scale(xi, cov[:5])
    bad = xi.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        fit_block_std_scale(bad, cov)
    with pytest.raises(ValueError, match="singular"):
        fit_block_std_scale(xi, np.zeros_like(cov))
    with pytest.raises(ValueError, match="outside"):
        fit_block_std_scale(xi * 1e4, cov)  # errors 10^4 x the covariance: not a calibration

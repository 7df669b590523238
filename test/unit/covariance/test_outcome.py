"""The covariance that knows how ICP ended (covariance.outcome): the failure model's
probability, its fit, the prior's spread and the mixture covariance."""
from __future__ import annotations

import numpy as np
import pytest

from dbicp_ros import se3
from dbicp_ros.covariance.outcome import (OutcomeFeatures, OutcomeSettings, PriorSpread, failure_covariance,
                                          failure_probability, fit_failure_model, fit_spread_factors,
                                          spread_failure_covariance, with_failure)
from dbicp_ros.errors import ConfigError


def test_the_probability_rises_as_the_registration_fits_worse_than_the_recent_ones():
    settings = OutcomeSettings()
    typical = failure_probability(OutcomeFeatures(1.0, 1.0, 0.0), settings)
    worse = failure_probability(OutcomeFeatures(0.7, 1.6, 0.0), settings)
    moved = failure_probability(OutcomeFeatures(0.7, 1.6, 1.0), settings)
    assert 0.0 < typical < worse < moved < 1.0 and typical < 0.05


def test_the_fit_recovers_a_known_logistic_model():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(4000, 3)) * [0.3, 0.3, 0.5]
    bias, weights = -2.0, np.array([-6.0, 4.0, 2.0])
    y = rng.random(4000) < 1.0 / (1.0 + np.exp(-(bias + X @ weights)))
    fitted_bias, fitted_weights = fit_failure_model(X, y, l2=1e-6)
    assert fitted_bias == pytest.approx(bias, abs=0.25)
    np.testing.assert_allclose(fitted_weights, weights, atol=0.8)
    with pytest.raises(ValueError, match="both classes"):
        fit_failure_model(X, np.zeros(4000, bool))


def test_the_prior_spread_and_the_failure_covariance():
    spread = PriorSpread(3)
    assert len(spread) == 0 and np.array_equal(spread.variances(), np.zeros(6))
    T_prior = np.eye(4)
    for offset in (0.1, -0.1, 0.1, -0.1):  # the last three are kept
        spread.add(T_prior, se3.exp(np.array([offset, 0, 0, 0.01, 0, 0])))
    assert len(spread) == 3 and spread.variances()[0] == pytest.approx(0.01)
    assert spread.variances()[3] == pytest.approx(1e-4, rel=1e-3)
    settings = OutcomeSettings(prior_spread_factor=(2.0, 0.5))
    cov = failure_covariance(spread.variances(), settings)
    floor = np.square(settings.failure_floor_std)
    assert cov[0, 0] == pytest.approx(4 * 0.01 + floor[0]) and cov[1, 1] == pytest.approx(floor[1])
    assert cov[3, 3] == pytest.approx(0.25 * 1e-4 + floor[3], rel=1e-3)
    assert np.count_nonzero(cov - np.diag(np.diag(cov))) == 0


def test_the_spread_factors_fit_recovers_known_factors():
    rng = np.random.default_rng(4)
    floor = np.array([0.1, 0.1, 0.05, 0.01, 0.01, 0.02])
    spreads = rng.uniform(0.5, 2.0, (3000, 6)) * np.array([0.01] * 3 + [1e-4] * 3)
    truth = spread_failure_covariance(spreads, (4.0, 0.7), floor)
    assert truth.shape == (3000, 6, 6)
    xi = rng.normal(size=(3000, 6)) * np.sqrt(np.diagonal(truth, axis1=1, axis2=2))
    k_t, k_r = fit_spread_factors(xi, spreads, floor)
    assert k_t == pytest.approx(4.0, rel=0.05) and k_r == pytest.approx(0.7, rel=0.1)
    with pytest.raises(ValueError, match="N >= 2"):
        fit_spread_factors(xi[:1], spreads[:1], floor)
    with pytest.raises(ValueError, match="finite"):
        fit_spread_factors(np.full((3, 6), np.nan), spreads[:3], floor)


def test_the_mixture_grows_the_covariance_and_never_shrinks_it():
    cov = np.diag([1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6])
    failure = np.diag([0.04, 0.04, 0.01, 1e-3, 1e-3, 4e-3])
    assert np.array_equal(with_failure(cov, 0.0, failure), cov)
    half = with_failure(cov, 0.5, failure)
    np.testing.assert_allclose(half, cov + 0.5 * failure)
    assert np.all(np.linalg.eigvalsh(half - cov) >= -1e-15)
    np.linalg.cholesky(with_failure(cov, 1.0, failure))


def test_settings_validate():
    with pytest.raises(ConfigError, match="outcome.prior_spread_factor"):
        OutcomeSettings(prior_spread_factor=(2.0,))
    with pytest.raises(ConfigError, match="outcome.weights"):
        OutcomeSettings(weights=(1.0, 2.0))
    with pytest.raises(ConfigError, match="outcome.failure_floor_std"):
        OutcomeSettings(failure_floor_std=(-0.1, 0.1, 0.1, 0.01, 0.01, 0.01))

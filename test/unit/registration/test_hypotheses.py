"""A second hypothesis when a registration ends badly (registration.hypotheses): ICP from
the identity and coarse-to-fine rescue a pair whose prior is far off, the yaw sweep a pair
that turned beyond their reach, a good pair against a known history is not tried again, and
the settings validate."""
from __future__ import annotations

import numpy as np
import pytest

from dbicp_ros import se3
from dbicp_ros.errors import ConfigError
from dbicp_ros.registration import ICPConfig, prepare_scan
from dbicp_ros.registration.hypotheses import (IDENTITY, PRIOR, YAW_SWEEP, HypothesisSettings, RegistrationHistory,
                                               ranking_score, register_with_hypotheses, yaw_sweep_starts,
                                               yaw_turn_bound)
from structured_scene import pose, scan_pair, structured_scene

CONFIG = ICPConfig(num_samples=1024)


@pytest.fixture(scope="module")
def pair():
    """A 1.2 m forward, 5 deg yaw motion of the structured scene; the scans prepared."""
    points_i, points_j, T = scan_pair(structured_scene(), pose(0, 0, 1.5), pose(1.2, 0.1, 1.5, yaw=0.09),
                                      num_points=20000, noise_std=0.01, seed=4)
    reference = prepare_scan(points_i, CONFIG, 1)
    reading = prepare_scan(points_j, CONFIG, 2)
    return reading, reference, T


def error_m(T_hat, T) -> float:
    return float(np.linalg.norm(se3.xi_error(T_hat, T)[:3]))


def test_a_far_prior_is_rescued_by_another_hypothesis(pair):
    reading, reference, T = pair
    wrong_prior = T @ pose(-3.0, 2.5, 0.0, yaw=0.5)  # metres and half a radian off
    history = RegistrationHistory(20)
    no_sweep = HypothesisSettings(yaw_steps=0)
    outcome = register_with_hypotheses(reading, reference, wrong_prior, CONFIG, no_sweep, history)
    assert outcome.suspect and outcome.tried == 4 and outcome.chosen != PRIOR
    assert error_m(outcome.result.T_hat, T) < 0.05
    assert outcome.disagreement_m > 1.0  # the kept result moved far from the first run's
    np.testing.assert_allclose(outcome.result.T_init, np.eye(4) if "identity" in outcome.chosen else wrong_prior)
    # Off: the first run is kept, however bad.
    off = register_with_hypotheses(reading, reference, wrong_prior, CONFIG, HypothesisSettings(enabled=False),
                                   history)
    assert off.chosen == PRIOR and off.tried == 1 and error_m(off.result.T_hat, T) > 0.5


def test_a_good_registration_against_a_known_history_is_not_tried_again(pair):
    reading, reference, T = pair
    settings = HypothesisSettings()
    first = register_with_hypotheses(reading, reference, T, CONFIG, settings, RegistrationHistory(20))
    assert first.suspect and first.chosen == PRIOR  # no history yet: tried, but the prior's wins
    history = RegistrationHistory(20)
    for _ in range(settings.min_history):
        history.add(first.result)
    again = register_with_hypotheses(reading, reference, T, CONFIG, settings, history)
    assert not again.suspect and again.tried == 1 and again.chosen == PRIOR
    assert again.fitness_ratio == pytest.approx(1.0) and again.rmse_ratio == pytest.approx(1.0)
    # A hypothesis the caller's divergence check refuses loses to one it accepts.
    refused = register_with_hypotheses(reading, reference, T, CONFIG, settings, history,
                                       acceptable=lambda result: not np.allclose(result.T_init, T))
    assert refused.chosen == IDENTITY or "coarse" in refused.chosen


def test_a_turn_beyond_the_other_hypotheses_is_found_by_the_yaw_sweep():
    # The sensor turned 1 rad (57 deg) between the scans and the prior says it did not:
    # ICP from the prior and from the identity, plain or coarse-to-fine, ends far off.
    points_i, points_j, T = scan_pair(structured_scene(), pose(0, 0, 1.5), pose(0.4, 0.1, 1.5, yaw=1.0),
                                      num_points=20000, noise_std=0.01, seed=4)
    reference, reading = prepare_scan(points_i, CONFIG, 1), prepare_scan(points_j, CONFIG, 2)
    prior = T @ pose(yaw=-1.05)
    without = register_with_hypotheses(reading, reference, prior, CONFIG, HypothesisSettings(yaw_steps=0),
                                       RegistrationHistory(20))
    assert without.tried == 4 and error_m(without.result.T_hat, T) > 0.3
    settings = HypothesisSettings(yaw_steps=2, yaw_step_deg=30.0)
    swept = register_with_hypotheses(reading, reference, prior, CONFIG, settings, RegistrationHistory(20))
    assert swept.chosen == YAW_SWEEP and swept.tried == 4 + 2 * settings.yaw_steps
    error = se3.xi_error(swept.result.T_hat, T)
    assert np.linalg.norm(error[:3]) < 0.05 and np.linalg.norm(error[3:]) < np.radians(0.5)


def test_yaw_sweep_starts_turn_the_reading_about_the_vertical():
    T_prior = pose(1.0, -2.0, 0.3, yaw=0.2)
    up = np.array([0.3, -0.2, 0.9])  # a tilted sensor: base_link's z axis in its frame
    settings = HypothesisSettings(yaw_steps=3, yaw_step_deg=10.0)
    starts = yaw_sweep_starts(T_prior, up, settings)
    assert len(starts) == 6
    for start, turn in zip(starts, (10, -10, 20, -20, 30, -30)):  # nearest first
        np.testing.assert_allclose(start[:3, 3], T_prior[:3, 3])  # the reading turns about its own origin
        relative = se3.log(se3.inverse(T_prior) @ start)
        np.testing.assert_allclose(relative[:3], 0.0, atol=1e-12)
        np.testing.assert_allclose(relative[3:], np.radians(turn) * up / np.linalg.norm(up), atol=1e-12)
    assert yaw_sweep_starts(T_prior, up, HypothesisSettings(yaw_steps=0)) == []  # off
    assert len(yaw_sweep_starts(T_prior, up, HypothesisSettings())) == 4  # the default: +-15 and +-30 deg
    # Turns beyond the bound are not tried.
    assert len(yaw_sweep_starts(T_prior, up, settings, max_turn_rad=np.radians(25.0))) == 4


def test_the_yaw_turn_bound_follows_the_prior_spread():
    settings = HypothesisSettings(yaw_steps=2, yaw_spread_factor=3.0)
    rotation_variances = np.array([0.01, 0.02, 0.06])  # rad^2
    assert yaw_turn_bound(rotation_variances, 2, settings) == pytest.approx(3.0 * np.sqrt(0.09))
    assert yaw_turn_bound(rotation_variances, 2, settings, max_turn_rad=0.5) == 0.5  # the angular speed limit
    assert yaw_turn_bound(rotation_variances, 1, settings) == np.inf  # one error is no spread
    assert yaw_turn_bound(rotation_variances, 1, settings, max_turn_rad=0.5) == 0.5


def test_the_yaw_sweep_does_not_run_when_a_hypothesis_is_good(pair):
    reading, reference, T = pair
    settings = HypothesisSettings(yaw_steps=2)
    # The identity rescues a far prior: the sweep is not needed once the rescued result fits
    # as well as the recent registrations.
    good = register_with_hypotheses(reading, reference, T, CONFIG, settings, RegistrationHistory(20)).result
    history = RegistrationHistory(20)
    for _ in range(settings.min_history):
        history.add(good)
    wrong_prior = T @ pose(-3.0, 2.5, 0.0, yaw=0.5)
    rescued = register_with_hypotheses(reading, reference, wrong_prior, CONFIG, settings, history)
    assert rescued.suspect and rescued.chosen != YAW_SWEEP and rescued.tried == 4
    assert error_m(rescued.result.T_hat, T) < 0.05


def test_ranking_prefers_fit_and_penalises_rmse(pair):
    reading, reference, T = pair
    good = register_with_hypotheses(reading, reference, T, CONFIG, HypothesisSettings(),
                                    RegistrationHistory(5)).result
    assert ranking_score(good, 2.0) == pytest.approx(good.fitness - 2.0 * good.inlier_rmse)


def test_settings_validate():
    for name, bad in (("history", 1), ("suspect_rmse_ratio", 0.5), ("coarse_factor", 0.5), ("rmse_weight", -1.0),
                      ("yaw_steps", -1), ("yaw_step_deg", 0.0),
                      ("yaw_spread_factor", -1.0)):
        with pytest.raises(ConfigError, match=f"hypotheses.{name}"):
            HypothesisSettings(**{name: bad})

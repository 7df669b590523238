"""A second hypothesis when a registration ends badly (registration.hypotheses): ICP from
the identity and coarse-to-fine rescue a pair whose prior is far off, a good pair against a
known history is not tried again, and the settings validate."""
from __future__ import annotations

import numpy as np
import pytest

from dbicp_ros import se3
from dbicp_ros.errors import ConfigError
from dbicp_ros.registration import ICPConfig, prepare_scan
from dbicp_ros.registration.hypotheses import (IDENTITY, PRIOR, HypothesisSettings, RegistrationHistory,
                                               ranking_score, register_with_hypotheses)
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
    outcome = register_with_hypotheses(reading, reference, wrong_prior, CONFIG, HypothesisSettings(), history)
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


def test_ranking_prefers_fit_and_penalises_rmse(pair):
    reading, reference, T = pair
    good = register_with_hypotheses(reading, reference, T, CONFIG, HypothesisSettings(),
                                    RegistrationHistory(5)).result
    assert ranking_score(good, 2.0) == pytest.approx(good.fitness - 2.0 * good.inlier_rmse)


def test_settings_validate():
    for name, bad in (("history", 1), ("suspect_rmse_ratio", 0.5), ("coarse_factor", 0.5), ("rmse_weight", -1.0)):
        with pytest.raises(ConfigError, match=f"hypotheses.{name}"):
            HypothesisSettings(**{name: bad})

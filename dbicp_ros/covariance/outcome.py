"""A covariance that knows how ICP ended: the probability that a registration failed, from
ICP's own statistics, and the covariance that carries it.

`failure_probability(features, settings)` is a logistic model of `OutcomeFeatures` (the
fitness and inlier RMSE against the recent registrations', and how far the kept hypothesis
moved from the first), fitted on simulated chain drives (`fit_failure_model`). A failed
registration's error is of the size of the prior's: `PriorSpread` keeps the covariance of
the recent innovations log(T_prior^-1 T_hat)^vee. The published covariance is the mixture's
moment, `cov + p * cov_failure` with `cov_failure = prior_spread_factor^2 * spread +
diag(failure_floor_std^2)` ([rho; phi], m and rad, right perturbation, reading frame).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from dbicp_ros import se3
from dbicp_ros.parameters import check_fields, parameter

FEATURE_NAMES = ("log_fitness_ratio", "log_rmse_ratio", "disagreement")


@dataclass(frozen=True)
class OutcomeSettings:
    """The failure model and the failure covariance: the `outcome` section of the
    configuration (ROS parameters `outcome.<field>`). The weights are the logistic model's,
    fitted in simulation (`dbicp fit-outcome`); see docs/node.md."""

    PARAMETER_PREFIX: ClassVar[str] = "outcome."

    enabled: bool = parameter(
        True, "", "Grow each published covariance with the probability that its registration "
        "failed, judged from ICP's statistics.")
    bias: float = parameter(
        -4.2287, "", "Logistic failure model: the log-odds of a registration as good as the recent ones.")
    weights: tuple[float, ...] = parameter(
        (-23.7759, -1.4025, 0.3836), "", "Logistic failure model: the weights of log(fitness / recent median), "
        "log(inlier RMSE / recent median) and the kept hypothesis' distance from the first run's "
        "result (translation over icp.max_correspondence_distance).", length=3)
    prior_spread_factor: float = parameter(
        2.0, "", "A failed registration's error is taken as this many times the spread of the "
        "constant-velocity prior's recent errors.", minimum=0.0)
    failure_floor_std: tuple[float, ...] = parameter(
        (0.1, 0.1, 0.05, 0.01, 0.01, 0.02), "m, m, m, rad, rad, rad", "Smallest standard "
        "deviations of a failed registration's error, [rho; phi].", length=6, minimum=0.0)
    spread_history: int = parameter(
        20, "pairs", "Recent accepted registrations whose prior errors make the prior's spread.",
        minimum=2)

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class OutcomeFeatures:
    """What the failure model reads of one registration: its fitness and inlier RMSE over
    the recent registrations' medians (ratios, 1 for a typical one), and the translation
    (m) between the kept hypothesis and the first run's result over
    icp.max_correspondence_distance (0 when only one ran)."""

    fitness_ratio: float
    rmse_ratio: float
    disagreement: float

    def vector(self) -> np.ndarray:
        return np.array([np.log(max(self.fitness_ratio, 1e-6)), np.log(max(self.rmse_ratio, 1e-6)),
                         self.disagreement])


def failure_probability(features: OutcomeFeatures, settings: OutcomeSettings) -> float:
    """P(the registration failed) under the logistic model of `settings`."""
    z = settings.bias + float(np.dot(settings.weights, features.vector()))
    return float(1.0 / (1.0 + np.exp(-np.clip(z, -50.0, 50.0))))


class PriorSpread:
    """The covariance (6, 6) of the constant-velocity prior's recent errors: the innovations
    log(T_prior^-1 T_hat)^vee ([rho; phi], m and rad) of the last accepted registrations."""

    def __init__(self, size: int):
        self._innovations: deque[np.ndarray] = deque(maxlen=int(size))

    def __len__(self) -> int:
        return len(self._innovations)

    def add(self, T_prior: np.ndarray, T_hat: np.ndarray) -> None:
        self._innovations.append(se3.log(se3.inverse(np.asarray(T_prior, float)) @ np.asarray(T_hat, float)))

    def covariance(self) -> np.ndarray:
        """The second moment about zero of the innovations (zeros while there are none)."""
        if not self._innovations:
            return np.zeros((6, 6))
        values = np.stack(self._innovations)
        return values.T @ values / len(values)


def failure_covariance(spread: PriorSpread, settings: OutcomeSettings) -> np.ndarray:
    """The covariance (6, 6) of a failed registration's error: the prior's spread grown by
    prior_spread_factor, plus the floor."""
    floor = np.asarray(settings.failure_floor_std, dtype=float)
    return settings.prior_spread_factor ** 2 * spread.covariance() + np.diag(floor ** 2)


def with_failure(cov: np.ndarray, probability: float, cov_failure: np.ndarray) -> np.ndarray:
    """The covariance about T_hat of a registration that failed with `probability`: a good
    one's error ~ N(0, cov) and a failed one's ~ N(0, cov_failure) mix to the second moment
    (1 - p) cov + p cov_failure; `cov + p cov_failure` is used, which is never smaller
    than cov (a failure never makes the estimate more certain)."""
    cov = np.asarray(cov, dtype=float)
    if probability <= 0.0:
        return cov
    return se3.nearest_psd(cov + float(probability) * np.asarray(cov_failure, dtype=float))


def fit_failure_model(features: np.ndarray, failed: np.ndarray, l2: float = 1e-2,
                      iterations: int = 50) -> tuple[float, np.ndarray]:
    """(bias, weights) of the logistic regression of `failed` (N,) on `features` (N, 3),
    fitted by Newton's method with an L2 penalty `l2` on the weights. ValueError without both
    classes."""
    X = np.asarray(features, dtype=float)
    y = np.asarray(failed, dtype=float)
    if X.ndim != 2 or len(X) != len(y) or not (0 < y.sum() < len(y)):
        raise ValueError("fit_failure_model needs features (N, k) and labels with both classes")
    A = np.column_stack([np.ones(len(X)), X])
    beta = np.zeros(A.shape[1])
    penalty = np.diag([0.0] + [l2] * X.shape[1])
    for _ in range(int(iterations)):
        p = 1.0 / (1.0 + np.exp(-np.clip(A @ beta, -50.0, 50.0)))
        gradient = A.T @ (p - y) + penalty @ beta
        hessian = (A * (p * (1.0 - p))[:, None]).T @ A + penalty
        step = np.linalg.solve(hessian + 1e-9 * np.eye(len(beta)), gradient)
        beta -= step
        if np.max(np.abs(step)) < 1e-8:
            break
    return float(beta[0]), beta[1:]

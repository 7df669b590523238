"""A covariance that knows how ICP ended: the probability that a registration failed, from
ICP's own statistics, and the covariance that carries it.

`failure_probability(features, settings)` is a logistic model of `OutcomeFeatures` (the
fitness and inlier RMSE against the recent registrations', and how far the kept hypothesis
moved from the first), fitted on simulated chain drives (`fit_failure_model`). A failed
registration's error is of the size of the prior's: `PriorSpread` keeps the variances of
the recent innovations log(T_prior^-1 T_hat)^vee. The published covariance is the mixture's
moment `cov + p * diag(k^2 spread + failure_floor_std^2)`, k the `prior_spread_factor` of
translation and of rotation, fitted on simulated failures (`fit_spread_factors`). [rho; phi],
m and rad, right perturbation, reading frame.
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
    prior_spread_factor: tuple[float, ...] = parameter(
        (1.4786, 0.8366), "", "A failed registration's error is taken as these many times the spread of "
        "the constant-velocity prior's recent errors: [translation, rotation] (fitted in simulation, "
        "dbicp fit-outcome).", length=2, minimum=0.0)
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
    """The spread of the constant-velocity prior's recent errors: the innovations
    log(T_prior^-1 T_hat)^vee ([rho; phi], m and rad) of the last accepted registrations."""

    def __init__(self, size: int):
        self._innovations: deque[np.ndarray] = deque(maxlen=int(size))

    def __len__(self) -> int:
        return len(self._innovations)

    def add(self, T_prior: np.ndarray, T_hat: np.ndarray) -> None:
        self._innovations.append(se3.log(se3.inverse(np.asarray(T_prior, float)) @ np.asarray(T_hat, float)))

    def variances(self) -> np.ndarray:
        """(6,) the second moment about zero of each innovation component, m^2 and rad^2
        (zeros while there are none). Only the diagonal: twenty innovations do not pin a
        6 x 6 covariance, and its cross terms made the fitted factors unstable."""
        if not self._innovations:
            return np.zeros(6)
        return np.mean(np.square(np.stack(self._innovations)), axis=0)


def failure_covariance(spread_variances: np.ndarray, settings: OutcomeSettings) -> np.ndarray:
    """The covariance (6, 6) of a failed registration's error: the prior's spread (its
    variances (6,), PriorSpread.variances) grown by prior_spread_factor (translation by k_t,
    rotation by k_r), plus the floor."""
    return spread_failure_covariance(spread_variances, settings.prior_spread_factor, settings.failure_floor_std)


def spread_failure_covariance(spread_variances: np.ndarray, factors, floor_std) -> np.ndarray:
    """diag(k^2 spread_variances + floor_std^2) (..., 6, 6), k = (k_t, k_t, k_t, k_r, k_r, k_r)
    for factors (k_t, k_r); spread_variances (..., 6) in m^2 and rad^2."""
    k_t, k_r = (float(v) for v in factors)
    k = np.array([k_t] * 3 + [k_r] * 3)
    variances = np.asarray(spread_variances, dtype=float) * k ** 2 + np.asarray(floor_std, dtype=float) ** 2
    return variances[..., :, None] * np.eye(6)


def fit_spread_factors(xi: np.ndarray, spread_variances: np.ndarray, floor_std) -> tuple[float, float]:
    """(k_t, k_r) that maximise the Gaussian likelihood of the failed registrations' errors
    `xi` (N, 6) under `spread_failure_covariance(spread_variances, (k_t, k_r), floor_std)`,
    with the prior's spread `spread_variances` (N, 6) at those registrations; the blocks are
    independent, so each factor is a one-dimensional fit. ValueError with fewer than two pairs
    or non-finite input."""
    from scipy.optimize import minimize_scalar  # only when fitting: the node applies factors, never fits
    xi = np.asarray(xi, dtype=float)
    spread_variances = np.asarray(spread_variances, dtype=float)
    if xi.ndim != 2 or xi.shape[1] != 6 or len(xi) < 2 or spread_variances.shape != xi.shape:
        raise ValueError("fit_spread_factors needs xi (N, 6) and spread variances (N, 6) of N >= 2 failed pairs")
    if not (np.all(np.isfinite(xi)) and np.all(np.isfinite(spread_variances))):
        raise ValueError("fit_spread_factors needs finite errors and spreads")
    floor = np.asarray(floor_std, dtype=float) ** 2

    def nll(log_k: float, e2: np.ndarray, v: np.ndarray, f: np.ndarray) -> float:
        variance = np.exp(2.0 * log_k) * v + f
        return float(0.5 * np.sum(e2 / variance + np.log(variance)))

    factors = []
    for block in (slice(0, 3), slice(3, 6)):
        fit = minimize_scalar(nll, bounds=(np.log(1e-3), np.log(1e3)), method="bounded", options={"xatol": 1e-8},
                              args=(np.square(xi[:, block]), spread_variances[:, block], floor[block]))
        factors.append(float(np.exp(fit.x)))
    return factors[0], factors[1]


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

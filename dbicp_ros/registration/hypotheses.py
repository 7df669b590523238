"""A second hypothesis when a registration ends badly: ICP again from other initial guesses
(the identity, and coarse-to-fine with a wider correspondence distance), the best kept.

A registration is suspect when its fitness falls below, or its inlier RMSE rises above, the
recent accepted registrations' medians by the configured ratios (`RegistrationHistory`),
when it failed or diverged, or while too few registrations are known to judge. Only then
are the other hypotheses run; the one with the highest `fitness - rmse_weight * inlier_rmse`
wins (fitness alone prefers a wrong alignment that matches more far points; RMSE alone
prefers a wrong alignment that matches few). Units: metres; fitness is a fraction.
"""
from __future__ import annotations

import dataclasses
from collections import deque
from dataclasses import dataclass
from typing import Callable, ClassVar

import numpy as np

from dbicp_ros import se3
from dbicp_ros.errors import RegistrationFailed
from dbicp_ros.parameters import check_fields, parameter
from dbicp_ros.registration.config import ICPConfig
from dbicp_ros.registration.icp import PreparedScan, RegistrationResult, SampledScan, register

PRIOR = "prior"            # from the odometry's constant-velocity guess (the first attempt)
IDENTITY = "identity"      # from no motion
PRIOR_COARSE = "prior_coarse"        # coarse-to-fine from the prior
IDENTITY_COARSE = "identity_coarse"  # coarse-to-fine from no motion
HYPOTHESES = (PRIOR, IDENTITY, PRIOR_COARSE, IDENTITY_COARSE)
# Another hypothesis replaces an acceptable first registration only when its ranking score
# is higher by this much: alternatives that converge to the same alignment keep the prior's.
MIN_IMPROVEMENT = 0.01


@dataclass(frozen=True)
class HypothesisSettings:
    """When and how other initial guesses are tried: the `hypotheses` section of the
    configuration (ROS parameters `hypotheses.<field>`; each field's metadata gives its unit,
    meaning and bounds). Invalid values raise ConfigError naming the parameter."""

    PARAMETER_PREFIX: ClassVar[str] = "hypotheses."

    enabled: bool = parameter(
        True, "", "Register a suspect pair again from the identity and coarse-to-fine (a wider "
        "correspondence distance first), and keep the best of the hypotheses.")
    history: int = parameter(
        20, "pairs", "Recent accepted registrations whose median fitness and inlier RMSE a new "
        "one is judged against.", minimum=3)
    min_history: int = parameter(
        5, "pairs", "Until this many are known, every registration counts as suspect.", minimum=0)
    suspect_fitness_ratio: float = parameter(
        0.92, "", "A registration whose fitness is below this times the recent median is suspect.",
        minimum=0.0)
    suspect_rmse_ratio: float = parameter(
        1.3, "", "A registration whose inlier RMSE is above this times the recent median is "
        "suspect.", minimum=1.0)
    coarse_factor: float = parameter(
        3.0, "", "The coarse pass of a coarse-to-fine hypothesis matches within this times "
        "icp.max_correspondence_distance, then ICP refines at the normal distance.", minimum=1.0)
    rmse_weight: float = parameter(
        2.0, "1/m", "Hypotheses are ranked by fitness - rmse_weight * inlier RMSE.", minimum=0.0)

    def __post_init__(self) -> None:
        check_fields(self)


class RegistrationHistory:
    """The fitness and inlier RMSE (m) of the last `size` accepted registrations."""

    def __init__(self, size: int):
        self.fitness: deque[float] = deque(maxlen=int(size))
        self.rmse: deque[float] = deque(maxlen=int(size))

    def __len__(self) -> int:
        return len(self.fitness)

    def add(self, result: RegistrationResult) -> None:
        self.fitness.append(float(result.fitness))
        self.rmse.append(float(result.inlier_rmse))

    def clear(self) -> None:
        self.fitness.clear()
        self.rmse.clear()

    def ratios(self, result: RegistrationResult) -> tuple[float, float]:
        """(fitness / median fitness, inlier RMSE / median inlier RMSE) against the history,
        (1, 1) while it is empty."""
        if not self.fitness:
            return 1.0, 1.0
        fitness = float(np.median(self.fitness))
        rmse = float(np.median(self.rmse))
        return (float(result.fitness) / max(fitness, 1e-9), float(result.inlier_rmse) / max(rmse, 1e-9))


@dataclass(frozen=True)
class HypothesisOutcome:
    """The registration kept and how it was found: `result`, `chosen` (a HYPOTHESES name),
    `tried` (how many ICP runs), `suspect` (whether the first one was), `disagreement_m`
    and `disagreement_rad` (translation and rotation between the kept result and the first
    one's; 0 when only one ran or the first failed), and `fitness_ratio`, `rmse_ratio` of
    the kept result against the history."""

    result: RegistrationResult
    chosen: str
    tried: int
    suspect: bool
    disagreement_m: float
    disagreement_rad: float
    fitness_ratio: float
    rmse_ratio: float


def ranking_score(result: RegistrationResult, rmse_weight: float) -> float:
    """fitness - rmse_weight * inlier RMSE (higher is better)."""
    return float(result.fitness) - float(rmse_weight) * float(result.inlier_rmse)


def register_with_hypotheses(reading: PreparedScan | SampledScan, reference: PreparedScan, T_prior: np.ndarray,
                             config: ICPConfig, settings: HypothesisSettings, history: RegistrationHistory,
                             acceptable: Callable[[RegistrationResult], bool] = lambda result: True
                             ) -> HypothesisOutcome:
    """ICP from `T_prior`; when that is suspect (see the module docstring; `acceptable` is the
    caller's divergence check), also from the identity and coarse-to-fine from both, the best
    kept. Raises RegistrationFailed when every hypothesis failed."""
    first, error = _attempt(reading, reference, T_prior, config, None)
    suspect = first is None or not acceptable(first) or _suspect(first, settings, history)
    candidates = {} if first is None else {PRIOR: first}
    if settings.enabled and suspect:
        coarse = dataclasses.replace(config, max_correspondence_distance=config.max_correspondence_distance
                                     * settings.coarse_factor, fine_correspondence_distance=0.0)
        starts = {IDENTITY: (np.eye(4), None), PRIOR_COARSE: (T_prior, coarse), IDENTITY_COARSE: (np.eye(4), coarse)}
        if np.allclose(T_prior, np.eye(4)):
            del starts[IDENTITY], starts[PRIOR_COARSE]
        for name, (T_start, coarse_config) in starts.items():
            result, _ = _attempt(reading, reference, T_start, config, coarse_config)
            if result is not None:
                candidates[name] = result
    if not candidates:
        raise error
    def rank(name: str) -> tuple[bool, float]:
        bonus = MIN_IMPROVEMENT if name == PRIOR else 0.0
        return acceptable(candidates[name]), ranking_score(candidates[name], settings.rmse_weight) + bonus

    chosen = max(candidates, key=rank)
    result = candidates[chosen]
    moved = np.zeros(6) if first is None else se3.log(se3.inverse(first.T_hat) @ result.T_hat)
    fitness_ratio, rmse_ratio = history.ratios(result)
    tried = 1 + (len(starts) if settings.enabled and suspect else 0)
    return HypothesisOutcome(result=result, chosen=chosen, tried=tried, suspect=bool(suspect),
                             disagreement_m=float(np.linalg.norm(moved[:3])),
                             disagreement_rad=float(np.linalg.norm(moved[3:])),
                             fitness_ratio=fitness_ratio, rmse_ratio=rmse_ratio)


def _suspect(result: RegistrationResult, settings: HypothesisSettings, history: RegistrationHistory) -> bool:
    if len(history) < settings.min_history:
        return True
    fitness_ratio, rmse_ratio = history.ratios(result)
    return fitness_ratio < settings.suspect_fitness_ratio or rmse_ratio > settings.suspect_rmse_ratio


def _attempt(reading, reference, T_start: np.ndarray, config: ICPConfig, coarse: ICPConfig | None
             ) -> tuple[RegistrationResult | None, RegistrationFailed | None]:
    """ICP from T_start (coarse-to-fine when `coarse` is given); (result, None) or (None, why)."""
    try:
        start = T_start if coarse is None else register(reading, reference, T_start, coarse).T_hat
        result = register(reading, reference, start, config)
    except RegistrationFailed as error:
        return None, error
    return (result if coarse is None else dataclasses.replace(result, T_init=np.asarray(T_start, float))), None

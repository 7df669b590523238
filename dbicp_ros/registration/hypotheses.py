"""A second hypothesis when a registration ends badly: ICP again from other initial guesses
(the identity, coarse-to-fine with a wider correspondence distance, and the yaw sweep: the
prior turned about the vertical), the best kept.

A registration is suspect when its fitness falls below, or its inlier RMSE rises above, the
recent accepted registrations' medians by the configured ratios (`RegistrationHistory`),
when it failed or diverged, or while too few registrations are known to judge. Only then
do the other hypotheses run, the sweep only when their best is suspect still; the highest
`fitness - rmse_weight * inlier_rmse` wins. Units: metres, degrees in the settings.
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
YAW_SWEEP = "yaw_sweep"    # coarse-to-fine from the prior turned about the vertical
HYPOTHESES = (PRIOR, IDENTITY, PRIOR_COARSE, IDENTITY_COARSE, YAW_SWEEP)
# Another hypothesis replaces an acceptable first registration only when its ranking score
# is higher by this much: alternatives that converge to the same alignment keep the prior's.
MIN_IMPROVEMENT = 0.01
# The prior's spread bounds the yaw sweep's turns once this many registrations' errors are known.
MIN_SPREAD_REGISTRATIONS = 2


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
    yaw_steps: int = parameter(
        2, "", "Yaw sweep: when the best hypothesis is still suspect, try coarse-to-fine from the "
        "prior turned about base_link's z axis by +-1 ... +-yaw_steps times yaw_step_deg "
        "(0: no sweep).", minimum=0)
    yaw_step_deg: float = parameter(
        15.0, "deg", "Yaw sweep: the turn between two of its starts.", minimum=0.0, minimum_exclusive=True)
    yaw_spread_factor: float = parameter(
        3.0, "", "Yaw sweep: turn at most this many times the RMS rotation error of the constant-"
        "velocity prior over the recent registrations, and never further than "
        "limits.max_angular_speed allows over the pair.", minimum=0.0)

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


def yaw_sweep_starts(T_prior: np.ndarray, up_sensor: np.ndarray, settings: HypothesisSettings,
                     max_turn_rad: float = np.inf) -> list[np.ndarray]:
    """The yaw sweep's initial guesses: `T_prior` (reading sensor -> reference sensor) with
    the reading turned about its own origin by k * yaw_step_deg, k = +-1 ... +-yaw_steps,
    about `up_sensor` (base_link's z axis in the sensor frame, a 3-vector), the turns of at
    most `max_turn_rad` only; nearest turns first."""
    up = np.asarray(up_sensor, dtype=float)
    up = up / np.linalg.norm(up)
    step = np.radians(settings.yaw_step_deg)
    starts = []
    for k in range(1, settings.yaw_steps + 1):
        if k * step > max_turn_rad:
            break
        for sign in (1.0, -1.0):
            turn = se3.exp(np.concatenate([np.zeros(3), sign * k * step * up]))
            starts.append(np.asarray(T_prior, dtype=float) @ turn)
    return starts


def register_with_hypotheses(reading: PreparedScan | SampledScan, reference: PreparedScan, T_prior: np.ndarray,
                             config: ICPConfig, settings: HypothesisSettings, history: RegistrationHistory,
                             acceptable: Callable[[RegistrationResult], bool] = lambda result: True,
                             up_sensor: np.ndarray | None = None, max_turn_rad: float = np.inf) -> HypothesisOutcome:
    """ICP from `T_prior`; when that is suspect (see the module docstring; `acceptable` is the
    caller's divergence check), also from the identity and coarse-to-fine from both, and when
    the best of those is still suspect, the yaw sweep about `up_sensor` (base_link's z axis
    in the sensor frame; the sensor's z axis when None) up to `max_turn_rad`
    (`yaw_turn_bound`); the best kept. Raises RegistrationFailed when every hypothesis
    failed."""
    up_sensor = np.array([0.0, 0.0, 1.0]) if up_sensor is None else up_sensor
    first, error = _attempt(reading, reference, T_prior, config, None)
    suspect = first is None or not acceptable(first) or _suspect(first, settings, history)
    candidates = {} if first is None else {PRIOR: first}
    tried = 1
    if settings.enabled and suspect:
        coarse = dataclasses.replace(config, max_correspondence_distance=config.max_correspondence_distance
                                     * settings.coarse_factor, fine_correspondence_distance=0.0)
        starts = {IDENTITY: (np.eye(4), None), PRIOR_COARSE: (T_prior, coarse), IDENTITY_COARSE: (np.eye(4), coarse)}
        if np.allclose(T_prior, np.eye(4)):
            del starts[IDENTITY], starts[PRIOR_COARSE]
        for name, (T_start, coarse_config) in starts.items():
            result, _ = _attempt(reading, reference, T_start, config, coarse_config)
            tried += 1
            if result is not None:
                candidates[name] = result

    def rank(name: str) -> tuple[bool, float]:
        bonus = MIN_IMPROVEMENT if name == PRIOR else 0.0
        return acceptable(candidates[name]), ranking_score(candidates[name], settings.rmse_weight) + bonus

    if settings.enabled and suspect and settings.yaw_steps > 0:
        best = candidates[max(candidates, key=rank)] if candidates else None
        if best is None or not acceptable(best) or _suspect(best, settings, history):
            swept = []
            for T_start in yaw_sweep_starts(T_prior, up_sensor, settings, max_turn_rad):
                result, _ = _attempt(reading, reference, T_start, config, coarse)
                tried += 1
                if result is not None:
                    swept.append(result)
            if swept:  # the sweep's best stands for it, the first of equals
                candidates[YAW_SWEEP] = max(swept, key=lambda result: (acceptable(result),
                                                                       ranking_score(result, settings.rmse_weight)))
    if not candidates:
        raise error
    chosen = max(candidates, key=rank)
    result = candidates[chosen]
    moved = np.zeros(6) if first is None else se3.log(se3.inverse(first.T_hat) @ result.T_hat)
    fitness_ratio, rmse_ratio = history.ratios(result)
    return HypothesisOutcome(result=result, chosen=chosen, tried=tried, suspect=bool(suspect),
                             disagreement_m=float(np.linalg.norm(moved[:3])),
                             disagreement_rad=float(np.linalg.norm(moved[3:])),
                             fitness_ratio=fitness_ratio, rmse_ratio=rmse_ratio)


def yaw_turn_bound(rotation_variances: np.ndarray, known: int, settings: HypothesisSettings,
                   max_turn_rad: float = np.inf) -> float:
    """The largest turn (rad) the yaw sweep tries: `max_turn_rad` (the caller's limit: the
    turn limits.max_angular_speed allows over the pair), and once the prior's errors of at
    least MIN_SPREAD_REGISTRATIONS registrations are known (`known`), at most
    yaw_spread_factor times their RMS rotation, sqrt of the sum of `rotation_variances` (3,)
    (rad^2, covariance.outcome.PriorSpread)."""
    if known < MIN_SPREAD_REGISTRATIONS:
        return float(max_turn_rad)
    return float(min(max_turn_rad, settings.yaw_spread_factor * np.sqrt(np.sum(rotation_variances))))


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

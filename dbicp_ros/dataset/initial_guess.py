"""Initial guesses for the ICP-error data set: where ICP starts for each training pair.

Every strategy draws, for one consecutive pair (i, i+1) with ground truth `T_gt` (maps scan
i+1 into scan i), K initial transforms `T_init` (K,4,4) as right perturbations in se(3),
`T_init = T_ref exp(delta^)`, `delta = [rho; phi]` in metres and radians, frame of scan
i+1; sensor axes REP 103. Strategies (`make_strategy(name, **params)`, each round-trips
through `to_dict()`): `paper` (the paper's nested normal around the ground truth),
`constant-velocity` (the node's own prior plus acceleration and estimate noise), `wide`
(a heavy tail of large initial errors) and `mixture` of the three. How each is drawn and
why: docs/architecture.md.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from dbicp_ros import se3
from dbicp_ros.errors import ConfigError, InputError
from dbicp_ros.odometry import constant_velocity_guess

STRATEGIES = ("paper", "constant-velocity", "mixture", "wide")


@dataclass(frozen=True)
class PairMotion:
    """What a strategy may know about the pair (i, i+1).

    T_gt:    (4,4) ground truth, maps scan i+1 into scan i.
    T_prev:  (4,4) ground truth of the previous pair, maps scan i into scan i-1; None for
             the first pair of a sequence.
    dt:      t_{i+1} - t_i, seconds.
    dt_prev: t_i - t_{i-1}, seconds; None for the first pair.
    """

    T_gt: np.ndarray
    T_prev: np.ndarray | None = None
    dt: float = 0.1
    dt_prev: float | None = None

    def __post_init__(self) -> None:
        _check_pose(self.T_gt, "T_gt")
        if (self.T_prev is None) != (self.dt_prev is None):
            raise ValueError("PairMotion: T_prev and dt_prev must be given together")
        if self.T_prev is not None:
            _check_pose(self.T_prev, "T_prev")
        for name in ("dt", "dt_prev"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"PairMotion: {name} must be a positive number of seconds, got {value}")


@dataclass(frozen=True)
class GuessDraw:
    """K initial guesses of one pair: T_init (K,4,4) and the strategy each came from (K,)."""

    T_init: np.ndarray
    strategy: tuple[str, ...]


class GuessStrategy(Protocol):
    name: str

    def sample(self, motion: PairMotion, num_guesses: int, rng: np.random.Generator) -> GuessDraw: ...

    def to_dict(self) -> dict: ...


def _check_pose(T: np.ndarray, what: str) -> None:
    if np.shape(T) != (4, 4):
        raise ValueError(f"{what} must be a finite 4x4 pose, got shape {np.shape(T)}")
    se3.check_transform(T, what)


def _check_count(num_guesses: int) -> int:
    if int(num_guesses) != num_guesses or num_guesses < 1:
        raise ConfigError(f"num_guesses must be a positive integer, got {num_guesses}")
    return int(num_guesses)


def _vector6(values, what: str) -> tuple[float, ...]:
    array = np.asarray(values, dtype=float).reshape(-1)
    if array.size == 1:
        array = np.repeat(array, 6)
    if array.size != 6 or not np.all(np.isfinite(array)) or np.any(array < 0.0):
        raise ConfigError(f"{what} must be one or six finite non-negative numbers, got {values}")
    return tuple(float(v) for v in array)


def _triple(values, what: str) -> tuple[float, float, float]:
    array = np.asarray(values, dtype=float).reshape(-1)
    if array.size == 1:
        array = np.repeat(array, 3)
    if array.size != 3 or not np.all(np.isfinite(array)) or np.any(array < 0.0):
        raise ConfigError(f"{what} must be one or three finite non-negative numbers, got {values}")
    return tuple(float(v) for v in array)


@dataclass(frozen=True)
class PaperGuess:
    """The paper's guess N(N(T, a T), b T) (see the module docstring for the reading).

    a, b:      bias and per-guess spreads as fractions of the motion (paper: 0.25, 0.2).
    floor_rho: smallest motion magnitude per translation component, metres.
    floor_phi: smallest motion magnitude per rotation component, radians.
    """

    a: float = 0.25
    b: float = 0.2
    floor_rho: float = 0.05
    floor_phi: float = 0.005
    name: str = field(default="paper", init=False)

    def __post_init__(self) -> None:
        for attr in ("a", "b", "floor_rho", "floor_phi"):
            value = getattr(self, attr)
            if not (np.isfinite(value) and value >= 0.0):
                raise ConfigError(f"paper strategy: {attr} must be a finite number >= 0, got {value}")

    def scale(self, T_gt: np.ndarray) -> np.ndarray:
        """Per-component motion magnitude s = max(|log T_gt|, floor), (6,) [m, m, m, rad, rad, rad]."""
        _check_pose(T_gt, "T_gt")
        floor = np.array([self.floor_rho] * 3 + [self.floor_phi] * 3)
        return np.maximum(np.abs(se3.log(np.asarray(T_gt, dtype=float))), floor)

    def sample(self, motion: PairMotion, num_guesses: int, rng: np.random.Generator) -> GuessDraw:
        """K guesses T_gt exp(delta_k), delta_k ~ N(m, (b s)^2), m ~ N(0, (a s)^2) drawn once."""
        count = _check_count(num_guesses)
        s = self.scale(motion.T_gt)
        bias = rng.normal(0.0, self.a * s)
        delta = bias + rng.normal(0.0, 1.0, (count, 6)) * (self.b * s)
        T_init = np.asarray(motion.T_gt, dtype=float) @ se3.exp(delta)
        return GuessDraw(T_init=T_init, strategy=(self.name,) * count)

    def to_dict(self) -> dict:
        return {"name": self.name, "a": self.a, "b": self.b,
                "floor_rho": self.floor_rho, "floor_phi": self.floor_phi}


@dataclass(frozen=True)
class ConstantVelocityGuess:
    """The node's constant-velocity prior with the errors it makes in practice.

    accel_std:         unmodelled linear acceleration, m/s^2, along sensor x, y, z.
    angular_accel_std: unmodelled angular acceleration, rad/s^2, about sensor x, y, z.
    estimate_std:      error of the previous estimate the node replays, (6,) [m x3, rad x3].
    """

    accel_std: tuple[float, float, float] = (1.0, 0.5, 0.5)
    angular_accel_std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    estimate_std: tuple[float, ...] = (0.02, 0.01, 0.01, 0.002, 0.001, 0.001)
    name: str = field(default="constant-velocity", init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "accel_std", _triple(self.accel_std, "constant-velocity accel_std"))
        object.__setattr__(self, "angular_accel_std",
                           _triple(self.angular_accel_std, "constant-velocity angular_accel_std"))
        object.__setattr__(self, "estimate_std", _vector6(self.estimate_std, "constant-velocity estimate_std"))

    def prior(self, motion: PairMotion) -> np.ndarray:
        """The node's guess (odometry.constant_velocity_guess): exp((dt / dt_prev) log
        T_prev), identity for the first pair (4,4)."""
        return constant_velocity_guess(motion.T_prev, motion.dt_prev, motion.dt)

    def perturbation_std(self, motion: PairMotion) -> np.ndarray:
        """Per-component std of delta (6,), metres and radians (see the module docstring)."""
        dt_prev = motion.dt if motion.dt_prev is None else motion.dt_prev
        lever = 0.5 * (dt_prev + motion.dt) * motion.dt
        accel = np.array(self.accel_std + self.angular_accel_std)
        return np.sqrt((accel * lever) ** 2 + np.asarray(self.estimate_std) ** 2)

    def sample(self, motion: PairMotion, num_guesses: int, rng: np.random.Generator) -> GuessDraw:
        """K guesses T_prior exp(delta_k), delta_k ~ N(0, diag(perturbation_std^2))."""
        count = _check_count(num_guesses)
        delta = rng.normal(0.0, 1.0, (count, 6)) * self.perturbation_std(motion)
        T_init = self.prior(motion) @ se3.exp(delta)
        return GuessDraw(T_init=T_init, strategy=(self.name,) * count)

    def to_dict(self) -> dict:
        return {"name": self.name, "accel_std": list(self.accel_std),
                "angular_accel_std": list(self.angular_accel_std),
                "estimate_std": list(self.estimate_std)}


@dataclass(frozen=True)
class WideGuess:
    """Heavy-tailed initial errors around the truth (see the module docstring).

    std:          largest per-component std of delta, (6,) [m x3, rad x3], sensor axes.
    min_fraction: smallest scale u of the log-uniform draw, in (0, 1].
    """

    std: tuple[float, ...] = (0.8, 0.4, 0.2, 0.02, 0.02, 0.08)
    min_fraction: float = 0.05
    name: str = field(default="wide", init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "std", _vector6(self.std, "wide std"))
        if not (np.isfinite(self.min_fraction) and 0.0 < self.min_fraction <= 1.0):
            raise ConfigError(f"wide strategy: min_fraction must lie in (0, 1], got {self.min_fraction}")

    def sample(self, motion: PairMotion, num_guesses: int, rng: np.random.Generator) -> GuessDraw:
        """K guesses T_gt exp(delta_k), delta_k ~ N(0, diag((u_k std)^2)), u_k log-uniform."""
        count = _check_count(num_guesses)
        _check_pose(motion.T_gt, "T_gt")
        scale = np.exp(rng.uniform(np.log(self.min_fraction), 0.0, count))
        delta = rng.normal(0.0, 1.0, (count, 6)) * np.asarray(self.std) * scale[:, None]
        T_init = np.asarray(motion.T_gt, dtype=float) @ se3.exp(delta)
        return GuessDraw(T_init=T_init, strategy=(self.name,) * count)

    def to_dict(self) -> dict:
        return {"name": self.name, "std": list(self.std), "min_fraction": self.min_fraction}


@dataclass(frozen=True)
class MixtureGuess:
    """Each guess from `paper` with probability paper_fraction, from `wide` with
    probability wide_fraction, else `constant-velocity`."""

    paper_fraction: float = 0.5
    paper: PaperGuess = field(default_factory=PaperGuess)
    constant_velocity: ConstantVelocityGuess = field(default_factory=ConstantVelocityGuess)
    wide_fraction: float = 0.0
    wide: WideGuess = field(default_factory=WideGuess)
    name: str = field(default="mixture", init=False)

    def __post_init__(self) -> None:
        for attr in ("paper_fraction", "wide_fraction"):
            value = getattr(self, attr)
            if not (np.isfinite(value) and 0.0 <= value <= 1.0):
                raise ConfigError(f"mixture strategy: {attr} must lie in [0, 1], got {value}")
        if self.paper_fraction + self.wide_fraction > 1.0:
            raise ConfigError("mixture strategy: paper_fraction + wide_fraction must not exceed 1, got "
                              f"{self.paper_fraction} + {self.wide_fraction}")

    def sample(self, motion: PairMotion, num_guesses: int, rng: np.random.Generator) -> GuessDraw:
        count = _check_count(num_guesses)
        choice = rng.random(count)
        use_paper = choice < self.paper_fraction
        from_paper = self.paper.sample(motion, count, rng)
        from_prior = self.constant_velocity.sample(motion, count, rng)
        T_init = np.where(use_paper[:, None, None], from_paper.T_init, from_prior.T_init)
        labels = [self.paper.name if p else self.constant_velocity.name for p in use_paper]
        if self.wide_fraction > 0.0:
            use_wide = (choice >= self.paper_fraction) & (choice < self.paper_fraction + self.wide_fraction)
            from_wide = self.wide.sample(motion, count, rng)
            T_init = np.where(use_wide[:, None, None], from_wide.T_init, T_init)
            labels = [self.wide.name if w else label for w, label in zip(use_wide, labels)]
        return GuessDraw(T_init=T_init, strategy=tuple(labels))

    def to_dict(self) -> dict:
        spec = {"name": self.name, "paper_fraction": self.paper_fraction,
                "paper": self.paper.to_dict(), "constant_velocity": self.constant_velocity.to_dict()}
        if self.wide_fraction > 0.0:
            spec.update(wide_fraction=self.wide_fraction, wide=self.wide.to_dict())
        return spec


def make_strategy(name: str, **params) -> PaperGuess | ConstantVelocityGuess | MixtureGuess | WideGuess:
    """The strategy `name` (one of STRATEGIES) with its parameters.

    `paper`: a, b, floor_rho, floor_phi. `constant-velocity`: accel_std, angular_accel_std,
    estimate_std. `wide`: std, min_fraction. `mixture`: paper_fraction, wide_fraction, and
    `paper` / `constant_velocity` / `wide` dicts of the parts' parameters. Unknown names or
    parameters raise ValueError."""
    try:
        if name == "paper":
            return PaperGuess(**params)
        if name == "constant-velocity":
            return ConstantVelocityGuess(**params)
        if name == "wide":
            return WideGuess(**params)
        if name == "mixture":
            params = dict(params)
            paper = PaperGuess(**_without_name(params.pop("paper", {})))
            prior = ConstantVelocityGuess(**_without_name(params.pop("constant_velocity", {})))
            wide = WideGuess(**_without_name(params.pop("wide", {})))
            return MixtureGuess(paper=paper, constant_velocity=prior, wide=wide, **params)
    except TypeError as error:
        raise ConfigError(f"strategy {name!r}: bad parameters {sorted(params)}: {error}") from None
    raise ConfigError(f"unknown initial-guess strategy {name!r}; known: {', '.join(STRATEGIES)}")


def strategy_from_dict(spec: dict) -> PaperGuess | ConstantVelocityGuess | MixtureGuess:
    """Inverse of `to_dict()` (as stored in a manifest)."""
    if not isinstance(spec, dict) or "name" not in spec:
        raise InputError(f"a strategy description needs a 'name', got {spec!r}")
    return make_strategy(spec["name"], **_without_name(spec))


def _without_name(spec: dict) -> dict:
    return {key: value for key, value in spec.items() if key != "name"}


__all__ = ["STRATEGIES", "PairMotion", "GuessDraw", "PaperGuess", "ConstantVelocityGuess",
           "MixtureGuess", "WideGuess", "make_strategy", "strategy_from_dict"]

"""One interface over every covariance source: the `CovarianceEstimator` protocol.

An estimator is called with a RegistrationResult and returns a checked CovarianceEstimate of
the registration error `xi = log(T_hat^-1 T)^vee = [rho; phi]` (right perturbation, frame of
the reading scan i+1, metres and radians, 6x6), or raises CovarianceInvalid so the caller can
drop the scan. Sources: "hessian", "censi", "constant" (classes here) and "model"
(dbicp_ros.covariance.learned.LearnedCovariance, torch imported only when built).
`make_covariance_estimator(source, **params)` builds one by name; finding the model file
and resolving `covariance_source auto` happen at the edge (dbicp_ros/model_paths.py).
"""
from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from dbicp_ros.covariance import analytic
from dbicp_ros.covariance.estimate import CovarianceEstimate, check_estimate, ensure_spd
from dbicp_ros.errors import ConfigError

SOURCES = ("hessian", "censi", "constant", "model")

_LEARNED_OPTIONS = ("mc_samples", "seed", "num_threads", "warmup", "mean_correction", "model_runtime",
                    "worker", "deskewed_sweeps")  # optional params of "model"


@runtime_checkable
class CovarianceEstimator(Protocol):
    """A covariance source: `estimator(result) -> CovarianceEstimate`, checked.

    Attributes:
        source: its name, one of SOURCES.
        predicts_mean: True when its estimates carry the predicted mean of xi.
        mean_correction: True when its covariances are those of the residual xi - mean,
            for a caller that corrects T_hat by the mean (only with predicts_mean).

    Optional: `prepare_pair(reading_points, reference_points, T_init)`, told the next
    call's pair (the prepared scans' points) and ICP's initial guess before registration
    starts, so that it can start work that needs only those (LearnedCovariance does: the
    whole prediction for a model that reads the pair through T_init, else the reading's
    grouping). Without it, `prepare_reading(points)`, told the reading cloud alone.
    LidarOdometry calls the one present.
    Optional: `close()`, stop worker threads or processes of its own (LidarOdometry.close
    calls it).

    """

    source: str
    predicts_mean: bool
    mean_correction: bool

    def __call__(self, result) -> CovarianceEstimate: ...


class HessianCovariance:
    """s^2 (J^T J)^-1 of the point-to-plane fit (analytic.hessian_covariance)."""

    source = "hessian"
    predicts_mean = False
    mean_correction = False

    def __call__(self, result) -> CovarianceEstimate:
        return check_estimate(CovarianceEstimate(analytic.hessian_covariance(result)), self.source)


class CensiCovariance:
    """Censi 2007 closed form with isotropic point noise `sensor_noise_std` (m, > 0)."""

    source = "censi"
    predicts_mean = False
    mean_correction = False

    def __init__(self, sensor_noise_std: float):
        sensor_noise_std = float(sensor_noise_std)
        if not np.isfinite(sensor_noise_std) or sensor_noise_std <= 0.0:
            raise ConfigError(f"censi sensor_noise_std must be > 0 metres, got {sensor_noise_std}")
        self.sensor_noise_std = sensor_noise_std

    def __call__(self, result) -> CovarianceEstimate:
        cov = analytic.censi_covariance(result, self.sensor_noise_std)
        return check_estimate(CovarianceEstimate(cov), self.source)


class ConstantCovariance:
    """diag(std^2) for every registration; std: 6 values > 0 (m, m, m, rad, rad, rad)."""

    source = "constant"
    predicts_mean = False
    mean_correction = False

    def __init__(self, std):
        std = np.asarray(std, dtype=float)
        if std.shape != (6,) or not np.isfinite(std).all() or np.any(std <= 0.0):
            raise ConfigError(f"constant std needs 6 values > 0 (m, m, m, rad, rad, rad), got {std.tolist()}")
        self.std = std
        self._cov = ensure_spd(analytic.constant_covariance(std), "constant covariance")

    def __call__(self, result) -> CovarianceEstimate:
        return CovarianceEstimate(self._cov.copy())


def make_covariance_estimator(source: str, **params) -> CovarianceEstimator:
    """The estimator of `source`:

        "hessian": HessianCovariance(); no params.
        "censi": CensiCovariance(sensor_noise_std) (m, > 0).
        "constant": ConstantCovariance(std) (6 values: m, m, m, rad, rad, rad, all > 0).
        "model": LearnedCovariance: `model_path` (an existing model file, resolved at the
            edge by dbicp_ros.model_paths), `icp_config` (the ICPConfig the registrations
            use; must match the model's), optional `mc_samples` (20), `seed` (0),
            `num_threads` (None: torch's setting), `warmup` (True), `mean_correction`
            (False), `model_runtime` ("compiled"; auto | aot | compiled | file, see
            LearnedCovariance), `worker` ("thread"; process | thread: where a model read
            through the initial guess predicts beside ICP), `deskewed_sweeps` (False: the sweeps
            are raw; True: the model's calibration for deskewed sweeps, when it has one). The
            model file is verified (sha256,
            manifest) and checked here.
    Unknown sources or parameters raise ConfigError; a model that cannot be loaded,
    verified or used with icp_config raises ModelError.
    """
    if source == "hessian":
        _no_params(source, params)
        return HessianCovariance()
    if source == "censi":
        sensor_noise_std = _take(source, params, "sensor_noise_std")
        _no_params(source, params)
        return CensiCovariance(sensor_noise_std)
    if source == "constant":
        std = _take(source, params, "std")
        _no_params(source, params)
        return ConstantCovariance(std)
    if source == "model":
        model_path = _take(source, params, "model_path")
        if not isinstance(model_path, (str, Path)) or str(model_path) == "":
            raise ConfigError(f"covariance_source 'model' needs an exported model file, but model_path "
                              f"is empty ({model_path!r})")
        if not Path(model_path).is_file():
            raise ConfigError(f"covariance_source 'model' needs an exported model file: {str(model_path)!r} "
                              "does not exist")
        icp_config = _take(source, params, "icp_config")
        options = {name: params.pop(name) for name in _LEARNED_OPTIONS if name in params}
        _no_params(source, params)
        from dbicp_ros.covariance.learned import LearnedCovariance

        return LearnedCovariance(Path(model_path), icp_config, **options)
    raise ConfigError(f"unknown covariance source {source!r}; expected one of {SOURCES}")


def _take(source: str, params: dict, name: str):
    if name not in params:
        raise ConfigError(f"covariance source {source!r} needs the parameter {name!r}")
    return params.pop(name)


def _no_params(source: str, params: dict) -> None:
    if params:
        raise ConfigError(f"covariance source {source!r} takes no parameter(s) {sorted(params)}")

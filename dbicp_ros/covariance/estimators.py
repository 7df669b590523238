"""One interface over every covariance source: `estimate(result) -> CovarianceEstimate`.

The odometry core and the node ask `make_covariance_estimator(source, **params)` for a
callable and never care where a covariance comes from. Every covariance is that of the
registration error `xi = log(T_hat^-1 T)^vee = [rho; phi]` (right perturbation, frame of
the reading scan i+1, metres and radians, 6x6). What leaves an estimator is checked to be
finite, symmetric and positive definite (Cholesky); otherwise it raises ValueError, so the
caller can drop the scan and count it instead of publishing a broken covariance.

Sources now: "hessian", "censi", "constant" (dbicp_ros/covariance/analytic.py). The
learned source "model" (Deep Bayesian ICP network, Monte-Carlo dropout: aleatoric and
epistemic parts and a mean) comes in a later issue.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from dbicp_ros.covariance import analytic

SOURCES = ("hessian", "censi", "constant", "model")

# Relative asymmetry max|C - C^T| / max|C| accepted (and symmetrised away) as round-off.
_SYMMETRY_RTOL = 1e-8


@dataclass(frozen=True)
class CovarianceEstimate:
    """A covariance of xi = [rho; phi] (m, rad), 6x6, symmetric positive definite.

    Attributes:
        cov: total covariance (what is propagated and published).
        cov_aleatoric: data-noise part, when the source separates it (learned model).
        cov_epistemic: model-uncertainty part, when the source separates it.
        mean: predicted mean of xi (6,), when the source predicts a bias; else None.
    """

    cov: np.ndarray
    cov_aleatoric: np.ndarray | None = None
    cov_epistemic: np.ndarray | None = None
    mean: np.ndarray | None = None


def ensure_spd(cov: np.ndarray, what: str = "covariance") -> np.ndarray:
    """`cov` as a symmetric (6,6) float64 matrix, or ValueError if it is not finite,
    not symmetric up to round-off, or not positive definite (Cholesky fails)."""
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (6, 6):
        raise ValueError(f"{what} must be 6x6, got shape {cov.shape}")
    if not np.isfinite(cov).all():
        raise ValueError(f"{what} has non-finite entries")
    scale = float(np.max(np.abs(cov)))
    if scale == 0.0:
        raise ValueError(f"{what} is zero")
    if float(np.max(np.abs(cov - cov.T))) > _SYMMETRY_RTOL * scale:
        raise ValueError(f"{what} is not symmetric (max |C - C^T| = {np.max(np.abs(cov - cov.T)):.3g})")
    cov = 0.5 * (cov + cov.T)
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise ValueError(f"{what} is not positive definite (eigenvalues "
                         f"{np.linalg.eigvalsh(cov).tolist()})") from None
    return cov


def _checked(estimate: CovarianceEstimate, source: str) -> CovarianceEstimate:
    cov = ensure_spd(estimate.cov, f"{source} covariance")
    aleatoric = None if estimate.cov_aleatoric is None else ensure_spd(
        estimate.cov_aleatoric, f"{source} aleatoric covariance")
    epistemic = None if estimate.cov_epistemic is None else np.asarray(estimate.cov_epistemic, float)
    mean = None if estimate.mean is None else np.asarray(estimate.mean, float).reshape(6)
    return CovarianceEstimate(cov, aleatoric, epistemic, mean)


def make_covariance_estimator(source: str, **params) -> Callable[..., CovarianceEstimate]:
    """A callable `estimate(result: RegistrationResult) -> CovarianceEstimate`.

    source:
        "hessian": residual variance times the inverse Gauss-Newton information; no params.
        "censi": Censi 2007 point-to-plane closed form; `sensor_noise_std` (m, > 0).
        "constant": diag(std^2); `std` (6 values: m, m, m, rad, rad, rad, all > 0).
        "model": the learned network of a later issue; not available yet (ValueError).
    Unknown sources or parameters raise ValueError. The returned covariance is checked SPD;
    a non-SPD one raises ValueError at estimate time.
    """
    if source == "hessian":
        _no_params(source, params)

        def compute(result):
            return CovarianceEstimate(analytic.hessian_covariance(result))
    elif source == "censi":
        sensor_noise_std = float(_take(source, params, "sensor_noise_std"))
        _no_params(source, params)
        if not np.isfinite(sensor_noise_std) or sensor_noise_std <= 0.0:
            raise ValueError(f"censi sensor_noise_std must be > 0 metres, got {sensor_noise_std}")

        def compute(result):
            return CovarianceEstimate(analytic.censi_covariance(result, sensor_noise_std))
    elif source == "constant":
        std = np.asarray(_take(source, params, "std"), dtype=float)
        _no_params(source, params)
        if std.shape != (6,) or not np.isfinite(std).all() or np.any(std <= 0.0):
            raise ValueError(f"constant std needs 6 values > 0 (m, m, m, rad, rad, rad), got {std.tolist()}")
        cov_constant = ensure_spd(analytic.constant_covariance(std), "constant covariance")

        def compute(result):
            return CovarianceEstimate(cov_constant.copy())
    elif source == "model":
        raise ValueError("covariance_source 'model' needs the learned covariance network "
                         "(model_path, mc_samples), which a later issue adds; use 'hessian', "
                         "'censi' or 'constant' for now")
    else:
        raise ValueError(f"unknown covariance source {source!r}; expected one of {SOURCES}")

    def estimate(result) -> CovarianceEstimate:
        return _checked(compute(result), source)

    estimate.source = source
    return estimate


def _take(source: str, params: dict, name: str):
    if name not in params:
        raise ValueError(f"covariance source {source!r} needs the parameter {name!r}")
    return params.pop(name)


def _no_params(source: str, params: dict) -> None:
    if params:
        raise ValueError(f"covariance source {source!r} takes no parameter(s) {sorted(params)}")

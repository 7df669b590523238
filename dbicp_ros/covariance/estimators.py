"""One interface over every covariance source: `estimate(result) -> CovarianceEstimate`.

The odometry core and the node ask `make_covariance_estimator(source, **params)` for a
callable and never care where a covariance comes from. Every covariance is that of the
registration error `xi = log(T_hat^-1 T)^vee = [rho; phi]` (right perturbation, frame of
the reading scan i+1, metres and radians, 6x6). What leaves an estimator is checked to be
finite, symmetric and positive definite (Cholesky); otherwise it raises ValueError, so the
caller can drop the scan and count it instead of publishing a broken covariance.

Sources: "hessian", "censi", "constant" (dbicp_ros/covariance/analytic.py) and "model",
the learned Deep Bayesian ICP network run with Monte-Carlo dropout
(dbicp_ros/covariance/learned.py: total covariance plus its aleatoric and epistemic parts
and the predicted mean of xi). The node's default "auto" is not a source but a choice made
at start (`resolve_covariance_source`): "model" when the model file exists, else "hessian".

Model files (`resolve_model_path`): an absolute path is used as given; a relative one is
looked up in the package's models folder, `share/dbicp_ros/models` of the installed package
(ament_index_python's `get_package_share_directory("dbicp_ros")`) when the ament index
knows the package, else `models/` of the source tree this module was imported from.
torch is imported only when the "model" source is built.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from dbicp_ros.covariance import analytic

SOURCES = ("hessian", "censi", "constant", "model")
AUTO = "auto"
SOURCE_CHOICES = (AUTO,) + SOURCES  # what the node's covariance_source parameter accepts
AUTO_FALLBACK = "hessian"            # what "auto" resolves to without a model file
PACKAGE_NAME = "dbicp_ros"
SOURCE_TREE_MODELS = Path(__file__).resolve().parents[2] / "models"

_LEARNED_OPTIONS = ("mc_samples", "seed", "num_threads", "warmup", "mean_correction")  # optional params of "model"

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
        timings_ms: wall time of stages inside the source, milliseconds (the learned
            source: {"model_inference": ...}); empty for the analytic sources.
    """

    cov: np.ndarray
    cov_aleatoric: np.ndarray | None = None
    cov_epistemic: np.ndarray | None = None
    mean: np.ndarray | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)


def _symmetric_6x6(cov: np.ndarray, what: str) -> tuple[np.ndarray, float]:
    """(`cov` symmetrised as float64, its largest absolute entry), or ValueError if it is
    not 6x6, not finite, or not symmetric up to round-off."""
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (6, 6):
        raise ValueError(f"{what} must be 6x6, got shape {cov.shape}")
    if not np.isfinite(cov).all():
        raise ValueError(f"{what} has non-finite entries")
    scale = float(np.max(np.abs(cov)))
    if float(np.max(np.abs(cov - cov.T))) > _SYMMETRY_RTOL * max(scale, np.finfo(float).tiny):
        raise ValueError(f"{what} is not symmetric (max |C - C^T| = {np.max(np.abs(cov - cov.T)):.3g})")
    return 0.5 * (cov + cov.T), scale


def ensure_spd(cov: np.ndarray, what: str = "covariance") -> np.ndarray:
    """`cov` as a symmetric (6,6) float64 matrix, or ValueError if it is not finite,
    not symmetric up to round-off, or not positive definite (Cholesky fails)."""
    cov, scale = _symmetric_6x6(cov, what)
    if scale == 0.0:
        raise ValueError(f"{what} is zero")
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise ValueError(f"{what} is not positive definite (eigenvalues "
                         f"{np.linalg.eigvalsh(cov).tolist()})") from None
    return cov


def ensure_psd(cov: np.ndarray, what: str = "covariance") -> np.ndarray:
    """`cov` as a symmetric (6,6) float64 matrix that may be singular (an epistemic part
    from few samples, zero for one), or ValueError if it is not finite, not symmetric up to
    round-off, or has an eigenvalue below -1e-9 times its largest entry."""
    cov, scale = _symmetric_6x6(cov, what)
    if scale > 0.0 and float(np.linalg.eigvalsh(cov)[0]) < -1e-9 * scale:
        raise ValueError(f"{what} is not positive semi-definite (eigenvalues "
                         f"{np.linalg.eigvalsh(cov).tolist()})")
    return cov


def _checked(estimate: CovarianceEstimate, source: str) -> CovarianceEstimate:
    cov = ensure_spd(estimate.cov, f"{source} covariance")
    aleatoric = None if estimate.cov_aleatoric is None else ensure_spd(
        estimate.cov_aleatoric, f"{source} aleatoric covariance")
    epistemic = None if estimate.cov_epistemic is None else ensure_psd(
        estimate.cov_epistemic, f"{source} epistemic covariance")
    mean = None
    if estimate.mean is not None:
        mean = np.asarray(estimate.mean, float)
        if mean.shape != (6,) or not np.isfinite(mean).all():
            raise ValueError(f"{source} mean of xi must be 6 finite numbers, got {mean.tolist()}")
    return CovarianceEstimate(cov, aleatoric, epistemic, mean, dict(estimate.timings_ms))


def models_directory() -> Path:
    """The folder relative model paths resolve against: `<share>/dbicp_ros/models` of the
    installed package when the ament index knows it (AMENT_PREFIX_PATH), else `models/` of
    this source tree."""
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory(PACKAGE_NAME)) / "models"
    except (ImportError, LookupError, OSError, ValueError):
        return SOURCE_TREE_MODELS


def resolve_model_path(model_path: str | Path) -> Path | None:
    """The model file `model_path` names: None for "", the path itself when absolute,
    `models_directory() / model_path` when relative (see the module docstring)."""
    if not isinstance(model_path, (str, Path)):
        raise ValueError(f"model_path must be a string or a path, got {model_path!r}")
    if str(model_path) == "":
        return None
    path = Path(model_path).expanduser()
    return path if path.is_absolute() else models_directory() / path


def resolve_covariance_source(source: str, model_path: str | Path) -> tuple[str, str]:
    """(the covariance source to build, why): "auto" becomes "model" when the file named
    by `model_path` (resolved by `resolve_model_path`) exists, else "hessian"; any other
    source of SOURCES is returned as is. Raises ValueError for an unknown source."""
    if source not in SOURCE_CHOICES:
        raise ValueError(f"unknown covariance source {source!r}; expected one of {SOURCE_CHOICES}")
    if source != AUTO:
        return source, f"covariance_source {source} requested"
    path = resolve_model_path(model_path)
    if path is None:
        return AUTO_FALLBACK, f"auto: no model_path set, using {AUTO_FALLBACK}"
    if path.is_file():
        return "model", f"auto: model file {path} is present"
    return AUTO_FALLBACK, f"auto: model file {path} not found, using {AUTO_FALLBACK}"


def make_covariance_estimator(source: str, **params) -> Callable[..., CovarianceEstimate]:
    """A callable `estimate(result: RegistrationResult) -> CovarianceEstimate`.

    source:
        "hessian": residual variance times the inverse Gauss-Newton information; no params.
        "censi": Censi 2007 point-to-plane closed form; `sensor_noise_std` (m, > 0).
        "constant": diag(std^2); `std` (6 values: m, m, m, rad, rad, rad, all > 0).
        "model": the learned network, `dbicp_ros.covariance.learned.LearnedCovariance`:
            `model_path` (resolved by `resolve_model_path`), `icp_config` (the ICPConfig the
            registrations use; must match the model's), optional `mc_samples` (20), `seed`
            (0), `num_threads` (None: torch's setting), `warmup` (True). The model file is
            verified (sha256, manifest) and checked at construction.
    Unknown sources or parameters raise ValueError. The returned covariance is checked SPD
    (the epistemic part positive semi-definite, the mean finite); a failing one raises
    ValueError at estimate time.

    The callable has the attributes `source`, `predicts_mean` (True for "model") and
    `learned` (the LearnedCovariance of "model", else None).
    """
    learned = None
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
        model_path = _take(source, params, "model_path")
        path = resolve_model_path(model_path)
        if path is None:
            raise ValueError("covariance_source 'model' needs an exported model file, but model_path is empty")
        if not path.is_file():
            raise ValueError(f"covariance_source 'model' needs an exported model file: model_path "
                             f"{str(model_path)!r} resolves to {path}, which does not exist "
                             f"(relative paths are looked up in {models_directory()})")
        icp_config = _take(source, params, "icp_config")
        options = {name: params.pop(name) for name in _LEARNED_OPTIONS if name in params}
        _no_params(source, params)
        from dbicp_ros.covariance.learned import LearnedCovariance

        learned = LearnedCovariance(path, icp_config, **options)
        compute = learned
    else:
        raise ValueError(f"unknown covariance source {source!r}; expected one of {SOURCES}")

    def estimate(result) -> CovarianceEstimate:
        return _checked(compute(result), source)

    estimate.source = source
    estimate.predicts_mean = learned is not None
    estimate.learned = learned
    return estimate


def _take(source: str, params: dict, name: str):
    if name not in params:
        raise ValueError(f"covariance source {source!r} needs the parameter {name!r}")
    return params.pop(name)


def _no_params(source: str, params: dict) -> None:
    if params:
        raise ValueError(f"covariance source {source!r} takes no parameter(s) {sorted(params)}")

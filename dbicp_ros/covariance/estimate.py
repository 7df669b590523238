"""What a covariance source returns, and the checks it must pass before anyone uses it.

A leaf module (numpy and dbicp_ros.errors only): the sources (estimators.py, learned.py),
the odometry core and the evaluation import it, never the other way round.

Every covariance here is that of the registration error `xi = log(T_hat^-1 T)^vee =
[rho; phi]` (right perturbation, frame of the reading scan i+1, metres and radians, 6x6).
A check that fails raises CovarianceInvalid, which the odometry counts as a dropped scan:
a broken covariance is never published.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dbicp_ros.errors import CovarianceInvalid

# Relative asymmetry max|C - C^T| / max|C| accepted (and symmetrised away) as round-off.
SYMMETRY_RTOL = 1e-8
# ensure_psd: eigenvalues down to -PSD_RTOL times the largest entry count as zero.
PSD_RTOL = 1e-9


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
    """(`cov` symmetrised as float64, its largest absolute entry), or CovarianceInvalid if
    it is not 6x6, not finite, or not symmetric up to round-off."""
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (6, 6):
        raise CovarianceInvalid(f"{what} must be 6x6, got shape {cov.shape}")
    if not np.isfinite(cov).all():
        raise CovarianceInvalid(f"{what} has non-finite entries")
    scale = float(np.max(np.abs(cov)))
    asymmetry = float(np.max(np.abs(cov - cov.T)))
    if asymmetry > SYMMETRY_RTOL * max(scale, np.finfo(float).tiny):
        raise CovarianceInvalid(f"{what} is not symmetric (max |C - C^T| = {asymmetry:.3g})")
    return 0.5 * (cov + cov.T), scale


def ensure_spd(cov: np.ndarray, what: str = "covariance") -> np.ndarray:
    """`cov` as a symmetric (6,6) float64 matrix, or CovarianceInvalid if it is not finite,
    not symmetric up to round-off, or not positive definite (Cholesky fails)."""
    cov, scale = _symmetric_6x6(cov, what)
    if scale == 0.0:
        raise CovarianceInvalid(f"{what} is zero")
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise CovarianceInvalid(f"{what} is not positive definite (eigenvalues "
                                f"{np.linalg.eigvalsh(cov).tolist()})") from None
    return cov


def ensure_psd(cov: np.ndarray, what: str = "covariance") -> np.ndarray:
    """`cov` as a symmetric (6,6) float64 matrix that may be singular (an epistemic part
    from few samples, zero for one), or CovarianceInvalid if it is not finite, not symmetric
    up to round-off, or has an eigenvalue below -PSD_RTOL times its largest entry."""
    cov, scale = _symmetric_6x6(cov, what)
    if scale > 0.0 and float(np.linalg.eigvalsh(cov)[0]) < -PSD_RTOL * scale:
        raise CovarianceInvalid(f"{what} is not positive semi-definite (eigenvalues "
                                f"{np.linalg.eigvalsh(cov).tolist()})")
    return cov


def epistemic_shares(cov_aleatoric: np.ndarray, cov_epistemic: np.ndarray) -> np.ndarray:
    """The epistemic share of the covariance of xi = [rho; phi], separately for translation
    and rotation: `trace(epistemic block) / trace(aleatoric block + epistemic block)`, a
    fraction in [0, 1) (the aleatoric part is positive definite). Near 0: the MC-dropout
    passes agree, the model knows inputs like this one; towards 1: they disagree more than
    the noise the model predicts, the input lies outside what it was trained on.

    The parts as the source returns them (the learned model: after its calibration).
    Shapes (..., 6, 6) each; returns (..., 2) [translation, rotation]."""
    aleatoric = np.asarray(cov_aleatoric, dtype=float)
    epistemic = np.asarray(cov_epistemic, dtype=float)
    if aleatoric.shape[-2:] != (6, 6) or epistemic.shape != aleatoric.shape:
        raise ValueError(f"epistemic_shares needs two (..., 6, 6) arrays of one shape, got "
                         f"{aleatoric.shape} and {epistemic.shape}")
    shares = []
    for block in (slice(0, 3), slice(3, 6)):
        epistemic_trace = np.trace(epistemic[..., block, block], axis1=-2, axis2=-1)
        total_trace = np.trace(aleatoric[..., block, block], axis1=-2, axis2=-1) + epistemic_trace
        shares.append(epistemic_trace / total_trace)
    return np.stack(shares, axis=-1)


def estimate_epistemic_shares(estimate: CovarianceEstimate) -> np.ndarray | None:
    """`epistemic_shares` of an estimate whose source separates the parts (2,)
    [translation, rotation]; None for a source that does not (the analytic ones)."""
    if estimate.cov_aleatoric is None or estimate.cov_epistemic is None:
        return None
    return epistemic_shares(estimate.cov_aleatoric, estimate.cov_epistemic)


def check_estimate(estimate: CovarianceEstimate, source: str) -> CovarianceEstimate:
    """`estimate` with every part checked (and symmetrised): cov and cov_aleatoric SPD,
    cov_epistemic PSD, mean 6 finite numbers; CovarianceInvalid naming `source` otherwise."""
    cov = ensure_spd(estimate.cov, f"{source} covariance")
    aleatoric = None if estimate.cov_aleatoric is None else ensure_spd(
        estimate.cov_aleatoric, f"{source} aleatoric covariance")
    epistemic = None if estimate.cov_epistemic is None else ensure_psd(
        estimate.cov_epistemic, f"{source} epistemic covariance")
    mean = None
    if estimate.mean is not None:
        mean = np.asarray(estimate.mean, float)
        if mean.shape != (6,) or not np.isfinite(mean).all():
            raise CovarianceInvalid(f"{source} mean of xi must be 6 finite numbers, got {mean.tolist()}")
    return CovarianceEstimate(cov, aleatoric, epistemic, mean, dict(estimate.timings_ms))

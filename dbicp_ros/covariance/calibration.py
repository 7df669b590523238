"""Post-hoc calibration of predicted covariances: one factor for the translation block and
one for the rotation block, fitted on validation data by maximum likelihood.

    cov' = D cov D,   D = diag(s_t, s_t, s_t, s_r, s_r, s_r)

`fit_block_std_scale(xi, cov, mean=None, offset=None)` chooses the standard-deviation factors
s_t, s_r that minimise the mean Gaussian NLL of the residuals xi - mean (mean = 0 for the
covariance about T_hat) under D cov D, or D cov D + offset where a fixed part is added after
the scaling (the node's failure-model growth); `apply_std_scale(cov, s)` applies them. Covariances of
xi = [rho; phi] in metres and radians; the factors have no unit. numpy and scipy only; the
derivation is in docs/architecture.md.
"""
from __future__ import annotations

import numpy as np


# Calibration factors outside this range mean the covariances are not a scaled version of
# the truth (wrong data set, broken model): refuse rather than ship them.
MIN_STD_SCALE = 1e-2
MAX_STD_SCALE = 1e2
_LOG_BOUNDS = (2.0 * np.log(MIN_STD_SCALE), 2.0 * np.log(MAX_STD_SCALE))  # of the variance factors


class OffsetExceedsErrors(ValueError):
    """The fixed part of the covariance alone is larger than the errors: no factor of the
    scaled part calibrates the sum."""


def apply_std_scale(cov: np.ndarray, std_scale) -> np.ndarray:
    """cov (.., 6, 6) multiplied by s s^T (s: (6,) standard-deviation factors, finite > 0;
    ValueError otherwise)."""
    s = np.asarray(std_scale, dtype=np.float64)
    if s.shape != (6,) or not np.all(np.isfinite(s)) or np.any(s <= 0.0):
        raise ValueError(f"std_scale must be 6 positive finite numbers, got {std_scale}")
    return np.asarray(cov, dtype=np.float64) * (s[:, None] * s[None, :])


def _residual_quadratic_blocks(xi: np.ndarray, cov: np.ndarray, mean: np.ndarray | None):
    xi = np.asarray(xi, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    if xi.ndim != 2 or xi.shape[1] != 6 or len(xi) < 1:
        raise ValueError(f"xi must have shape (n, 6) with n >= 1, got {xi.shape}")
    if cov.shape != (len(xi), 6, 6):
        raise ValueError(f"cov must have shape ({len(xi)}, 6, 6), got {cov.shape}")
    residual = xi if mean is None else xi - np.asarray(mean, dtype=np.float64)
    if residual.shape != xi.shape:
        raise ValueError(f"mean must have shape {xi.shape}, got {np.shape(mean)}")
    if not (np.all(np.isfinite(residual)) and np.all(np.isfinite(cov))):
        raise ValueError("xi, mean and cov must be finite")
    try:
        precision = np.linalg.inv(cov)
    except np.linalg.LinAlgError:
        raise ValueError("a covariance to calibrate is singular") from None
    rt, rr = residual[:, :3], residual[:, 3:]
    q_tt = np.einsum("ni,nij,nj->n", rt, precision[:, :3, :3], rt)
    q_tr = np.einsum("ni,nij,nj->n", rt, precision[:, :3, 3:], rr)
    q_rr = np.einsum("ni,nij,nj->n", rr, precision[:, 3:, 3:], rr)
    return q_tt.mean(), q_tr.mean(), q_rr.mean()


def _offset_nll(xi: np.ndarray, cov: np.ndarray, mean: np.ndarray | None, offset: np.ndarray):
    """The mean NLL (up to a constant) of the residuals under D cov D + offset, as a function
    of (log s_t^2, log s_r^2)."""
    residual = np.asarray(xi, dtype=np.float64) - (0.0 if mean is None else np.asarray(mean, dtype=np.float64))
    cov = np.asarray(cov, dtype=np.float64)
    offset = np.asarray(offset, dtype=np.float64)
    if offset.shape != cov.shape or not np.all(np.isfinite(offset)):
        raise ValueError(f"offset must be finite with shape {cov.shape}, got {offset.shape}")

    def nll(log_ab: np.ndarray) -> float:
        s = np.exp(0.5 * np.array([log_ab[0]] * 3 + [log_ab[1]] * 3))
        total = apply_std_scale(cov, s) + offset
        sign, logdet = np.linalg.slogdet(total)
        if np.any(sign <= 0):
            return np.inf
        quadratic = np.einsum("ni,ni->n", residual, np.linalg.solve(total, residual[..., None])[..., 0])
        return float(0.5 * np.mean(quadratic + logdet))

    return nll


def fit_block_std_scale(xi: np.ndarray, cov: np.ndarray, mean: np.ndarray | None = None,
                        offset: np.ndarray | None = None) -> np.ndarray:
    """The (6,) standard-deviation factors [s_t]*3 + [s_r]*3 that minimise the mean Gaussian
    NLL of `xi - mean` (n, 6) under `cov` (n, 6, 6) scaled as in the module docstring, plus
    `offset` (n, 6, 6, positive semi-definite, not scaled) when given.

    Raises ValueError on bad shapes, non-finite or singular input, or factors outside
    [MIN_STD_SCALE, MAX_STD_SCALE]."""
    from scipy.optimize import minimize  # only when fitting: the node applies factors, never fits
    q_tt, q_tr, q_rr = _residual_quadratic_blocks(xi, cov, mean)

    def nll(log_ab: np.ndarray) -> float:
        log_a, log_b = log_ab
        return float(0.5 * (np.exp(-log_a) * q_tt + 2.0 * np.exp(-0.5 * (log_a + log_b)) * q_tr
                            + np.exp(-log_b) * q_rr) + 1.5 * (log_a + log_b))

    start = np.log([max(q_tt / 3.0, 1e-12), max(q_rr / 3.0, 1e-12)])
    options = {"xatol": 1e-8, "fatol": 1e-12, "maxiter": 2000}
    fit = minimize(nll, start, method="Nelder-Mead", options=options)
    if offset is not None:
        offset_nll = _offset_nll(xi, cov, mean, offset)
        fit = minimize(offset_nll, np.clip(fit.x, *_LOG_BOUNDS), method="L-BFGS-B", bounds=[_LOG_BOUNDS] * 2)
        # A block whose scaled part could shrink to the bound at no cost (1e-6 nats) is
        # covered by the fixed part alone: no factor describes it.
        low = [offset_nll(np.where(np.arange(2) == k, _LOG_BOUNDS[0], fit.x)) - fit.fun < 1e-6 for k in range(2)]
        if any(low):
            block = "translation" if low[0] else "rotation"
            raise OffsetExceedsErrors(f"the fixed part added to the covariance alone exceeds the {block} errors, so no "
                             f"factor of the scaled part calibrates it (it would go below {MIN_STD_SCALE})")
    s_t, s_r = np.exp(0.5 * fit.x)
    for name, value in (("translation", s_t), ("rotation", s_r)):
        if not (np.isfinite(value) and MIN_STD_SCALE <= value <= MAX_STD_SCALE):
            raise ValueError(f"the fitted {name} standard-deviation factor {value:.4g} lies outside "
                             f"[{MIN_STD_SCALE}, {MAX_STD_SCALE}]: the covariances do not describe "
                             "these errors (wrong data set or model?)")
    return np.array([s_t] * 3 + [s_r] * 3)

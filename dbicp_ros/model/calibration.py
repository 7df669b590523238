"""The calibration arithmetic of an exported model's covariances (numpy only).

A calibration is a (6,) vector s of standard-deviation factors of xi = [rho; phi] (no unit);
it scales a covariance (metres and radians) as D cov D with D = diag(s), i.e. cov * s s^T.
The exported network applies its `calibration_std_scale` inside `forward`; the learned
covariance source rescales by `mean_corrected_rescale()` the same way. Fitting the factors
(maximum likelihood, scipy) is dbicp_ros/evaluation/calibration.py's job.
"""
from __future__ import annotations

import numpy as np


def apply_std_scale(cov: np.ndarray, std_scale) -> np.ndarray:
    """cov (.., 6, 6) multiplied by s s^T (s: (6,) standard-deviation factors, finite > 0;
    ValueError otherwise)."""
    s = np.asarray(std_scale, dtype=np.float64)
    if s.shape != (6,) or not np.all(np.isfinite(s)) or np.any(s <= 0.0):
        raise ValueError(f"std_scale must be 6 positive finite numbers, got {std_scale}")
    return np.asarray(cov, dtype=np.float64) * (s[:, None] * s[None, :])

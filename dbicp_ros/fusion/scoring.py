"""Scores of a fused trajectory against the ground truth (poses T_first_sensor, metres,
radians; no alignment: both start at the anchored first pose).

- `ate_m`: RMSE of the position errors over all nodes; `ate_outage_m`: over the nodes
  inside the outages (None without any); `final_error_m`, `max_error_m`.
- `nees`: mean normalised estimation error squared per dof, e_i^T S_i^-1 e_i / 6 with
  e_i = log(T_est_i^-1 T_true_i)^vee [rho; phi] and S_i the marginal covariance of that
  pose (right perturbation), over every node but the anchored first; 1 = consistent,
  > 1 over-confident. `nees_outage`: the same inside the outages.
- `cover95`: share of those nodes with e^T S^-1 e inside the 95 % chi-square(6) bound;
  `cover95_outage` likewise.
"""
from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from dbicp_ros import se3
from dbicp_ros.evaluation.metrics import mahalanobis_squared

CHI2_95_6 = float(chi2.ppf(0.95, 6))


def position_errors(poses: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(M,) distances between the estimated and true positions, metres."""
    return np.linalg.norm(np.asarray(poses)[:, :3, 3] - np.asarray(truth)[:, :3, 3], axis=1)


def pose_nees(poses: np.ndarray, covs: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(M,) e^T S^-1 e of each pose (6 dof; module docstring)."""
    return mahalanobis_squared(se3.xi_error(poses, truth), covs)


def _rmse(errors: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(errors ** 2))) if errors.size else None


def _mean(values: np.ndarray) -> float | None:
    return float(np.mean(values)) if values.size else None


def position_scores(poses: np.ndarray, truth: np.ndarray, in_outage: np.ndarray) -> dict:
    """ate_m, ate_outage_m, final_error_m, max_error_m (module docstring)."""
    errors = position_errors(poses, truth)
    return {"ate_m": _rmse(errors), "ate_outage_m": _rmse(errors[in_outage]),
            "final_error_m": float(errors[-1]), "max_error_m": float(errors.max())}


def solution_scores(poses: np.ndarray, covs: np.ndarray, truth: np.ndarray, in_outage: np.ndarray) -> dict:
    """The position scores and nees, nees_outage, cover95, cover95_outage, n, n_outage."""
    scored = np.ones(len(poses), dtype=bool)
    scored[0] = False  # the anchored first pose
    d2 = pose_nees(poses[scored], covs[scored], truth[scored])
    outage = in_outage[scored]
    return {**position_scores(poses, truth, in_outage),
            "nees": _mean(d2 / 6.0), "nees_outage": _mean(d2[outage] / 6.0),
            "cover95": _mean((d2 <= CHI2_95_6).astype(float)),
            "cover95_outage": _mean((d2[outage] <= CHI2_95_6).astype(float)),
            "n": int(len(poses)), "n_outage": int(np.sum(in_outage))}

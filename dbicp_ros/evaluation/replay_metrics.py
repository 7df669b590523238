"""The metrics of a replay (`metrics.json` rows): per covariance method, from the project's
metrics module (dbicp_ros.evaluation.metrics), and along the trajectory, with ATE / RPE from
`evo` (the standard odometry evaluation package).

Inputs are the pairs of a replay (dbicp_ros.pipeline.PairRecord): errors xi (N, 6) =
log(T_hat^-1 T)^vee [rho; phi] (m, rad; right perturbation, frame of the reading scan) and,
per method, covariances (N, 6, 6) of that xi; `constant-fit` is the best constant
covariance fitted on the replayed errors, the reference a per-pair covariance must beat.
Trajectory metrics compound the base-frame motions to 4th order against the ground truth.
Row keys (the schema of metrics.json): docs/replay.md and docs/architecture.md.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from dbicp_ros import se3
from dbicp_ros.evaluation import metrics

CONSTANT_FIT = "constant-fit"
# A registration whose error exceeds either bound failed (metres, degrees).
FAILURE_THRESHOLD = (0.3, 3.0)
# A failed pair is flagged by a method whose per-pair D_M (sqrt(d^2 / 6)) is at most this.
FLAG_DM = 2.0
NEES_WINDOWS = (1, 10, 50)
ROW_KEYS = ("nne_t", "nne_r", "dm_t", "dm_r", "dm_6", "cover95", "cover95_t", "cover95_r",
            "cover99", "nll", "anees", "n")
_FROM_EVALUATE = {"nne_t": "nne_t", "nne_r": "nne_r", "dm_t": "dm_t", "dm_r": "dm_r", "dm_6": "dm_full",
                  "cover95": "coverage95_full", "cover95_t": "coverage95_t", "cover95_r": "coverage95_r",
                  "cover99": "coverage99_full", "nll": "nll", "n": "n"}


def method_row(xi: np.ndarray, cov: np.ndarray) -> dict:
    """One metrics.json row of errors xi (N, 6) under covariances cov (N, 6, 6) or (6, 6)."""
    full = metrics.evaluate(xi, cov)
    row = {key: full[source] for key, source in _FROM_EVALUATE.items()}
    row["anees"] = metrics.anees(xi, cov)
    row["anees_band95"] = list(metrics.anees_band(len(xi), 6, 0.95))
    return {**{key: row[key] for key in ROW_KEYS}, "anees_band95": row["anees_band95"]}


def method_rows(xi: np.ndarray, covs: Mapping[str, np.ndarray]) -> tuple[dict[str, dict], np.ndarray | None]:
    """Rows of every method plus `constant-fit` (when there are >= 6 pairs spanning 6 dof),
    and the fitted constant covariance (or None)."""
    rows = {method: method_row(xi, cov) for method, cov in covs.items()}
    fitted = fitted_constant(xi)
    if fitted is not None:
        rows[CONSTANT_FIT] = method_row(xi, fitted)
    return rows, fitted


def failed_pairs(xi: np.ndarray, threshold: tuple[float, float] = FAILURE_THRESHOLD) -> np.ndarray:
    """(N,) bool: the pairs whose error xi (N, 6) [rho; phi] exceeds threshold[0] metres in
    translation or threshold[1] degrees in rotation (norms of the blocks)."""
    xi = np.asarray(xi, dtype=float)
    return ((np.linalg.norm(xi[:, :3], axis=1) > threshold[0])
            | (np.degrees(np.linalg.norm(xi[:, 3:], axis=1)) > threshold[1]))


def failure_summary(xi: np.ndarray, covs: Mapping[str, np.ndarray], indices: Sequence[int],
                    threshold: tuple[float, float] = FAILURE_THRESHOLD) -> dict:
    """The `failures` object of metrics.json: the threshold, how many pairs failed and which
    (the reading scan's index), and per method the rows of the failed and of the good pairs
    apart (method_row; None where a group is empty) with, over the failed pairs, the
    per-pair D_M (median, max) and how many the method flagged (per-pair D_M <= FLAG_DM)."""
    failed = failed_pairs(xi, threshold)
    indices = np.asarray(indices)
    by_method = {}
    for method, cov in covs.items():
        cov = np.broadcast_to(np.asarray(cov, float), (len(xi), 6, 6))
        entry = {"failed": method_row(xi[failed], cov[failed]) if failed.any() else None,
                 "good": method_row(xi[~failed], cov[~failed]) if (~failed).any() else None}
        if failed.any():
            dm = np.sqrt(metrics.mahalanobis_squared(xi[failed], cov[failed]) / 6.0)
            entry.update(failed_dm_median=float(np.median(dm)), failed_dm_max=float(dm.max()),
                         flagged=int(np.sum(dm <= FLAG_DM)))
        by_method[method] = entry
    return {"threshold_m": float(threshold[0]), "threshold_deg": float(threshold[1]),
            "count": int(failed.sum()), "pairs": int(len(xi)), "indices": indices[failed].tolist(),
            "flag_dm": FLAG_DM, "methods": by_method}


def fitted_constant(xi: np.ndarray) -> np.ndarray | None:
    """The `constant-fit` covariance (6, 6) of errors xi (N, 6) (metrics.fit_constant_covariance),
    None for fewer than 6 pairs or errors that do not span 6 dof."""
    try:
        return metrics.fit_constant_covariance(xi)
    except ValueError:
        return None


def ground_truth_base_motions(T_gts: Sequence[np.ndarray], T_base_sensor: np.ndarray) -> np.ndarray:
    """Ground-truth sensor motions (reading -> reference) as base_link motions:
    T_bs T T_bs^-1, (N, 4, 4)."""
    T_bs = np.asarray(T_base_sensor, dtype=float)
    T_sb = se3.inverse(T_bs)
    return np.stack([T_bs @ np.asarray(T, float) @ T_sb for T in T_gts])


def chain(T_rels: Sequence[np.ndarray]) -> np.ndarray:
    """(N + 1, 4, 4) poses from identity through the products of the relative motions."""
    poses = [np.eye(4)]
    for T in T_rels:
        poses.append(poses[-1] @ np.asarray(T, float))
    return np.stack(poses)


def evo_errors(stamps: np.ndarray, estimate: np.ndarray, ground_truth: np.ndarray) -> dict[str, float]:
    """evo's APE translation RMSE (no alignment; both trajectories as given, which start at
    the same pose) and RPE translation RMSE between consecutive poses, metres."""
    from evo.core import metrics as evo_metrics
    from evo.core.trajectory import PoseTrajectory3D

    stamps = np.asarray(stamps, dtype=float)
    reference = PoseTrajectory3D(poses_se3=list(np.asarray(ground_truth, float)), timestamps=stamps)
    estimated = PoseTrajectory3D(poses_se3=list(np.asarray(estimate, float)), timestamps=stamps)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((reference, estimated))
    rpe = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, delta=1,
                          delta_unit=evo_metrics.Unit.frames, all_pairs=False)
    rpe.process_data((reference, estimated))
    return {"ate_m": float(ape.get_statistic(evo_metrics.StatisticsType.rmse)),
            "rpe_m": float(rpe.get_statistic(evo_metrics.StatisticsType.rmse))}


def trajectory_rows(stamps: np.ndarray, T_rel_base: Sequence[np.ndarray], T_gt_base: Sequence[np.ndarray],
                    covs_base: Mapping[str, np.ndarray], order: int = 4) -> tuple[dict[str, dict], dict]:
    """The `trajectory` object of each method, and the shared trajectory data
    ({"stamps", "estimate", "ground_truth"} (N + 1 poses from the first scan), "path_m",
    "ate_m", "rpe_m", "dm": method -> per-step D_M arrays of trajectory_mahalanobis).

    stamps (N + 1,): the first scan's stamp, then each pair's reading stamp; T_rel_base,
    T_gt_base (N, 4, 4): estimated and true base motions; covs_base: method -> (N, 6, 6)
    covariances of the base motions (right perturbation, base frame)."""
    estimate, truth = chain(T_rel_base), chain(T_gt_base)
    steps = np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1)
    path_m = float(np.sum(steps))
    final_error_m = float(np.linalg.norm(estimate[-1, :3, 3] - truth[-1, :3, 3]))
    errors = evo_errors(stamps, estimate, truth)
    drift = 100.0 * final_error_m / path_m if path_m > 0.0 else None
    rows, per_step = {}, {}
    for method, covs in covs_base.items():
        shared_row = {"drift_pct": drift, **errors, "final_error_m": final_error_m, "path_m": path_m}
        try:
            dm = metrics.trajectory_mahalanobis(list(T_rel_base), list(covs), list(T_gt_base), order=order)
            nees = {}
            for window in NEES_WINDOWS:
                values = metrics.relative_pose_nees(list(T_rel_base), list(covs), list(T_gt_base), window, order)
                nees[f"nees_window_{window}"] = float(np.mean(values)) if values.size else None
        except (ValueError, np.linalg.LinAlgError) as error:
            # Scoring never loses a replay: the metric that cannot be computed says why.
            rows[method] = {"error": f"the compounded covariance cannot be scored: {error}", **shared_row}
            continue
        per_step[method] = dm
        rows[method] = {
            "dm_t": float(dm["translation"][-1]), "dm_r": float(dm["rotation"][-1]),
            "dm_t_path": float(np.sqrt(np.mean(dm["translation"] ** 2))),
            "dm_r_path": float(np.sqrt(np.mean(dm["rotation"] ** 2))),
            **nees, "drift_pct": drift, **errors, "final_error_m": final_error_m, "path_m": path_m,
        }
    shared = {"stamps": np.asarray(stamps, float), "estimate": estimate, "ground_truth": truth,
              "path_m": path_m, "dm": per_step, **errors}
    return rows, shared


def base_frame_covariances(covs: np.ndarray, T_base_sensor: np.ndarray) -> np.ndarray:
    """Covariances of sensor-frame xi (N, 6, 6) mapped to the base frame: Ad cov Ad^T with
    Ad = Ad(T_base_sensor) (what LidarOdometry does before compounding)."""
    Ad = se3.adjoint(np.asarray(T_base_sensor, float))
    return np.einsum("ij,njk,lk->nil", Ad, np.asarray(covs, float), Ad)

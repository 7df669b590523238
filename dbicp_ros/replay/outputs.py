"""The files of a replay folder, each written atomically (temporary file in the same folder,
then renamed), only under the output folder: metrics.json (method -> row, meta),
per_pair.csv (one line per registered pair: indices, stamp, xi, per method the standard
deviations of xi and D_M, ICP diagnostics, the model's epistemic shares), estimate.tum and
ground_truth.tum (base_link trajectories, TUM), and pairs.npz (what `dbicp fuse` reads:
per scan the ground-truth sensor pose, per pair T_hat, T_gt, xi = log(T_hat^-1 T_gt)^vee
[rho; phi] and every method's covariance of xi, m and rad; with the outcome model on, the
prior's spread that each failure covariance grew from). The schema of each is in
docs/replay.md ("Outputs").
"""
from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Sequence

import numpy as np

from dbicp_ros.covariance.estimate import epistemic_shares
from dbicp_ros.files import atomic_write, atomic_write_json, atomic_write_text
from dbicp_ros.pipeline import PairRecord
from dbicp_ros.readers.pose_files import write_tum_poses

COMPONENTS = ("x", "y", "z", "roll", "pitch", "yaw")


def write_text(path: Path, text: str) -> None:
    """`text` to `path`, atomically."""
    atomic_write_text(path, text)


def write_json(path: Path, document: dict) -> None:
    """`document` as indented JSON (NaN written as null), atomically."""
    atomic_write_json(path, document)


def record_epistemic_shares(records: Sequence[PairRecord]) -> np.ndarray | None:
    """(N, 2) epistemic shares [translation, rotation] of the model's covariance of each
    record (covariance.estimate.epistemic_shares), None when the records hold no model parts."""
    if not records or any(r.cov_aleatoric is None or r.cov_epistemic is None for r in records):
        return None
    return epistemic_shares(np.stack([r.cov_aleatoric for r in records]),
                            np.stack([r.cov_epistemic for r in records]))


def epistemic_share_summary(records: Sequence[PairRecord], threshold: float) -> dict | None:
    """Median, 95th percentile and maximum of the records' epistemic shares per block and
    how many pairs exceed `threshold` (the node's epistemic_share_warn) in either; None
    without model parts."""
    shares = record_epistemic_shares(records)
    if shares is None:
        return None
    summary: dict = {"threshold": float(threshold),
                     "pairs_above_threshold": int(np.sum(np.any(shares > threshold, axis=1)))}
    for column, block in enumerate(("translation", "rotation")):
        values = shares[:, column]
        summary[block] = {"median": float(np.median(values)), "p95": float(np.percentile(values, 95)),
                          "max": float(values.max())}
    return summary


def per_pair_csv(records: Sequence[PairRecord], methods: Sequence[str]) -> str:
    """The text of per_pair.csv (see the module docstring)."""
    from dbicp_ros.evaluation.metrics import mahalanobis_squared

    shares = record_epistemic_shares(records)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    header = ["index", "reference_index", "stamp_s", "guess"]
    header += [f"xi_{c}" for c in COMPONENTS]
    for method in methods:
        header += [f"{method}_std_{c}" for c in COMPONENTS] + [f"{method}_dm"]
    header += ["icp_fitness", "icp_inlier_rmse_m", "icp_iterations", "icp_converged"]
    header += ["hypothesis", "hypotheses_tried", "suspect", "fitness_ratio", "rmse_ratio", "disagreement_m",
               "disagreement_rad", "published", "failure_probability"]
    if shares is not None:
        header += ["model_epistemic_share_t", "model_epistemic_share_r"]
    writer.writerow(header)
    for k, record in enumerate(records):
        row = [record.index, record.reference_index, f"{record.stamp:.9f}", record.guess]
        row += [""] * 6 if record.xi is None else [f"{v:.9g}" for v in record.xi]
        for method in methods:
            cov = record.covs[method]
            row += [f"{v:.9g}" for v in np.sqrt(np.diag(cov))]
            if record.xi is None:
                row.append("")
            else:
                row.append(f"{np.sqrt(mahalanobis_squared(record.xi[None], cov[None])[0] / 6.0):.6g}")
        row += [f"{record.fitness:.6f}", f"{record.inlier_rmse:.6g}", record.iterations, int(record.converged)]
        h = record.hypothesis
        row += (["", "", "", "", "", "", ""] if h is None else
                [h.chosen, h.tried, int(h.suspect), f"{h.fitness_ratio:.6g}", f"{h.rmse_ratio:.6g}",
                 f"{h.disagreement_m:.6g}", f"{h.disagreement_rad:.6g}"])
        row += [record.published, f"{record.failure_probability:.6g}"]
        if shares is not None:
            row += [f"{v:.6g}" for v in shares[k]]
        writer.writerow(row)
    return buffer.getvalue()


def pairs_arrays(records: Sequence[PairRecord], methods: Sequence[str], scan_truth: dict,
                 T_base_sensor: np.ndarray) -> dict[str, np.ndarray]:
    """The arrays of pairs.npz (see the module docstring) of records that all have ground
    truth; `scan_truth` is the replay's {"scan_index", "stamp", "T_world_sensor"}."""
    from dbicp_ros.evaluation.replay_metrics import CONSTANT_FIT, fitted_constant

    xi = np.stack([r.xi for r in records]).astype(float)
    covs = {m: np.stack([r.covs[m] for r in records]).astype(float) for m in methods}
    fitted = fitted_constant(xi)
    if fitted is not None:
        covs[CONSTANT_FIT] = np.broadcast_to(fitted, (len(records), 6, 6)).copy()
    arrays = {
        "scan_index": np.asarray(scan_truth["scan_index"], dtype=np.int64),
        "scan_stamp": np.asarray(scan_truth["stamp"], dtype=float),
        "scan_T_world_sensor": np.asarray(scan_truth["T_world_sensor"], dtype=float),
        "index": np.array([r.index for r in records], dtype=np.int64),
        "reference_index": np.array([r.reference_index for r in records], dtype=np.int64),
        "stamp": np.array([r.stamp for r in records], dtype=float),
        "T_hat": np.stack([r.T_hat for r in records]).astype(float),
        "T_gt": np.stack([r.T_gt for r in records]).astype(float),
        "xi": xi,
        "converged": np.array([r.converged for r in records], dtype=bool),
        "fitness": np.array([r.fitness for r in records], dtype=float),
        "methods": np.array(list(covs), dtype=str),
        "T_base_sensor": np.asarray(T_base_sensor, dtype=float),
    }
    arrays.update({f"cov_{m}": c for m, c in covs.items()})
    if all(r.prior_spread is not None for r in records):
        arrays["prior_spread"] = np.stack([r.prior_spread for r in records]).astype(float)
    return arrays


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """`arrays` as a compressed .npz, atomically."""
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            np.savez_compressed(handle, **arrays)

    atomic_write(Path(path), write)


def write_tum(path: Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    """A TUM trajectory file, atomically (readers.pose_files.write_tum_poses)."""
    path = Path(path)
    atomic_write(path, lambda tmp: write_tum_poses(tmp, stamps, poses))

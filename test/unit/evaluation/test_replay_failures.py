"""The replay's failure accounting (metrics.json `failures`) and scoring that never loses a
replay: compounded covariances stay positive semidefinite, and a trajectory metric that
cannot be computed is reported with its reason."""
from __future__ import annotations

import numpy as np
import pytest

from dbicp_ros import se3
from dbicp_ros.evaluation import replay_metrics
from dbicp_ros.evaluation.replay_report import failures_table, method_names


def errors_with_failures(rng, n=60):
    """Errors of n pairs drawn from N(0, diag(sigma^2)); pairs 5 and 40 failed (0.5 m and 5 deg)."""
    sigma = np.array([0.02, 0.02, 0.01, 0.002, 0.002, 0.004])
    xi = rng.normal(size=(n, 6)) * sigma
    xi[5, 0] = 0.5
    xi[40, 5] = np.radians(5.0)
    return xi, np.diag(sigma ** 2)


def test_failed_pairs_follow_the_threshold():
    xi = np.zeros((4, 6))
    xi[1, 1] = 0.31
    xi[2, 3] = np.radians(3.1)
    xi[3, :3] = 0.17  # norm 0.294 m: below 0.3
    assert replay_metrics.failed_pairs(xi).tolist() == [False, True, True, False]
    assert replay_metrics.failed_pairs(xi, (0.2, 5.0)).tolist() == [False, True, False, True]


def test_failure_summary_scores_failed_and_good_pairs_apart():
    rng = np.random.default_rng(3)
    xi, cov_true = errors_with_failures(rng)
    indices = np.arange(100, 100 + len(xi))
    wide = cov_true.copy()
    wide[0, 0] = wide[5, 5] = 1.0  # a method whose spread covers both failures
    summary = replay_metrics.failure_summary(xi, {"true": cov_true, "wide": np.broadcast_to(wide, (len(xi), 6, 6))},
                                             indices)
    assert summary["count"] == 2 and summary["indices"] == [105, 140] and summary["pairs"] == len(xi)
    true, wide_row = summary["methods"]["true"], summary["methods"]["wide"]
    assert true["flagged"] == 0 and true["failed_dm_median"] > 5.0
    assert wide_row["flagged"] == 2 and wide_row["failed_dm_max"] <= replay_metrics.FLAG_DM
    assert true["good"]["n"] == len(xi) - 2 and true["failed"]["n"] == 2
    assert 0.8 < true["good"]["dm_t"] < 1.2  # the good pairs are calibrated under the true covariance
    text = failures_table({"failures": summary})
    assert "2 of 60 pairs failed" in text and "scans 105, 140" in text and "| wide |" in text
    assert method_names({"model": {}, "failures": summary, "meta": {}}) == ["model"]


def test_no_failure_leaves_the_failed_rows_empty():
    xi = np.random.default_rng(1).normal(size=(20, 6)) * 0.01
    summary = replay_metrics.failure_summary(xi, {"c": np.eye(6) * 1e-4}, range(20))
    assert summary["count"] == 0 and summary["indices"] == []
    assert summary["methods"]["c"]["failed"] is None and "flagged" not in summary["methods"]["c"]


def wide_rotation_steps(n=6):
    """A chain whose per-step covariance is wide in rotation (about 1 rad): 4th-order
    compounding of it leaves the accumulated covariance indefinite."""
    rng = np.random.default_rng(1)
    sigma = np.array([0.17, 0.0088, 0.0014, 0.0011, 0.70, 1.57])
    A = rng.normal(size=(6, 6)) * sigma
    cov = A @ A.T
    T = se3.exp(rng.normal(size=6) * [2, 2, 2, 1, 1, 1])
    return [T] * n, [cov] * n


def test_compounding_wide_covariances_stays_positive_semidefinite():
    T_rels, covs = wide_rotation_steps()
    with pytest.raises(ValueError, match="positive semidefinite"):  # step by step, without projection
        T_acc, cov_acc = T_rels[0], covs[0]
        for T, cov in zip(T_rels[1:], covs[1:]):
            T_acc, cov_acc = se3.compose_uncertain(T_acc, cov_acc, T, cov, order=4)
    chain = se3.compose_uncertain_chain(list(zip(T_rels, covs)), order=4)
    assert len(chain) == len(T_rels)
    for _, cov in chain:
        assert np.allclose(cov, cov.T)
        np.linalg.cholesky(cov)  # positive definite


def test_nearest_psd_is_the_identity_on_a_covariance_and_clips_negative_eigenvalues():
    cov = np.diag([4.0, 1.0, 0.25])
    assert np.array_equal(se3.nearest_psd(cov), cov)
    rotation = se3.exp_so3(np.array([0.3, -0.2, 0.5]))
    indefinite = rotation @ np.diag([2.0, 0.5, -0.1]) @ rotation.T
    projected = se3.nearest_psd(indefinite)
    assert np.allclose(np.linalg.eigvalsh(projected), [0.0, 0.5, 2.0], atol=1e-11)
    assert np.linalg.eigvalsh(projected)[0] > 0.0


def test_trajectory_scoring_of_the_failing_case_reports_instead_of_raising():
    T_rels, covs = wide_rotation_steps()
    T_gts = [T @ se3.exp(np.full(6, 0.01)) for T in T_rels]
    stamps = np.arange(len(T_rels) + 1, dtype=float)
    rows, shared = replay_metrics.trajectory_rows(stamps, T_rels, T_gts, {"wide": np.stack(covs)})
    row = rows["wide"]
    assert "error" not in row and np.isfinite(row["dm_t"]) and row["path_m"] > 0.0
    # A covariance that is not one at all (NaN) is reported as such, with the shared numbers.
    broken = np.stack(covs).copy()
    broken[2] = np.nan
    rows, _ = replay_metrics.trajectory_rows(stamps, T_rels, T_gts, {"broken": broken})
    assert "cannot be scored" in rows["broken"]["error"] and rows["broken"]["path_m"] == row["path_m"]

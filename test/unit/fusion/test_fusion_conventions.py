"""Our registration tangent [rho; phi] against GTSAM's Pose3 tangent [omega; v]: the
conversion of dbicp_ros.fusion.conventions, pinned per sample (GTSAM's own between-factor
error against our se3.xi_error) and by an independent sampled comparison (errors drawn in
our convention, GTSAM's errors' sample covariance against the blocks written out by hand),
and the marginal covariances the graph returns read back in our convention."""
from __future__ import annotations

import numpy as np
import pytest

from dbicp_ros import se3
from dbicp_ros.evaluation.metrics import mahalanobis_squared
from dbicp_ros.fusion import conventions
from dbicp_ros.fusion.graph import Edges, GraphSettings, between_factor, key, solve_batch, solve_isam2

gtsam = pytest.importorskip("gtsam")


def spd(rng, scale=(0.05, 0.05, 0.05, 0.01, 0.01, 0.01)) -> np.ndarray:
    A = rng.normal(size=(6, 6)) * 0.5 + np.eye(6)
    L = np.diag(scale) @ A
    return L @ L.T


def test_the_permutation_swaps_the_blocks_and_is_its_own_inverse():
    rng = np.random.default_rng(1)
    cov = spd(rng)
    g = conventions.to_gtsam_covariance(cov)
    np.testing.assert_array_equal(g[:3, :3], cov[3:, 3:])  # rotation first in GTSAM
    np.testing.assert_array_equal(g[3:, 3:], cov[:3, :3])
    np.testing.assert_array_equal(g[:3, 3:], cov[3:, :3])
    np.testing.assert_array_equal(conventions.from_gtsam_covariance(g), cov)
    xi = rng.normal(size=6)
    np.testing.assert_array_equal(conventions.to_gtsam_tangent(xi), np.r_[xi[3:], xi[:3]])
    np.testing.assert_array_equal(conventions.from_gtsam_tangent(conventions.to_gtsam_tangent(xi)), xi)
    batch = np.stack([cov, 2 * cov])
    np.testing.assert_array_equal(conventions.to_gtsam_covariance(batch)[1], 2 * g)


def test_between_factor_error_is_our_xi_reordered_and_its_whitened_norm_our_mahalanobis():
    rng = np.random.default_rng(2)
    for _ in range(20):
        X_ref = se3.exp(rng.normal(size=6))
        T_hat = se3.exp(rng.normal(size=6) * 0.5)
        xi = rng.normal(size=6) * 0.3
        T = T_hat @ se3.exp(xi)  # right perturbation: T = T_hat exp(xi)
        cov = spd(rng)
        factor = between_factor(0, 1, T_hat, cov)
        values = gtsam.Values()
        values.insert(key(0), gtsam.Pose3(X_ref))
        values.insert(key(1), gtsam.Pose3(X_ref @ T))
        error = factor.unwhitenedError(values)
        np.testing.assert_allclose(error[:3], xi[3:], atol=1e-9)  # rotation first
        np.testing.assert_allclose(error[3:], xi[:3], atol=1e-9)
        np.testing.assert_allclose(conventions.from_gtsam_tangent(error), se3.xi_error(T_hat, T), atol=1e-9)
        whitened = factor.whitenedError(values)
        assert float(whitened @ whitened) == pytest.approx(float(mahalanobis_squared(xi[None], cov[None])[0]),
                                                            rel=1e-8)


def test_sampled_errors_in_our_convention_have_the_converted_covariance_in_gtsam():
    """Independent check: draw xi ~ N(0, cov) in [rho; phi] with our exp map, let GTSAM take
    the tangent of T_hat^-1 T (Pose3.localCoordinates), compare its sample covariance with
    the blocks of cov written out by hand."""
    rng = np.random.default_rng(3)
    cov = spd(rng, scale=(0.2, 0.1, 0.05, 0.05, 0.02, 0.08))
    T_hat = gtsam.Pose3(se3.exp(np.array([1.0, -2.0, 0.3, 0.2, -0.1, 1.2])))
    xi = rng.multivariate_normal(np.zeros(6), cov, size=20000)
    T = T_hat.matrix()[None] @ se3.exp(xi)
    d = np.stack([T_hat.localCoordinates(gtsam.Pose3(M)) for M in T])
    sample = np.cov(d.T)
    expected = np.block([[cov[3:, 3:], cov[3:, :3]], [cov[:3, 3:], cov[:3, :3]]])
    scale = np.sqrt(np.outer(np.diag(expected), np.diag(expected)))
    assert np.max(np.abs(sample - expected) / scale) < 0.05  # correlation-scale error of 20000 draws
    np.testing.assert_allclose(expected, conventions.to_gtsam_covariance(cov))


def test_marginal_of_a_pose_after_one_edge_is_that_edges_covariance_in_our_convention():
    rng = np.random.default_rng(4)
    cov = spd(rng)
    T_hat = se3.exp(np.array([2.0, 0.5, -0.1, 0.1, 0.05, 0.4]))
    edges = Edges(reference=np.array([0]), reading=np.array([1]), T_rel=T_hat[None], cov=cov[None])
    settings = GraphSettings(anchor_std_m=1e-7, anchor_std_rad=1e-7)
    batch = solve_batch(2, edges, None, settings)
    online, _ = solve_isam2(2, edges, None, settings)
    for solution in (batch, online):
        np.testing.assert_allclose(solution.poses[1], T_hat, atol=1e-12)
        np.testing.assert_allclose(solution.covs[1], cov, rtol=1e-5, atol=1e-12)
        assert np.max(solution.covs[0]) < 1e-12

"""Tests of the analytic covariances of xi = [rho; phi]: Hessian, Censi, constant."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dbicp_ros import se3
from dbicp_ros.covariance import analytic
from dbicp_ros.registration import (ICPConfig, PreparedScan, RegistrationResult, point_to_plane_jacobian,
                                    point_to_plane_residuals, prepare_scan, register)
from structured_scene import Rectangle, Scene, corridor_scene, pose, room_scene, scan_pair

CONFIG = ICPConfig()
T_WORLD_I = pose(z=1.5)
T_WORLD_J = pose(x=1.0, z=1.5, yaw=np.radians(3.0))


def _moved(scan: PreparedScan, T: np.ndarray) -> PreparedScan:
    """The same samples expressed in another frame: points and normals mapped by T."""
    return PreparedScan(scan.points @ T[:3, :3].T + T[:3, 3], scan.normals @ T[:3, :3].T,
                        scan.indices, scan.num_cropped)


def _with_noise(scan: PreparedScan, noise: np.ndarray) -> PreparedScan:
    return PreparedScan(scan.points + noise, scan.normals, scan.indices, scan.num_cropped)


@pytest.fixture(scope="module")
def shared_geometry():
    """Censi's setting: one set of noise-free samples seen from two poses (exact normals
    from a dense noise-free cloud); each trial adds fresh noise to both. Returns
    (reference, reading, T)."""
    world = room_scene().sample(40_000, np.random.default_rng(0))
    T_i_world = se3.inverse(T_WORLD_I)
    reference = prepare_scan(world @ T_i_world[:3, :3].T + T_i_world[:3, 3], CONFIG, 1)
    T = se3.inverse(T_WORLD_I) @ T_WORLD_J
    return reference, _moved(reference, se3.inverse(T)), T


@pytest.fixture(scope="module")
def room_result():
    points_i, points_j, T = scan_pair(room_scene(), T_WORLD_I, T_WORLD_J, 40_000, 0.01, seed=5)
    result = register(prepare_scan(points_j, CONFIG, 1), prepare_scan(points_i, CONFIG, 2), T, CONFIG)
    return result


def _assert_spd(cov: np.ndarray) -> None:
    assert cov.shape == (6, 6) and np.isfinite(cov).all()
    np.testing.assert_array_equal(cov, cov.T)
    np.linalg.cholesky(cov)


def test_covariances_are_symmetric_positive_definite(room_result):
    for cov in (analytic.hessian_covariance(room_result),
                analytic.censi_covariance(room_result, 0.01),
                analytic.constant_covariance([0.02, 0.02, 0.02, 0.002, 0.002, 0.002])):
        _assert_spd(cov)


def test_hessian_is_residual_variance_times_inverse_information(room_result):
    expected = room_result.residual_variance * np.linalg.inv(room_result.information)
    np.testing.assert_allclose(analytic.hessian_covariance(room_result), expected, rtol=1e-9)


def test_constant_covariance_and_its_validation():
    std = np.array([0.1, 0.2, 0.3, 0.01, 0.02, 0.03])
    np.testing.assert_allclose(analytic.constant_covariance(std), np.diag(std ** 2))
    for bad in ([0.1] * 5, [0.1] * 5 + [0.0], [0.1] * 5 + [np.nan]):
        with pytest.raises(ValueError, match="std"):
            analytic.constant_covariance(bad)


def test_censi_rejects_bad_noise(room_result):
    for bad in (0.0, -0.01, np.inf):
        with pytest.raises(ValueError, match="sensor_noise_std"):
            analytic.censi_covariance(room_result, bad)


def test_hessian_covariance_scales_with_the_noise_variance(shared_geometry):
    reference, reading, T = shared_geometry
    rng = np.random.default_rng(3)
    unit_reference, unit_reading = rng.normal(size=reference.points.shape), rng.normal(size=reading.points.shape)
    traces = []
    for sigma in (0.01, 0.02):
        result = register(_with_noise(reading, sigma * unit_reading),
                          _with_noise(reference, sigma * unit_reference), T, CONFIG)
        assert result.residual_variance == pytest.approx(2 * sigma ** 2, rel=0.1)
        traces.append(np.trace(analytic.hessian_covariance(result)))
    assert 3.5 < traces[1] / traces[0] < 4.5


def test_censi_matches_monte_carlo(shared_geometry):
    """Fresh isotropic noise (sigma = 2 cm) on the same geometry, 200 registrations: the
    empirical covariance of xi and Censi's agree (measured trace ratios 0.92 to 1.08)."""
    reference, reading, T = shared_geometry
    sigma, rng = 0.02, np.random.default_rng(4)
    xis, censi = [], []
    for _ in range(200):
        result = register(_with_noise(reading, rng.normal(0.0, sigma, reading.points.shape)),
                          _with_noise(reference, rng.normal(0.0, sigma, reference.points.shape)), T, CONFIG)
        xis.append(se3.xi_error(result.T_hat, T))
        censi.append(analytic.censi_covariance(result, sigma))
    empirical, predicted = np.cov(np.array(xis).T), np.mean(censi, axis=0)
    for block in (slice(0, 3), slice(3, 6)):
        ratio = np.trace(empirical[block, block]) / np.trace(predicted[block, block])
        assert 0.5 < ratio < 2.0, ratio


def test_censi_matches_numerical_derivatives():
    """Censi's cross term d2J/dz dxi against nested central differences of
    J(xi, z) = sum_k (n_k . (T_hat exp(xi) p_k - q_k))^2, at a point that is not a minimum
    (so the r_k dJ_k/dp_k term matters)."""
    rng = np.random.default_rng(6)
    count = 15
    T_hat = pose(x=0.3, y=-0.2, z=0.1, yaw=0.4, pitch=0.1, roll=-0.2)
    p = rng.uniform(-5, 5, (count, 3))
    n = rng.normal(size=(count, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    q = p @ T_hat[:3, :3].T + T_hat[:3, 3] + rng.normal(0, 0.05, (count, 3))
    result = _result(T_hat, p, q, n)
    h = 1e-5
    perturbations = [(se3.exp(h * e), se3.exp(-h * e)) for e in np.eye(6)]

    def gradient(p, q):
        def cost(T):
            return float(np.sum(point_to_plane_residuals(T, p, q, n) ** 2))
        return np.array([(cost(T_hat @ plus) - cost(T_hat @ minus)) / (2 * h) for plus, minus in perturbations])

    columns = []
    for points in ("p", "q"):
        for k in range(count):
            for axis in range(3):
                shifted = {name: value.copy() for name, value in (("p", p), ("q", q))}
                shifted[points][k, axis] += h
                plus = gradient(shifted["p"], shifted["q"])
                shifted[points][k, axis] -= 2 * h
                minus = gradient(shifted["p"], shifted["q"])
                columns.append((plus - minus) / (2 * h))
    cross = np.column_stack(columns)
    sigma = 0.03
    hessian_inverse = np.linalg.inv(2 * result.information)
    expected = hessian_inverse @ (sigma ** 2 * cross @ cross.T) @ hessian_inverse
    np.testing.assert_allclose(analytic.censi_covariance(result, sigma), expected,
                               rtol=1e-4, atol=1e-6 * np.abs(expected).max())


def test_corridor_is_uncertain_along_its_axis():
    points_i, points_j, T = scan_pair(corridor_scene(), pose(z=1.0), pose(x=0.5, z=1.0), 30_000, 0.005, seed=2)
    result = register(prepare_scan(points_j, CONFIG, 0), prepare_scan(points_i, CONFIG, 1), T, CONFIG)
    for cov in (analytic.hessian_covariance(result), analytic.censi_covariance(result, 0.005)):
        _assert_spd(cov)
        assert cov[0, 0] > 50 * cov[1, 1]
        assert cov[0, 0] > 50 * cov[2, 2]
    assert analytic.information_condition_number(result.information) > 1e4


def test_exactly_degenerate_information_is_regularised():
    """Floor and walls with exact normals: x is not constrained at all (zero information);
    the covariances stay finite and SPD, with a huge x variance."""
    rng = np.random.default_rng(7)
    scene = Scene((Rectangle((-50, -2, -1), (100, 0, 0), (0, 4, 0)),
                   Rectangle((-50, -2, -1), (100, 0, 0), (0, 0, 3)),
                   Rectangle((-50, 2, -1), (100, 0, 0), (0, 0, 3))))
    p = scene.sample(600, rng)
    n = np.zeros_like(p)
    n[np.isclose(p[:, 2], -1.0), 2] = 1.0
    n[np.isclose(p[:, 1], -2.0) & (n[:, 2] == 0), 1] = 1.0
    n[np.isclose(p[:, 1], 2.0) & (n[:, 2] == 0), 1] = -1.0
    q = p + n * rng.normal(0, 0.01, (600, 1))
    result = _result(np.eye(4), p, q, n)
    assert np.linalg.eigvalsh(result.information)[0] < 1e-9 * np.abs(result.information).max()
    assert analytic.information_condition_number(result.information) > 1e12
    for cov in (analytic.hessian_covariance(result), analytic.censi_covariance(result, 0.01)):
        _assert_spd(cov)
        assert cov[0, 0] > 1e6 * cov[1, 1] and np.sqrt(cov[0, 0]) > 1.0


def test_information_condition_number():
    assert analytic.information_condition_number(np.diag([1.0, 2, 3, 4, 5, 10])) == pytest.approx(10.0)
    assert analytic.information_condition_number(np.diag([0.0, 2, 3, 4, 5, 10])) == float("inf")
    with pytest.raises(ValueError, match="6x6"):
        analytic.information_condition_number(np.eye(3))


def _result(T_hat: np.ndarray, p: np.ndarray, q: np.ndarray, n: np.ndarray) -> RegistrationResult:
    """A RegistrationResult for given correspondences, as register would fill it."""
    jacobian = point_to_plane_jacobian(T_hat, p, n)
    residuals = point_to_plane_residuals(T_hat, p, q, n)
    fields = dict(T_hat=T_hat, T_init=T_hat, fitness=1.0, inlier_rmse=float(np.sqrt(np.mean(residuals ** 2))),
                  num_iterations=1, converged=True, iteration_limit_reached=False, reading_points=p, reference_points=q,
                  reading_inliers=p, reference_inliers=q, reference_inlier_normals=n,
                  information=jacobian.T @ jacobian,
                  residual_variance=float(residuals @ residuals) / (len(p) - 6))
    assert set(fields) == {f.name for f in dataclasses.fields(RegistrationResult)}
    return RegistrationResult(**fields)

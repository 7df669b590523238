"""Tests of dbicp_ros.se3: identities, edge angles, batching, numerical derivatives, and
agreement with two independent implementations (scipy's RigidTransform and pytransform3d),
which order tangent vectors rotation first, [phi; rho]; `rotation_first` reorders."""
from __future__ import annotations

import math

import numpy as np
import pytest
from pytransform3d.transformations import (adjoint_from_transform,
                                           transform_from_exponential_coordinates)
from pytransform3d.uncertainty import (concat_globally_uncertain_transforms,
                                       concat_locally_uncertain_transforms)
from scipy.linalg import expm
from scipy.spatial.transform import RigidTransform, Rotation

from dbicp_ros import se3

# Permutation between our [rho; phi] and the oracles' [phi; rho]; it is its own inverse.
_SWAP = np.block([[np.zeros((3, 3)), np.eye(3)], [np.eye(3), np.zeros((3, 3))]])


def rotation_first(xi: np.ndarray) -> np.ndarray:
    """[rho; phi] (..., 6) <-> [phi; rho] (..., 6)."""
    return np.concatenate([xi[..., 3:], xi[..., :3]], axis=-1)


def rotation_first_cov(cov: np.ndarray) -> np.ndarray:
    """Covariance (6, 6) of [rho; phi] <-> covariance of [phi; rho]."""
    return _SWAP @ cov @ _SWAP.T


def random_xi(rng, n, max_angle=np.pi - 1e-3, trans_scale=2.0):
    """n tangent vectors with rotation angle uniform in [0, max_angle)."""
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0.0, max_angle, size=(n, 1))
    return np.concatenate([trans_scale * rng.normal(size=(n, 3)), angle * axis], axis=1)


def random_spd(rng, std_t, std_r):
    """A random, correlated 6x6 SPD covariance with roughly the given marginal stds."""
    scale = np.diag([std_t] * 3 + [std_r] * 3)
    L = scale @ (np.eye(6) + 0.3 * rng.normal(size=(6, 6)))
    return L @ L.T


def unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


# ----------------------------------------------------------------------------- reordering helper

def test_rotation_first_reorders_and_is_an_involution():
    xi = np.arange(6.0)
    assert np.array_equal(rotation_first(xi), [3, 4, 5, 0, 1, 2])
    assert np.array_equal(rotation_first(rotation_first(xi)), xi)
    cov = np.diag(np.arange(1.0, 7.0))
    cov[0, 3] = cov[3, 0] = 0.5                     # cov(rho_x, phi_x)
    swapped = rotation_first_cov(cov)
    assert np.array_equal(np.diag(swapped), [4, 5, 6, 1, 2, 3])
    assert swapped[3, 0] == 0.5 and swapped[0, 3] == 0.5
    assert np.array_equal(rotation_first_cov(swapped), cov)
    # A pure translation: scipy's exp coordinates put it last, ours first.
    coords = RigidTransform.from_translation([1.0, 2.0, 3.0]).as_exp_coords()
    assert np.allclose(rotation_first(coords), [1, 2, 3, 0, 0, 0])


# ----------------------------------------------------------------------------- hat / vee

def test_hat_vee_round_trip_and_cross_product():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 3))
    assert np.allclose(se3.hat_so3(a) @ b, np.cross(a, b))
    assert np.allclose(se3.vee_so3(se3.hat_so3(a)), a)
    xi = rng.normal(size=(5, 6))
    assert np.allclose(se3.vee(se3.hat(xi)), xi)
    Xi = se3.hat(xi[0])
    assert np.allclose(Xi[:3, 3], xi[0, :3]) and np.allclose(Xi[3], 0.0)


def test_small_adjoint_is_the_lie_bracket():
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(2, 6))
    bracket = se3.hat(x) @ se3.hat(y) - se3.hat(y) @ se3.hat(x)
    assert np.allclose(se3.hat(se3.small_adjoint(x) @ y), bracket)


# ----------------------------------------------------------------------------- exp / log

def test_exp_matches_matrix_exponential():
    rng = np.random.default_rng(2)
    for xi in random_xi(rng, 20, max_angle=3.0):
        assert np.allclose(se3.exp(xi), expm(se3.hat(xi)), atol=1e-12)


def test_exp_log_round_trip_random():
    rng = np.random.default_rng(3)
    xi = random_xi(rng, 2000)
    T = se3.exp(xi)
    assert np.allclose(se3.log(T), xi, atol=1e-10)
    assert np.allclose(se3.exp(se3.log(T)), T, atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-6, 1e-3, 0.0999999, 0.1, 0.1000001, 1.0])
def test_exp_log_small_and_moderate_angles(angle):
    rng = np.random.default_rng(4)
    axis = unit(rng.normal(size=3))
    xi = np.concatenate([[0.3, -1.2, 2.0], angle * axis])
    T = se3.exp(xi)
    assert np.allclose(T, expm(se3.hat(xi)), atol=1e-14)
    assert np.allclose(se3.log(T), xi, rtol=0.0, atol=1e-13)
    # The rotation vector keeps its relative accuracy even at 1e-12 rad.
    phi = se3.log_so3(se3.exp_so3(angle * axis))
    assert np.allclose(phi, angle * axis, rtol=1e-12, atol=1e-300)


@pytest.mark.parametrize("gap", [1e-2, 1e-3, 1e-6, 1e-9, 1e-12])
def test_log_near_pi(gap):
    rng = np.random.default_rng(5)
    for axis in [unit(rng.normal(size=3)), np.array([1.0, 0, 0]), unit([0, 1.0, 1.0])]:
        phi = (np.pi - gap) * axis
        R = Rotation.from_rotvec(phi).as_matrix()     # independent construction of R
        assert np.allclose(se3.log_so3(R), phi, atol=1e-12)
        xi = np.concatenate([[1.0, 2.0, -0.5], phi])
        assert np.allclose(se3.log(se3.exp(xi)), xi, atol=1e-10)


@pytest.mark.parametrize("axis", [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 1.0, 1.0],
                                  [0.3, -0.9, 0.2]])
def test_log_exactly_pi(axis):
    phi = np.pi * unit(axis)
    R = Rotation.from_rotvec(phi).as_matrix()
    phi_log = se3.log_so3(R)
    # phi and -phi are the same rotation at pi; either is correct.
    assert min(np.abs(phi_log - phi).max(), np.abs(phi_log + phi).max()) < 1e-12
    assert np.allclose(se3.exp_so3(phi_log), R, atol=1e-14)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [0.5, -1.0, 2.0]
    assert np.allclose(se3.exp(se3.log(T)), T, atol=1e-12)


def jacobian_series(xi):
    """J_l(xi) = sum_n ad(xi)^n / (n+1)!, an independent definition."""
    ad = se3.small_adjoint(xi)
    return sum(np.linalg.matrix_power(ad, n) / math.factorial(n + 1) for n in range(40))


@pytest.mark.parametrize("factor", [1 - 1e-9, 1 + 1e-9])
def test_series_and_closed_forms_agree_at_the_threshold(factor):
    """Just below SERIES_ANGLE the Taylor branch runs, just above the closed forms."""
    rng = np.random.default_rng(6)
    phi = factor * se3.SERIES_ANGLE * unit(rng.normal(size=3))
    xi = np.concatenate([rng.normal(size=3), phi])
    assert np.allclose(se3.exp(xi), expm(se3.hat(xi)), rtol=0.0, atol=1e-14)
    assert np.allclose(se3.log(se3.exp(xi)), xi, rtol=0.0, atol=1e-14)
    J_l = jacobian_series(xi)
    assert np.allclose(se3.left_jacobian(xi), J_l, rtol=0.0, atol=1e-14)
    assert np.allclose(se3.inverse_left_jacobian(xi), np.linalg.inv(J_l), rtol=0.0, atol=1e-13)


def test_exp_log_batched_shapes():
    rng = np.random.default_rng(7)
    xi = random_xi(rng, 24).reshape(2, 3, 4, 6)
    T = se3.exp(xi)
    assert T.shape == (2, 3, 4, 4, 4)
    assert np.allclose(T[1, 2, 3], se3.exp(xi[1, 2, 3]))
    assert se3.log(T).shape == (2, 3, 4, 6)
    assert np.allclose(se3.log(T), xi, atol=1e-10)
    phi = xi[..., 3:]
    assert se3.exp_so3(phi).shape == (2, 3, 4, 3, 3)
    assert np.allclose(se3.log_so3(se3.exp_so3(phi)), phi, atol=1e-10)
    # A batch mixing zero, small, generic and near-pi angles takes every branch at once.
    mixed = np.array([[0, 0, 0, 0, 0, 0], [1, 0, 0, 1e-9, 0, 0], [0, 1, 0, 0, 1.0, 0],
                      [0, 0, 1, 0, 0, np.pi - 1e-7]], dtype=float)
    assert np.allclose(se3.log(se3.exp(mixed)), mixed, atol=1e-10)
    assert se3.inverse(T).shape == T.shape
    assert se3.adjoint(T).shape == (2, 3, 4, 6, 6)
    assert se3.left_jacobian(xi).shape == (2, 3, 4, 6, 6)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4, 0.05, se3.SERIES_ANGLE * (1 - 1e-12),
                                   se3.SERIES_ANGLE, 0.3, 2.0, np.pi - 1e-3])
def test_one_pose_is_bit_for_bit_its_batched_value(angle):
    """A single vector or pose takes only the branch of its angle (the ICP hot path); the
    values must be those of the batched evaluation, which computes both branches and picks,
    to the last bit: ICP's T_hat, and so every trained model, depend on them."""
    rng = np.random.default_rng(11)
    axis = rng.normal(size=3)
    xi = np.concatenate([rng.normal(size=3), angle * axis / np.linalg.norm(axis)])
    batch = np.stack([xi, np.zeros(6), np.r_[1.0, 2.0, 3.0, 0.0, 2.5, 0.0]])  # both branches
    T = se3.exp(xi)
    assert np.array_equal(T, se3.exp(batch)[0])
    assert np.array_equal(se3.log(T), se3.log(se3.exp(batch))[0])
    assert np.array_equal(se3.log_so3(T[:3, :3]), se3.log_so3(se3.exp(batch)[:, :3, :3])[0])
    for function in (se3.exp_so3, se3.left_jacobian_so3, se3.inverse_left_jacobian_so3):
        assert np.array_equal(function(xi[3:]), function(batch[:, 3:])[0])
    for function in (se3.left_jacobian, se3.inverse_left_jacobian):
        assert np.array_equal(function(xi), function(batch)[0])


def test_inverse_and_xi_error():
    rng = np.random.default_rng(8)
    xi_hat, xi = random_xi(rng, 2, max_angle=2.0)
    T_hat = se3.exp(xi_hat)
    assert np.allclose(T_hat @ se3.inverse(T_hat), np.eye(4), atol=1e-14)
    T = T_hat @ se3.exp(xi)
    assert np.allclose(se3.xi_error(T_hat, T), xi, atol=1e-12)
    assert np.allclose(se3.xi_error(T, T), 0.0, atol=1e-15)


# ----------------------------------------------------------------------------- adjoint

def test_adjoint_identities():
    rng = np.random.default_rng(9)
    xi_T1, xi_T2, xi = random_xi(rng, 3, max_angle=2.5)
    T1, T2 = se3.exp(xi_T1), se3.exp(xi_T2)
    assert np.allclose(T1 @ se3.exp(xi) @ se3.inverse(T1), se3.exp(se3.adjoint(T1) @ xi),
                       atol=1e-12)
    assert np.allclose(se3.adjoint(T1 @ T2), se3.adjoint(T1) @ se3.adjoint(T2), atol=1e-12)
    assert np.allclose(se3.adjoint(se3.inverse(T1)), np.linalg.inv(se3.adjoint(T1)), atol=1e-12)


# ----------------------------------------------------------------------------- Jacobians

JACOBIAN_ANGLES = [0.0, 1e-9, 1e-4, 0.05, 0.7, 2.0, np.pi - 1e-3]


@pytest.mark.parametrize("angle", JACOBIAN_ANGLES)
def test_so3_jacobian_identities(angle):
    rng = np.random.default_rng(10)
    phi = angle * unit(rng.normal(size=3))
    R = se3.exp_so3(phi)
    J_l, J_r = se3.left_jacobian_so3(phi), se3.right_jacobian_so3(phi)
    assert np.allclose(J_l, R @ J_r, atol=1e-14)
    assert np.allclose(J_l @ se3.inverse_left_jacobian_so3(phi), np.eye(3), atol=1e-12)
    assert np.allclose(J_r @ se3.inverse_right_jacobian_so3(phi), np.eye(3), atol=1e-12)


@pytest.mark.parametrize("angle", JACOBIAN_ANGLES)
def test_se3_jacobian_identities(angle):
    rng = np.random.default_rng(11)
    xi = np.concatenate([rng.normal(size=3), angle * unit(rng.normal(size=3))])
    J_l, J_r = se3.left_jacobian(xi), se3.right_jacobian(xi)
    assert np.allclose(J_l, se3.adjoint(se3.exp(xi)) @ J_r, atol=1e-12)
    assert np.allclose(J_l @ se3.inverse_left_jacobian(xi), np.eye(6), atol=1e-11)
    assert np.allclose(J_r @ se3.inverse_right_jacobian(xi), np.eye(6), atol=1e-11)
    assert np.allclose(J_l, jacobian_series(xi), atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-6, 0.3, 2.5])
def test_jacobians_are_derivatives_of_exp(angle):
    rng = np.random.default_rng(12)
    xi = np.concatenate([rng.normal(size=3), angle * unit(rng.normal(size=3))])
    T = se3.exp(xi)
    T_inv = se3.inverse(T)
    h = 1e-6
    J_l_num, J_r_num = np.zeros((6, 6)), np.zeros((6, 6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = h
        T_plus, T_minus = se3.exp(xi + d), se3.exp(xi - d)
        J_l_num[:, i] = (se3.log(T_plus @ T_inv) - se3.log(T_minus @ T_inv)) / (2 * h)
        J_r_num[:, i] = (se3.log(T_inv @ T_plus) - se3.log(T_inv @ T_minus)) / (2 * h)
    assert np.allclose(J_l_num, se3.left_jacobian(xi), atol=1e-8)
    assert np.allclose(J_r_num, se3.right_jacobian(xi), atol=1e-8)


# ----------------------------------------------------------------------------- oracles

def test_agrees_with_scipy_rigid_transform():
    rng = np.random.default_rng(13)
    xi = random_xi(rng, 500)
    rt = RigidTransform.from_exp_coords(rotation_first(xi))
    assert np.allclose(se3.exp(xi), rt.as_matrix(), atol=1e-12)
    assert np.allclose(rotation_first(rt.as_exp_coords()), se3.log(rt.as_matrix()), atol=1e-9)
    assert np.allclose(se3.inverse(se3.exp(xi)), rt.inv().as_matrix(), atol=1e-12)


def test_agrees_with_pytransform3d():
    rng = np.random.default_rng(14)
    for xi in random_xi(rng, 20):
        T = transform_from_exponential_coordinates(rotation_first(xi))
        assert np.allclose(se3.exp(xi), T, atol=1e-12)
        assert np.allclose(se3.adjoint(T), rotation_first_cov(adjoint_from_transform(T)),
                           atol=1e-12)


@pytest.mark.parametrize("std_t, std_r", [(0.05, 0.02), (0.3, 0.4)])
def test_compose_uncertain_agrees_with_pytransform3d(std_t, std_r):
    """Order 4 against pytransform3d's left-perturbation Barfoot-Furgale formula (via the
    left/right conversion); order 2 against its right-perturbation ('locally uncertain') one."""
    rng = np.random.default_rng(15)
    T1, T2 = se3.exp(random_xi(rng, 2, max_angle=1.5))
    cov1, cov2 = random_spd(rng, std_t, std_r), random_spd(rng, std_t, std_r)

    T, cov4 = se3.compose_uncertain(T1, cov1, T2, cov2, order=4)
    # pytransform3d: mean_A2C = mean_B2C @ mean_A2B, so T1 is B2C and T2 is A2B.
    mean, cov_left = concat_globally_uncertain_transforms(
        T2, rotation_first_cov(se3.cov_right_to_left(T2, cov2)),
        T1, rotation_first_cov(se3.cov_right_to_left(T1, cov1)))
    assert np.allclose(mean, T, atol=1e-14)
    expected4 = se3.cov_left_to_right(mean, rotation_first_cov(cov_left))
    assert np.allclose(cov4, expected4, rtol=1e-10, atol=1e-14 * np.abs(cov4).max())

    _, cov2nd = se3.compose_uncertain(T1, cov1, T2, cov2, order=2)
    _, cov_local = concat_locally_uncertain_transforms(
        T2, T1, rotation_first_cov(cov2), rotation_first_cov(cov1))
    assert np.allclose(cov2nd, rotation_first_cov(cov_local), rtol=1e-12, atol=1e-16)


# ----------------------------------------------------------------------------- quaternions

def test_quaternion_round_trip_and_scipy():
    rng = np.random.default_rng(16)
    R = se3.exp_so3(random_xi(rng, 500, max_angle=np.pi)[:, 3:])
    q = se3.rotation_to_quaternion(R)
    assert q.shape == (500, 4)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert np.all(q[:, 3] >= 0.0)
    assert np.allclose(se3.quaternion_to_rotation(q), R, atol=1e-14)
    q_scipy = Rotation.from_matrix(R).as_quat()          # scipy is also (x, y, z, w)
    q_scipy *= np.sign(q_scipy[:, 3:4] + (q_scipy[:, 3:4] == 0))
    same = np.minimum(np.abs(q - q_scipy).max(axis=1), np.abs(q + q_scipy).max(axis=1))
    assert same.max() < 1e-12


@pytest.mark.parametrize("phi", [[np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi],
                                 [np.pi - 1e-9, 1e-9, 0], [1e-12, 0, 0], [0, 0, 0]])
def test_quaternion_edge_rotations(phi):
    R = se3.exp_so3(np.asarray(phi, dtype=float))
    assert np.allclose(se3.quaternion_to_rotation(se3.rotation_to_quaternion(R)), R, atol=1e-14)


def test_quaternion_input_is_normalised():
    q = np.array([0.1, -0.2, 0.3, 0.9])
    R = se3.quaternion_to_rotation(5.0 * q)
    assert np.allclose(R, Rotation.from_quat(q).as_matrix(), atol=1e-14)
    assert np.allclose(se3.rotation_to_quaternion(R), q / np.linalg.norm(q))
    assert np.allclose(se3.quaternion_to_rotation([0, 0, 0, 1.0]), np.eye(3))


# ----------------------------------------------------------------------------- uncertain poses

def test_left_right_covariance_conversion():
    rng = np.random.default_rng(17)
    T = se3.exp(random_xi(rng, 1)[0])
    cov = random_spd(rng, 0.1, 0.05)
    cov_left = se3.cov_right_to_left(T, cov)
    assert np.allclose(se3.cov_left_to_right(T, cov_left), cov, atol=1e-14)
    # The same sample seen both ways: T exp(xi_r) = exp(Ad(T) xi_r) T.
    xi_r = rng.multivariate_normal(np.zeros(6), cov)
    assert np.allclose(T @ se3.exp(xi_r), se3.exp(se3.adjoint(T) @ xi_r) @ T, atol=1e-12)


def monte_carlo_compose(rng, T1, cov1, T2, cov2, n):
    """Sample covariance of xi in T1 exp(a) T2 exp(b) = T1 T2 exp(xi)."""
    a = rng.multivariate_normal(np.zeros(6), cov1, size=n)
    b = rng.multivariate_normal(np.zeros(6), cov2, size=n)
    xi = se3.log(se3.inverse(T1 @ T2) @ (T1 @ se3.exp(a) @ T2 @ se3.exp(b)))
    return xi.T @ xi / n


def relative_error(cov, cov_ref):
    return np.linalg.norm(cov - cov_ref) / np.linalg.norm(cov_ref)


def test_compose_uncertain_moderate_matches_monte_carlo():
    """Relative Frobenius error of both orders vs 100k samples; sampling error is ~0.005."""
    rng = np.random.default_rng(18)
    T1 = se3.exp([1.0, 0.2, -0.3, 0.1, 0.2, -0.3])
    T2 = se3.exp([0.5, -1.0, 0.3, -0.2, 0.4, 0.1])
    cov1, cov2 = random_spd(rng, 0.05, 0.02), random_spd(rng, 0.05, 0.02)
    cov_mc = monte_carlo_compose(rng, T1, cov1, T2, cov2, 100_000)
    for order in (2, 4):
        T, cov = se3.compose_uncertain(T1, cov1, T2, cov2, order=order)
        assert np.allclose(T, T1 @ T2)
        assert relative_error(cov, cov_mc) < 0.02


def test_compose_uncertain_large_rotation_noise_fourth_order_is_closer():
    """Rotation std ~0.4 rad: measured errors are ~0.08 (order 2) and ~0.01 (order 4)."""
    rng = np.random.default_rng(19)
    T1 = se3.exp([1.0, 0.2, -0.3, 0.1, 0.2, -0.3])
    T2 = se3.exp([0.5, -1.0, 0.3, -0.2, 0.4, 0.1])
    cov1, cov2 = random_spd(rng, 0.3, 0.4), random_spd(rng, 0.3, 0.4)
    cov_mc = monte_carlo_compose(rng, T1, cov1, T2, cov2, 100_000)
    err2 = relative_error(se3.compose_uncertain(T1, cov1, T2, cov2, order=2)[1], cov_mc)
    err4 = relative_error(se3.compose_uncertain(T1, cov1, T2, cov2, order=4)[1], cov_mc)
    assert err2 > 0.04
    assert err4 < 0.03
    assert err4 < 0.5 * err2


def test_compose_uncertain_chain():
    rng = np.random.default_rng(20)
    steps = [(se3.exp(x), random_spd(rng, 0.05, 0.01)) for x in random_xi(rng, 5, 0.3)]
    chain = se3.compose_uncertain_chain(steps, order=4)
    assert len(chain) == 5
    assert np.allclose(chain[0][0], steps[0][0]) and np.allclose(chain[0][1], steps[0][1])
    T_acc, cov_acc = steps[0]
    for k in range(1, 5):
        T_acc, cov_acc = se3.compose_uncertain(T_acc, cov_acc, *steps[k], order=4)
        assert np.allclose(chain[k][0], T_acc) and np.allclose(chain[k][1], cov_acc)
    # Order 2 is the closed form sum_k Ad(T_k,n^-1) cov_k Ad(T_k,n^-1)^T, T_k,n the poses after k.
    chain2 = se3.compose_uncertain_chain(steps, order=2)
    expected = np.zeros((6, 6))
    for k in range(5):
        T_after = np.eye(4)
        for T, _ in steps[k + 1:]:
            T_after = T_after @ T
        A = se3.adjoint(se3.inverse(T_after))
        expected += A @ steps[k][1] @ A.T
    assert np.allclose(chain2[-1][1], expected, rtol=1e-12)
    assert se3.compose_uncertain_chain([], order=4) == []


# ----------------------------------------------------------------------------- bad input

def test_bad_input_raises_value_error():
    good_T, good_cov = np.eye(4), np.eye(6) * 1e-2
    with pytest.raises(ValueError, match="shape"):
        se3.exp(np.zeros(5))
    with pytest.raises(ValueError, match="shape"):
        se3.log(np.eye(3))
    with pytest.raises(ValueError, match="non-finite"):
        se3.exp([0, 0, np.nan, 0, 0, 0])
    with pytest.raises(ValueError, match="not a rotation"):
        se3.log_so3(2.0 * np.eye(3))
    with pytest.raises(ValueError, match="reflection"):
        se3.log_so3(-np.eye(3))
    bad_T = np.eye(4)
    bad_T[3, 0] = 1.0
    with pytest.raises(ValueError, match="bottom row"):
        se3.inverse(bad_T)
    with pytest.raises(ValueError, match="zero norm"):
        se3.quaternion_to_rotation([0, 0, 0, 0])
    with pytest.raises(ValueError, match="order"):
        se3.compose_uncertain(good_T, good_cov, good_T, good_cov, order=3)
    asym = good_cov.copy()
    asym[0, 1] = 1.0
    with pytest.raises(ValueError, match="symmetric"):
        se3.compose_uncertain(good_T, asym, good_T, good_cov)
    with pytest.raises(ValueError, match="semidefinite"):
        se3.compose_uncertain(good_T, -good_cov, good_T, good_cov)
    with pytest.raises(ValueError, match="single 4x4"):
        se3.compose_uncertain(np.stack([good_T] * 2), good_cov, good_T, good_cov)
    with pytest.raises(ValueError, match=r"poses_and_covs\[1\]"):
        se3.compose_uncertain_chain([(good_T, good_cov), (good_T, np.eye(5))])
    with pytest.raises(ValueError, match="pair"):
        se3.compose_uncertain_chain([good_T])


def test_xyz_rpy_follows_urdf_convention():
    roll, pitch, yaw = 0.1, -0.2, 0.3
    T = se3.transform_from_xyz_rpy([1.0, 2.0, 3.0], [roll, pitch, yaw])
    Rz = se3.exp_so3(np.array([0.0, 0.0, yaw]))
    Ry = se3.exp_so3(np.array([0.0, pitch, 0.0]))
    Rx = se3.exp_so3(np.array([roll, 0.0, 0.0]))
    np.testing.assert_allclose(T[:3, :3], Rz @ Ry @ Rx, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError):
        se3.transform_from_xyz_rpy([0.0, 0.0], [0.0, 0.0, 0.0])


def test_apply_scaled_exp_is_exp_of_each_scaled_twist():
    """se3.apply_scaled_exp (deskewing's per-point motion) against se3.exp of each s_i xi."""
    rng = np.random.default_rng(11)
    points = rng.normal(size=(500, 3)) * 30.0
    scales = rng.uniform(-0.6, 0.6, 500)
    for xi in (np.array([14.0, 0.3, -0.1, 0.02, -0.03, 0.3]), np.array([1.0, 2.0, 3.0, 2.0, -4.0, 5.0]),
               np.array([5.0, 0.0, 0.0, 0.0, 0.0, 1e-13]), np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])):
        T = se3.exp(scales[:, None] * xi[None, :])
        expected = np.einsum("nij,nj->ni", T[:, :3, :3], points) + T[:, :3, 3]
        np.testing.assert_allclose(se3.apply_scaled_exp(xi, scales, points), expected, rtol=0, atol=1e-11)
        np.testing.assert_allclose(se3.apply_scaled_exp(xi, scales, points, rotation_only=True),
                                   np.einsum("nij,nj->ni", T[:, :3, :3], points), rtol=0, atol=1e-11)
    with pytest.raises(ValueError):
        se3.apply_scaled_exp(np.zeros(6), np.zeros(3), points)
    with pytest.raises(ValueError):
        se3.apply_scaled_exp(np.zeros((2, 6)), scales, points)

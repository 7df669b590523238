"""numpy <-> ROS message conversions and the ROS covariance conventions (no DDS needed)."""
from __future__ import annotations

import numpy as np
import pytest
from geometry_msgs.msg import Pose
from nav_msgs.msg import Odometry

from dbicp_ros import se3
from dbicp_ros.odometry import twist_from_motion
from dbicp_ros.ros.conversions import (covariance_to_ros_pose, covariance_to_ros_twist,
                                       make_odometry_msg, make_pose_with_covariance_stamped,
                                       msg_to_pose, pose_to_msg, ros_pose_to_covariance,
                                       seconds_to_stamp, stamp_to_seconds)


def random_pose(rng: np.random.Generator, angle: float = 2.5) -> np.ndarray:
    axis = rng.normal(size=3)
    return se3.exp(np.concatenate([rng.normal(0.0, 5.0, 3), angle * axis / np.linalg.norm(axis)]))


def random_covariance(rng: np.random.Generator, std: np.ndarray) -> np.ndarray:
    """A correlated SPD covariance with the given marginal standard deviations."""
    A = rng.normal(size=(6, 6))
    correlation = A @ A.T + 6.0 * np.eye(6)
    d = np.sqrt(np.diag(correlation))
    correlation = correlation / np.outer(d, d)
    return correlation * np.outer(std, std)


def test_pose_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(20):
        T = random_pose(rng, angle=rng.uniform(0.0, np.pi - 1e-3))
        msg = pose_to_msg(T)
        assert isinstance(msg, Pose)
        np.testing.assert_allclose(msg_to_pose(msg), T, atol=1e-12)


def test_quaternion_sign_and_normalisation():
    T = se3.exp(np.array([1.0, -2.0, 0.5, 0.0, 0.0, 3.0]))  # 172 degrees about z
    msg = pose_to_msg(T)
    assert msg.orientation.w >= 0.0
    flipped = pose_to_msg(T)
    flipped.orientation.x, flipped.orientation.y = -msg.orientation.x, -msg.orientation.y
    flipped.orientation.z, flipped.orientation.w = -msg.orientation.z, -msg.orientation.w
    np.testing.assert_allclose(msg_to_pose(flipped), T, atol=1e-12)
    scaled = pose_to_msg(T)
    scaled.orientation.z, scaled.orientation.w = 3.0 * msg.orientation.z, 3.0 * msg.orientation.w
    np.testing.assert_allclose(msg_to_pose(scaled), T, atol=1e-12)
    zero = Pose()
    zero.orientation.w = 0.0
    with pytest.raises(ValueError, match="quaternion"):
        msg_to_pose(zero)


def test_stamp_round_trip():
    for seconds in (0.0, 1.5, 1_700_000_000.123456789):
        stamp = seconds_to_stamp(seconds)
        assert 0 <= stamp.nanosec < 1_000_000_000
        assert abs(stamp_to_seconds(stamp) - seconds) < 1e-6
    assert seconds_to_stamp(2.9999999999).sec == 3
    with pytest.raises(ValueError, match="stamp"):
        seconds_to_stamp(-1.0)


def test_pose_covariance_round_trip():
    rng = np.random.default_rng(2)
    T = random_pose(rng)
    cov = random_covariance(rng, np.array([0.1, 0.2, 0.05, 0.01, 0.02, 0.03]))
    cov_ros = covariance_to_ros_pose(T, cov)
    assert len(cov_ros) == 36 and all(isinstance(v, float) for v in cov_ros)
    np.testing.assert_allclose(ros_pose_to_covariance(T, cov_ros), cov, atol=1e-15)
    with pytest.raises(ValueError, match="36"):
        ros_pose_to_covariance(T, cov_ros[:35])


def test_pose_covariance_matches_monte_carlo_in_header_axes():
    """Sample xi ~ N(0, cov), T = T_hat exp(xi); the covariance of (p - p_hat,
    log(R R_hat^T)) is the converted covariance to first order, and not the unrotated one."""
    rng = np.random.default_rng(3)
    T_hat = random_pose(rng, angle=2.0)
    std = np.array([0.05, 0.08, 0.03, 0.01, 0.015, 0.02])  # m and rad, typical of a pose
    cov = random_covariance(rng, std)
    xi = rng.multivariate_normal(np.zeros(6), cov, size=200_000)
    T = T_hat @ se3.exp(xi)
    delta_p = T[:, :3, 3] - T_hat[:3, 3]
    delta_theta = se3.log_so3(T[:, :3, :3] @ T_hat[:3, :3].T)
    errors = np.concatenate([delta_p, delta_theta], axis=1)
    cov_mc = errors.T @ errors / len(errors)
    cov_ros = np.asarray(covariance_to_ros_pose(T_hat, cov)).reshape(6, 6)
    scale = np.sqrt(np.outer(np.diag(cov_mc), np.diag(cov_mc)))
    # Sampling error of a correlation from 2e5 samples is ~0.002; first-order neglect is
    # of order |phi|^2 / 4 ~ 1e-4 here.
    assert np.max(np.abs(cov_ros - cov_mc) / scale) < 0.01
    assert np.max(np.abs(cov - cov_mc) / scale) > 0.1  # body axes would be wrong


def test_pose_covariance_first_order_translation_needs_no_coupling_terms():
    """Even with a large rotation uncertainty (0.2 rad) the neglected J_l(phi) terms only
    touch the translation block, by a relative amount of order |phi|^2 (~1% here), and no
    position-orientation coupling appears: blkdiag(R, R) needs no correction terms."""
    rng = np.random.default_rng(4)
    T_hat = random_pose(rng, angle=1.0)
    cov = np.diag(np.array([0.1, 0.1, 0.1, 0.2, 0.2, 0.2]) ** 2)
    xi = rng.multivariate_normal(np.zeros(6), cov, size=200_000)
    T = T_hat @ se3.exp(xi)
    errors = np.concatenate([T[:, :3, 3] - T_hat[:3, 3],
                             se3.log_so3(T[:, :3, :3] @ T_hat[:3, :3].T)], axis=1)
    cov_mc = errors.T @ errors / len(errors)
    cov_ros = np.asarray(covariance_to_ros_pose(T_hat, cov)).reshape(6, 6)
    rotation_relative = np.abs(cov_ros[3:, 3:] - cov_mc[3:, 3:]) / 0.2 ** 2
    translation_relative = np.abs(cov_ros[:3, :3] - cov_mc[:3, :3]) / 0.1 ** 2
    assert rotation_relative.max() < 0.02           # exact up to sampling
    assert translation_relative.max() < 0.03         # second-order terms ~0.01, sampling ~0.01
    assert np.abs(cov_mc[:3, 3:]).max() / (0.1 * 0.2) < 0.015  # no cross-coupling appears


def test_twist_covariance_matches_monte_carlo():
    """twist = log(T_rel)/dt with T_rel = T_rel_hat exp(xi): cov = J_r^-1 cov J_r^-T / dt^2."""
    rng = np.random.default_rng(5)
    dt = 0.1
    T_rel_hat = se3.exp(np.array([1.0, 0.1, 0.02, 0.01, -0.02, 0.3]))
    cov = random_covariance(rng, np.array([0.02, 0.02, 0.01, 0.002, 0.002, 0.004]))
    twist, cov_twist = twist_from_motion(T_rel_hat, cov, dt)
    np.testing.assert_allclose(se3.exp(twist * dt), T_rel_hat, atol=1e-12)
    xi = rng.multivariate_normal(np.zeros(6), cov, size=100_000)
    samples = se3.log(T_rel_hat @ se3.exp(xi)) / dt
    cov_mc = np.cov(samples.T)
    scale = np.sqrt(np.outer(np.diag(cov_mc), np.diag(cov_mc)))
    assert np.max(np.abs(cov_twist - cov_mc) / scale) < 0.02
    assert np.max(np.abs(cov / dt ** 2 - cov_mc) / scale) > 0.05  # J_r^-1 matters at 0.3 rad


def test_odometry_message_layout():
    rng = np.random.default_rng(6)
    T = random_pose(rng)
    cov_pose = random_covariance(rng, np.array([0.3, 0.3, 0.1, 0.01, 0.01, 0.05]))
    twist = np.array([1.0, 0.1, 0.0, 0.0, 0.0, 0.2])
    cov_twist = random_covariance(rng, np.array([0.2, 0.2, 0.1, 0.02, 0.02, 0.04]))
    msg = make_odometry_msg(12.25, "odom", "base_link", T, cov_pose, twist, cov_twist)
    assert isinstance(msg, Odometry)
    assert msg.header.frame_id == "odom" and msg.child_frame_id == "base_link"
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (12, 250_000_000)
    np.testing.assert_allclose(msg_to_pose(msg.pose.pose), T, atol=1e-12)
    np.testing.assert_allclose(np.reshape(msg.pose.covariance, (6, 6)),
                               np.reshape(covariance_to_ros_pose(T, cov_pose), (6, 6)))
    # The twist stays in the child frame: values and covariance are written unrotated.
    assert (msg.twist.twist.linear.x, msg.twist.twist.linear.y, msg.twist.twist.angular.z) == (1.0, 0.1, 0.2)
    np.testing.assert_allclose(np.reshape(msg.twist.covariance, (6, 6)), cov_twist, atol=1e-15)
    assert covariance_to_ros_twist(cov_twist) == list(msg.twist.covariance)

    stamped = make_pose_with_covariance_stamped(12.25, "odom", T, cov_pose)
    assert stamped.header.frame_id == "odom"
    np.testing.assert_allclose(np.asarray(stamped.pose.covariance), np.asarray(msg.pose.covariance))


def test_bad_inputs_raise_value_error():
    with pytest.raises(ValueError, match="4x4"):
        pose_to_msg(np.eye(3))
    with pytest.raises(ValueError, match="6x6"):
        covariance_to_ros_pose(np.eye(4), np.eye(5))
    with pytest.raises(ValueError, match="twist"):
        make_odometry_msg(0.0, "odom", "base_link", np.eye(4), np.eye(6), np.zeros(5), np.eye(6))
    with pytest.raises(ValueError, match="6x6"):
        covariance_to_ros_pose(np.eye(4), np.full((6, 6), np.nan))

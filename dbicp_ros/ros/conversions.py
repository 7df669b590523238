"""numpy <-> ROS 2 messages, and the covariance conventions of those messages.

Internally a pose estimate `T_hat` (`T_a_b` maps points of frame b into frame a) carries
the 6x6 covariance of the right perturbation `xi = [rho; phi]`, `T = T_hat exp(xi^)`, in
the body frame b (metres, radians). `PoseWithCovariance.covariance` is about the axes of
the header frame (odom), (x, y, z, rotation about X, Y, Z): `cov_ros = G cov_xi G^T`,
`G = blkdiag(R_hat, R_hat)` (first order). `Odometry.twist.covariance` is in the child
frame, ordered [v; w] like [rho; phi], and is written as is. Derivation:
docs/architecture.md.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, PoseWithCovarianceStamped, Twist
from nav_msgs.msg import Odometry
from std_msgs.msg import Header

from dbicp_ros import se3

_NANOSECONDS = 1_000_000_000


def stamp_to_seconds(stamp: Time) -> float:
    """A `builtin_interfaces/Time` as float seconds."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def seconds_to_stamp(seconds: float) -> Time:
    """Float seconds (finite, >= 0) as a `builtin_interfaces/Time` (nanosecond resolution)."""
    seconds = float(seconds)
    if not np.isfinite(seconds) or seconds < 0.0:
        raise ValueError(f"a ROS stamp needs finite seconds >= 0, got {seconds}")
    total_ns = int(round(seconds * _NANOSECONDS))
    return Time(sec=total_ns // _NANOSECONDS, nanosec=total_ns % _NANOSECONDS)


def _check_pose(T: np.ndarray, what: str = "pose") -> np.ndarray:
    if np.shape(T) != (4, 4):
        raise ValueError(f"{what} must be a finite 4x4 matrix, got shape {np.shape(T)}")
    return se3.check_transform(T, what)


def _check_covariance(cov: np.ndarray, what: str) -> np.ndarray:
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (6, 6) or not np.isfinite(cov).all():
        raise ValueError(f"{what} must be a finite 6x6 matrix, got shape {cov.shape}")
    return cov


def pose_to_msg(T: np.ndarray) -> Pose:
    """`geometry_msgs/Pose` of a 4x4 transform; the quaternion is unit with w >= 0
    (se3.rotation_to_quaternion's sign choice)."""
    T = _check_pose(T)
    x, y, z, w = se3.rotation_to_quaternion(T[:3, :3])
    msg = Pose()
    msg.position.x, msg.position.y, msg.position.z = (float(v) for v in T[:3, 3])
    msg.orientation.x, msg.orientation.y = float(x), float(y)
    msg.orientation.z, msg.orientation.w = float(z), float(w)
    return msg


def msg_to_pose(msg: Pose) -> np.ndarray:
    """4x4 transform of a `geometry_msgs/Pose`; q and -q give the same rotation. The
    quaternion is normalised; a zero or non-finite quaternion raises ValueError."""
    return se3.pose_from_quaternion(
        (msg.position.x, msg.position.y, msg.position.z),
        (msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w), "pose message")


def _header_frame_rotation(T: np.ndarray) -> np.ndarray:
    G = np.zeros((6, 6))
    G[:3, :3] = T[:3, :3]
    G[3:, 3:] = T[:3, :3]
    return G


def covariance_to_ros_pose(T: np.ndarray, cov_xi: np.ndarray) -> list[float]:
    """The 36-float row-major ROS pose covariance (x, y, z, rot X, rot Y, rot Z about the
    header frame's axes) of pose `T` (header <- child) whose right-perturbation
    covariance is `cov_xi` ([rho; phi], child frame): `G cov_xi G^T`, G = blkdiag(R, R)."""
    T = _check_pose(T)
    cov_xi = _check_covariance(cov_xi, "cov_xi")
    G = _header_frame_rotation(T)
    cov_ros = G @ cov_xi @ G.T
    cov_ros = 0.5 * (cov_ros + cov_ros.T)
    return [float(v) for v in cov_ros.reshape(-1)]


def ros_pose_to_covariance(T: np.ndarray, covariance: Sequence[float]) -> np.ndarray:
    """Inverse of `covariance_to_ros_pose`: the (6,6) covariance of xi = [rho; phi]."""
    T = _check_pose(T)
    cov_ros = np.asarray(covariance, dtype=float)
    if cov_ros.size != 36:
        raise ValueError(f"a ROS pose covariance has 36 values, got {cov_ros.size}")
    cov_ros = _check_covariance(cov_ros.reshape(6, 6), "ROS pose covariance")
    G = _header_frame_rotation(T)
    return G.T @ cov_ros @ G


def twist_to_msg(twist: np.ndarray) -> Twist:
    """`geometry_msgs/Twist` of `[vx, vy, vz, wx, wy, wz]` (m/s, rad/s)."""
    twist = np.asarray(twist, dtype=float)
    if twist.shape != (6,) or not np.isfinite(twist).all():
        raise ValueError(f"twist must be 6 finite values [v; w], got shape {twist.shape}")
    msg = Twist()
    msg.linear.x, msg.linear.y, msg.linear.z = (float(v) for v in twist[:3])
    msg.angular.x, msg.angular.y, msg.angular.z = (float(v) for v in twist[3:])
    return msg


def covariance_to_ros_twist(cov_twist: np.ndarray) -> list[float]:
    """The 36-float row-major ROS twist covariance of (vx, vy, vz, wx, wy, wz) in the child
    frame, from a (6,6) covariance of the body-frame twist [v; w] (same order)."""
    cov_twist = _check_covariance(cov_twist, "cov_twist")
    cov_twist = 0.5 * (cov_twist + cov_twist.T)
    return [float(v) for v in cov_twist.reshape(-1)]


def make_header(stamp_seconds: float, frame_id: str) -> Header:
    """`std_msgs/Header` with the stamp (seconds) and frame."""
    return Header(stamp=seconds_to_stamp(stamp_seconds), frame_id=str(frame_id))


def make_odometry_msg(stamp_seconds: float, odom_frame: str, base_frame: str,
                      T_odom_base: np.ndarray, cov_pose_xi: np.ndarray,
                      twist: np.ndarray, cov_twist: np.ndarray) -> Odometry:
    """`nav_msgs/Odometry`: header.frame_id = `odom_frame`, child_frame_id = `base_frame`.

    `T_odom_base` with the covariance `cov_pose_xi` of its right perturbation (base frame)
    goes to the pose (covariance about the odom axes); `twist` [v; w] (m/s, rad/s, base
    frame) with `cov_twist` goes to the twist (child frame)."""
    msg = Odometry()
    msg.header = make_header(stamp_seconds, odom_frame)
    msg.child_frame_id = str(base_frame)
    msg.pose.pose = pose_to_msg(T_odom_base)
    msg.pose.covariance = covariance_to_ros_pose(T_odom_base, cov_pose_xi)
    msg.twist.twist = twist_to_msg(twist)
    msg.twist.covariance = covariance_to_ros_twist(cov_twist)
    return msg


def make_pose_with_covariance_stamped(stamp_seconds: float, frame_id: str, T: np.ndarray,
                                      cov_xi: np.ndarray) -> PoseWithCovarianceStamped:
    """`geometry_msgs/PoseWithCovarianceStamped` of `T` (frame_id <- body) with the
    right-perturbation covariance `cov_xi` converted to the header frame's axes."""
    msg = PoseWithCovarianceStamped()
    msg.header = make_header(stamp_seconds, frame_id)
    msg.pose.pose = pose_to_msg(T)
    msg.pose.covariance = covariance_to_ros_pose(T, cov_xi)
    return msg

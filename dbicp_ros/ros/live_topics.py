"""The optional topics to look at (the `live` parameters): the path, the registered scan, the
pose covariance as an ellipsoid marker and odom -> base_link on /tf, built from each
published odometry update. The message builders serve the node and odometry.mcap alike.

Frames: everything is in odom_frame; the registered scan is the received points moved by
T_odom_base T_base_sensor; the ellipsoid is the 95% region of the position, its covariance
about the odom axes (the pose message's convention, ros/conversions.py). Units: m, s.
"""
from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from dbicp_ros import se3
from dbicp_ros.ros.conversions import make_header, pose_to_msg

CHI2_3DOF_95 = 7.814727903251178  # 95% quantile of chi-square with 3 degrees of freedom
MARKER_NAMESPACE = "pose_covariance"
MARKER_RGBA = (0.1, 0.6, 1.0, 0.35)
TF_TOPIC = "/tf"
TF_DEPTH = 100  # tf2_ros's broadcaster QoS: reliable, volatile, keep last 100


def position_ellipsoid(T_odom_base: np.ndarray, cov_odom_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (3,3), diameters (3,) m) of the 95% ellipsoid of the position of `T_odom_base`
    whose right-perturbation covariance (base frame) is `cov_odom_base`: the axes R (a
    rotation, columns the eigenvectors of the position covariance about the odom axes,
    R cov R^T) and the full lengths 2 sqrt(chi2_3(0.95) lambda)."""
    R = np.asarray(T_odom_base, float)[:3, :3]
    cov = R @ np.asarray(cov_odom_base, float)[:3, :3] @ R.T
    values, vectors = np.linalg.eigh(0.5 * (cov + cov.T))
    if np.linalg.det(vectors) < 0.0:
        vectors[:, 0] = -vectors[:, 0]
    return vectors, 2.0 * np.sqrt(CHI2_3DOF_95 * np.clip(values, 0.0, None))


def covariance_marker(stamp: float, odom_frame: str, T_odom_base: np.ndarray, cov_odom_base: np.ndarray):
    """visualization_msgs/Marker: a SPHERE scaled to the position's 95% ellipsoid at the
    pose (`position_ellipsoid`), id 0 of namespace MARKER_NAMESPACE (each one replaces the
    last)."""
    from visualization_msgs.msg import Marker

    axes, diameters = position_ellipsoid(T_odom_base, cov_odom_base)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = axes, np.asarray(T_odom_base, float)[:3, 3]
    marker = Marker()
    marker.header = make_header(stamp, odom_frame)
    marker.ns, marker.id = MARKER_NAMESPACE, 0
    marker.type, marker.action = Marker.SPHERE, Marker.ADD
    marker.pose = pose_to_msg(pose)
    marker.scale.x, marker.scale.y, marker.scale.z = (max(float(d), 1e-6) for d in diameters)
    marker.color.r, marker.color.g, marker.color.b, marker.color.a = MARKER_RGBA
    return marker


def pose_stamped(stamp: float, odom_frame: str, T_odom_base: np.ndarray):
    """geometry_msgs/PoseStamped of base_link in odom (a pose of the path)."""
    from geometry_msgs.msg import PoseStamped

    return PoseStamped(header=make_header(stamp, odom_frame), pose=pose_to_msg(T_odom_base))


def path_message(stamp: float, odom_frame: str, poses) -> Any:
    """nav_msgs/Path of PoseStamped messages `poses` (oldest first), stamped `stamp`."""
    from nav_msgs.msg import Path

    return Path(header=make_header(stamp, odom_frame), poses=list(poses))


def registered_points(points_sensor: np.ndarray, T_odom_base: np.ndarray, T_base_sensor: np.ndarray) -> np.ndarray:
    """(N, 3) float32: the sensor-frame points moved into odom by T_odom_base T_base_sensor."""
    T = (np.asarray(T_odom_base, float) @ np.asarray(T_base_sensor, float)).astype(np.float32)
    points = np.asarray(points_sensor, dtype=np.float32)
    moved = np.empty(points.shape, np.float32)
    np.matmul(points, T[:3, :3].T, out=moved)  # float32 into a preallocated array: a fifth of float64's time
    moved += T[:3, 3]
    return moved


def registered_cloud(stamp: float, odom_frame: str, points_sensor: np.ndarray, T_odom_base: np.ndarray,
                     T_base_sensor: np.ndarray):
    """sensor_msgs/PointCloud2 (x, y, z float32) of the registered scan in odom."""
    from dbicp_ros.pointcloud2 import create_cloud

    return create_cloud(make_header(stamp, odom_frame),
                        registered_points(points_sensor, T_odom_base, T_base_sensor))


def transform_values(T: np.ndarray) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """(translation (x, y, z) m, rotation (x, y, z, w)) of a 4x4 transform, for
    geometry_msgs/Transform."""
    T = se3.check_transform(np.asarray(T, float), "transform")
    q = se3.rotation_to_quaternion(T[:3, :3])
    return tuple(float(v) for v in T[:3, 3]), tuple(float(v) for v in q)


def transform_stamped(stamp: float, odom_frame: str, base_frame: str, T_odom_base: np.ndarray):
    """geometry_msgs/TransformStamped odom_frame -> base_frame (the pose of base_frame)."""
    from geometry_msgs.msg import TransformStamped

    (x, y, z), (qx, qy, qz, qw) = transform_values(T_odom_base)
    message = TransformStamped(header=make_header(stamp, odom_frame), child_frame_id=str(base_frame))
    translation, rotation = message.transform.translation, message.transform.rotation
    translation.x, translation.y, translation.z = x, y, z
    rotation.x, rotation.y, rotation.z, rotation.w = qx, qy, qz, qw
    return message


def tf_message_type():
    """tf2_msgs/TFMessage, or None where tf2_msgs is not installed (no ROS installation)."""
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:
        return None
    return TFMessage


class LiveTopics:
    """The publishers of the live topics a node's settings switch on (none: `enabled` is
    False and the node never calls `publish`). `publish(update, points, resets)` after
    each odometry message; the path is cleared when `resets` (the odometry's reset count)
    changes."""

    def __init__(self, node, settings) -> None:
        from nav_msgs.msg import Path
        from sensor_msgs.msg import PointCloud2
        from visualization_msgs.msg import Marker
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        live, frames = settings.live, settings.frames
        self.odom_frame, self.base_frame = frames.odom_frame, frames.base_frame
        self.T_base_sensor = settings.T_base_sensor
        self.path = node.create_publisher(Path, live.path_topic, 10) if live.publish_path else None
        self.scan = (node.create_publisher(PointCloud2, live.registered_scan_topic, 5)
                     if live.publish_registered_scan else None)
        self.marker = (node.create_publisher(Marker, live.covariance_marker_topic, 10)
                       if live.publish_covariance_marker else None)
        self.tf_unavailable = False
        self.tf = None
        if live.publish_tf:
            TFMessage = tf_message_type()
            self.tf_unavailable = TFMessage is None
            if TFMessage is not None:
                self._tf_type = TFMessage
                self.tf = node.create_publisher(TFMessage, TF_TOPIC, QoSProfile(
                    depth=TF_DEPTH, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))
        self._poses: deque = deque(maxlen=live.path_max_poses)
        self._resets = 0

    @property
    def enabled(self) -> bool:
        return any(p is not None for p in (self.path, self.scan, self.marker, self.tf))

    def publishers(self) -> list:
        """The publishers that exist, for the start-up log."""
        return [p for p in (self.path, self.scan, self.marker, self.tf) if p is not None]

    def publish(self, update, points_sensor: np.ndarray, resets: int) -> None:
        """The enabled topics of one odometry update (OdometryUpdate: stamp, T_odom_base,
        cov_odom_base) and the scan's sensor-frame points."""
        stamp, T = update.stamp, update.T_odom_base
        if self.path is not None:
            if resets != self._resets:
                self._poses.clear()
                self._resets = resets
            self._poses.append(pose_stamped(stamp, self.odom_frame, T))
            self.path.publish(path_message(stamp, self.odom_frame, self._poses))
        if self.scan is not None:
            self.scan.publish(registered_cloud(stamp, self.odom_frame, points_sensor, T, self.T_base_sensor))
        if self.marker is not None:
            self.marker.publish(covariance_marker(stamp, self.odom_frame, T, update.cov_odom_base))
        if self.tf is not None:
            self.tf.publish(self._tf_type(transforms=[transform_stamped(stamp, self.odom_frame, self.base_frame, T)]))

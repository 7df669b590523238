"""odometry.mcap: what the node would have published for the replayed scans, stamped like
the input scans, so that Foxglove shows a replay as it shows the node.

Odometry and PoseWithCovarianceStamped (the node's conversions, ros/conversions.py), the
live topics (ros/live_topics.py: the path, at most once a second of stamps, the covariance
ellipsoid, odom -> base_link on /tf) and, with publish_registered_scan, the registered
scans; topic names and frames from the settings. Serialised to CDR by rclpy (/tf through
rosbags' typestore) and written with rosbags' rosbag2 writer (MCAP storage, ROS 2 Jazzy
definitions) as one .mcap file that Foxglove opens and `ros2 bag play` plays.
"""
from __future__ import annotations

import shutil
import tempfile
from collections import deque
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from dbicp_ros.pipeline import PairRecord

NODE_NAME = "covariance_node"
PATH_PERIOD_S = 1.0  # each Path holds the whole path: one a second keeps the file linear in its length


def resolve_topic(name: str, node_name: str = NODE_NAME) -> str:
    """The absolute topic a node parameter names: `~/x` -> `/node/x`, `x` -> `/x`."""
    if name.startswith("~"):
        return f"/{node_name}{name[1:]}"
    return name if name.startswith("/") else f"/{name}"


def write_odometry_mcap(path: Path, records: Sequence[PairRecord], settings,
                        scan_points: Callable[[int], np.ndarray] | None = None) -> int:
    """Write the records with a pose (constant-velocity mode) to `path` (.mcap), atomically
    (built in a temporary folder beside it, then renamed). `settings`: the replay's
    NodeSettings (topics, frames, extrinsic, path_max_poses); `scan_points(index)`: the
    sensor-frame points of scan `index`, for the registered scans (None: none written).
    Returns the message count."""
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from dbicp_ros.ros import live_topics as live
    from dbicp_ros.ros.conversions import make_odometry_msg, make_pose_with_covariance_stamped

    path = Path(path)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    topics, frames = settings.topics, settings.frames
    odom_frame, base_frame = frames.odom_frame, frames.base_frame
    workdir = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.stem}."))
    count = 0
    try:
        bag_dir = workdir / "bag"
        writer = Writer(bag_dir, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        try:
            def connection(topic: str, msgtype: str):
                return writer.add_connection(resolve_topic(topic), msgtype, typestore=typestore)

            odom = connection(topics.odom_topic, "nav_msgs/msg/Odometry")
            pose = connection(topics.pose_topic, "geometry_msgs/msg/PoseWithCovarianceStamped")
            path_topic = connection(settings.live.path_topic, "nav_msgs/msg/Path")
            marker = connection(settings.live.covariance_marker_topic, "visualization_msgs/msg/Marker")
            tf = connection(live.TF_TOPIC, "tf2_msgs/msg/TFMessage")
            scan = (connection(settings.live.registered_scan_topic, "sensor_msgs/msg/PointCloud2")
                    if scan_points is not None else None)
            poses: deque = deque(maxlen=settings.live.path_max_poses)
            resets, path_written = None, None
            with_pose = [r for r in records if r.T_odom_base is not None]
            for k, record in enumerate(with_pose):
                stamp, T = record.stamp, record.T_odom_base
                stamp_ns = int(round(stamp * 1e9))
                messages = [
                    (odom, serialize_message(make_odometry_msg(stamp, odom_frame, base_frame, T,
                                                               record.cov_odom_base, record.twist, record.cov_twist))),
                    (pose, serialize_message(make_pose_with_covariance_stamped(stamp, odom_frame, T,
                                                                               record.cov_odom_base))),
                    (marker, serialize_message(live.covariance_marker(stamp, odom_frame, T, record.cov_odom_base))),
                    (tf, _tf_cdr(typestore, stamp, odom_frame, base_frame, T)),
                ]
                if record.odometry_resets != resets:
                    poses.clear()
                    resets = record.odometry_resets
                poses.append(live.pose_stamped(stamp, odom_frame, T))
                if path_written is None or stamp - path_written >= PATH_PERIOD_S or k == len(with_pose) - 1:
                    messages.append((path_topic, serialize_message(live.path_message(stamp, odom_frame, poses))))
                    path_written = stamp
                if scan is not None:
                    messages.append((scan, serialize_message(live.registered_cloud(
                        stamp, odom_frame, scan_points(record.index), T, settings.T_base_sensor))))
                for conn, data in messages:
                    writer.write(conn, stamp_ns, data)
                count += len(messages)
        finally:
            writer.close()
        (mcap_file,) = bag_dir.glob("*.mcap")
        mcap_file.chmod(0o644)
        mcap_file.replace(path)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    return count


def _tf_cdr(typestore, stamp: float, odom_frame: str, base_frame: str, T: np.ndarray) -> memoryview:
    """tf2_msgs/TFMessage odom -> base_link in CDR, built with rosbags' types (rclpy has
    no tf2_msgs without a ROS installation)."""
    from dbicp_ros.ros.live_topics import transform_values

    types = typestore.types
    (x, y, z), (qx, qy, qz, qw) = transform_values(T)
    total_ns = int(round(stamp * 1e9))
    header = types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=total_ns // 1_000_000_000, nanosec=total_ns % 1_000_000_000),
        frame_id=odom_frame)
    transform = types["geometry_msgs/msg/Transform"](
        translation=types["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
        rotation=types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))
    message = types["tf2_msgs/msg/TFMessage"](transforms=[types["geometry_msgs/msg/TransformStamped"](
        header=header, child_frame_id=base_frame, transform=transform)])
    return typestore.serialize_cdr(message, "tf2_msgs/msg/TFMessage")

"""odometry.mcap: the nav_msgs/Odometry and geometry_msgs/PoseWithCovarianceStamped messages
the node would have published for the replayed scans, stamped like the input scans.

The messages are built by the node's own conversions (dbicp_ros.ros.conversions:
make_odometry_msg, make_pose_with_covariance_stamped; so the covariance convention is the
node's: pose covariance about the odom axes, twist covariance in base_link), serialised to
CDR by rclpy and written with rosbags' rosbag2 writer (MCAP storage, ROS 2 Jazzy message
definitions), as one self-contained .mcap file that Foxglove opens and `ros2 bag play`
plays. Bag time = header stamp.
"""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Sequence

from dbicp_ros.pipeline import PairRecord

NODE_NAME = "covariance_node"


def resolve_topic(name: str, node_name: str = NODE_NAME) -> str:
    """The absolute topic a node parameter names: `~/x` -> `/node/x`, `x` -> `/x`."""
    if name.startswith("~"):
        return f"/{node_name}{name[1:]}"
    return name if name.startswith("/") else f"/{name}"


def write_odometry_mcap(path: Path, records: Sequence[PairRecord], odom_frame: str, base_frame: str,
                        odom_topic: str = "~/odom", pose_topic: str = "~/pose") -> int:
    """Write the records with a pose (constant-velocity mode) to `path` (.mcap), atomically
    (built in a temporary folder beside it, then renamed). Returns the message count."""
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from dbicp_ros.ros.conversions import make_odometry_msg, make_pose_with_covariance_stamped

    path = Path(path)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    workdir = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.stem}."))
    count = 0
    try:
        bag_dir = workdir / "bag"
        writer = Writer(bag_dir, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        try:
            odom = writer.add_connection(resolve_topic(odom_topic), "nav_msgs/msg/Odometry", typestore=typestore)
            pose = writer.add_connection(resolve_topic(pose_topic), "geometry_msgs/msg/PoseWithCovarianceStamped",
                                         typestore=typestore)
            for record in records:
                if record.T_odom_base is None:
                    continue
                stamp_ns = int(round(record.stamp * 1e9))
                writer.write(odom, stamp_ns, serialize_message(make_odometry_msg(
                    record.stamp, odom_frame, base_frame, record.T_odom_base, record.cov_odom_base,
                    record.twist, record.cov_twist)))
                writer.write(pose, stamp_ns, serialize_message(make_pose_with_covariance_stamped(
                    record.stamp, odom_frame, record.T_odom_base, record.cov_odom_base)))
                count += 2
        finally:
            writer.close()
        (mcap_file,) = bag_dir.glob("*.mcap")
        mcap_file.chmod(0o644)
        mcap_file.replace(path)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    return count

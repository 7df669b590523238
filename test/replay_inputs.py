"""Recordings for the replay tests: one short simulated drive written in every input format
the replay reads, with each ground-truth message type.

- `simulate(num_scans, seed, range_noise)`: sweeps of a street drive (VLP-16, 10 Hz) with
  their exact poses T_world_sensor; stamps start at 100 s.
- `write_bag(path, scans, storage, gt_type)`: rosbag2 (storage "sqlite3" / "mcap") or ROS 1
  ("ros1", a .bag file) with /points (PointCloud2, the sensor frame) and /ground_truth of
  `gt_type` (Odometry, PoseStamped or PoseWithCovarianceStamped, pose of the sensor in map).
- `write_kitti(folder, scans)`: a KITTI odometry sequence (velodyne/*.bin, calib.txt,
  poses.txt, times.txt) through the simulator's KittiWriter.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dbicp_ros import se3

GT_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped")
FRAME = "lidar"


def simulate(num_scans: int = 6, seed: int = 3, range_noise: float | None = None,
             sensor_name: str = "vlp16", world: str = "street"):
    """(sweeps) of a short simulated drive (dbicp_ros.sim)."""
    from dbicp_ros.sim.sensors import get_sensor
    from dbicp_ros.sim.sequence import make_simulated_sequence

    sensor = get_sensor(sensor_name)
    if range_noise is not None:
        sensor = sensor.replace(range_noise_std=range_noise)
    sequence = make_simulated_sequence(world, sensor.replace(frame_id=FRAME), num_scans, seed,
                                       speed_range=(3.0, 6.0), world_length=200.0)
    scans = list(sequence.sweeps())
    for scan in scans:
        scan.stamp += 100.0
    return scans


def _pose_message(types, header, T: np.ndarray, gt_type: str):
    x, y, z, w = se3.rotation_to_quaternion(T[:3, :3])
    pose = types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        orientation=types["geometry_msgs/msg/Quaternion"](x=float(x), y=float(y), z=float(z), w=float(w)))
    if gt_type == "geometry_msgs/msg/PoseStamped":
        return types[gt_type](header=header, pose=pose)
    with_covariance = types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
    if gt_type == "geometry_msgs/msg/PoseWithCovarianceStamped":
        return types[gt_type](header=header, pose=with_covariance)
    vector = types["geometry_msgs/msg/Vector3"]
    twist = types["geometry_msgs/msg/TwistWithCovariance"](
        twist=types["geometry_msgs/msg/Twist"](linear=vector(x=0.0, y=0.0, z=0.0), angular=vector(x=0.0, y=0.0, z=0.0)),
        covariance=np.zeros(36))
    return types[gt_type](header=header, child_frame_id=FRAME, pose=with_covariance, twist=twist)


def write_bag(path: Path, scans, storage: str = "mcap", gt_type: str = GT_TYPES[0],
              points_topic: str = "/points", gt_topic: str | None = "/ground_truth",
              gt_stamps_from: int = 0, time_field: str | None = None) -> Path:
    """Write the sweeps as a bag (module docstring); ground truth for scans from
    `gt_stamps_from` on only (to test uncovered scans); gt_topic None writes none;
    `time_field` names a per-point float32 field of the sweeps' times (seconds from the
    stamp), none by default."""
    from rosbags.typesys import Stores, get_typestore

    from dbicp_ros.pointcloud2 import create_cloud_rosbags

    path = Path(path)
    if storage == "ros1":
        from rosbags.rosbag1 import Writer

        typestore = get_typestore(Stores.ROS1_NOETIC)
        writer = Writer(path)
        serialize = typestore.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        typestore = get_typestore(Stores.ROS2_JAZZY)
        plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
        writer = Writer(path, version=Writer.VERSION_LATEST, storage_plugin=plugin)
        serialize = typestore.serialize_cdr
    types = typestore.types
    writer.open()
    try:
        clouds = writer.add_connection(points_topic, "sensor_msgs/msg/PointCloud2", typestore=typestore)
        poses = None if gt_topic is None else writer.add_connection(gt_topic, gt_type, typestore=typestore)
        for k, scan in enumerate(scans):
            stamp_ns = int(round(scan.stamp * 1e9))
            time_type = types["builtin_interfaces/msg/Time"]
            stamp = time_type(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
            header_type = types["std_msgs/msg/Header"]
            header = (header_type(seq=k, stamp=stamp, frame_id=FRAME) if storage == "ros1"
                      else header_type(stamp=stamp, frame_id=FRAME))
            fields = {"intensity": scan.intensity.astype(np.float32)}
            if time_field is not None:
                fields[time_field] = scan.time.astype(np.float32)
            cloud = create_cloud_rosbags(typestore, header, scan.points, fields)
            writer.write(clouds, stamp_ns, serialize(cloud, "sensor_msgs/msg/PointCloud2"))
            if poses is not None and k >= gt_stamps_from:
                map_header = (header_type(seq=k, stamp=stamp, frame_id="map") if storage == "ros1"
                              else header_type(stamp=stamp, frame_id="map"))
                writer.write(poses, stamp_ns, serialize(_pose_message(types, map_header, scan.T_world_sensor,
                                                                      gt_type), gt_type))
    finally:
        writer.close()
    return path


def write_kitti(folder: Path, scans) -> Path:
    """A KITTI sequence folder of the sweeps."""
    from dbicp_ros.sim.writers import KittiWriter

    with KittiWriter(folder) as writer:
        for scan in scans:
            writer.write(scan)
    return Path(folder)

"""Write simulated sweeps as a KITTI odometry sequence folder or as a rosbag2.

KITTI folder (readable by `dbicp_ros.readers.kitti.KittiSequence`): velodyne/NNNNNN.bin
(float32 x, y, z, intensity, LiDAR frame, metres), calib.txt (Tr = T_cam0_lidar),
poses.txt (the LiDAR poses in KITTI's camera convention, first pose the identity) and
times.txt. rosbag2 (sqlite3 or mcap, ROS 2 Jazzy types): /points (PointCloud2 in the
sensor frame with x, y, z, intensity, ring, time) and /ground_truth (Odometry, pose
T_map_sensor, sensor-frame twist, zero covariances) at the same stamps; message log times
equal the header stamps. Layouts in full: docs/architecture.md.
"""
from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from dbicp_ros import se3
from dbicp_ros.errors import ConfigError
from dbicp_ros.readers.pose_files import write_kitti_poses
from dbicp_ros.pointcloud2 import create_cloud_rosbags
from dbicp_ros.sim.raycast import Scan


def _kitti_like_tr() -> np.ndarray:
    """T_cam0_lidar close to KITTI's: camera axes (x right, y down, z forward) from LiDAR
    axes (x forward, y left, z up), a few tenths of a degree of misalignment, and the
    LiDAR 0.29 m behind and 0.05 m above cam0 (translation in cam0 coordinates)."""
    axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    misalignment = se3.exp_so3(np.radians([0.41, -0.02, 0.46]))
    Tr = np.eye(4)
    Tr[:3, :3] = misalignment @ axes
    Tr[:3, 3] = (-0.0120, -0.0540, -0.2922)
    return Tr


KITTI_TR = _kitti_like_tr()
"""Default T_cam0_lidar of the written calib.txt."""

# KITTI-like rectified projection matrices (focal 718.856 px, 0.54 m stereo baseline);
# only written so that calib.txt has the usual keys, nothing here projects into images.
_KITTI_P = {
    "P0": [718.856, 0.0, 607.1928, 0.0, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P1": [718.856, 0.0, 607.1928, -386.1448, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P2": [718.856, 0.0, 607.1928, 45.38225, 0.0, 718.856, 185.2157, -0.1130887, 0.0, 0.0, 1.0, 0.003779761],
    "P3": [718.856, 0.0, 607.1928, -337.2877, 0.0, 718.856, 185.2157, 2.369057, 0.0, 0.0, 1.0, 0.004915215],
}


def lidar_to_camera_poses(T_world_lidar: np.ndarray, Tr: np.ndarray = KITTI_TR) -> np.ndarray:
    """KITTI camera poses (n, 4, 4) from LiDAR poses (n, 4, 4): T_cam0_cami = Tr T_lidar0_lidari Tr^-1
    with T_lidar0_lidari = T_world_lidar0^-1 T_world_lidari."""
    T_world_lidar = np.asarray(T_world_lidar, dtype=float)
    relative = se3.inverse(T_world_lidar[0]) @ T_world_lidar
    return Tr @ relative @ se3.inverse(Tr)


class KittiWriter:
    """Streams sweeps into the KITTI sequence `folder` (created; a velodyne/ that already
    holds .bin files is refused). `write(scan)` adds one scan; `close()` (or leaving the
    `with` block) writes calib.txt, poses.txt and times.txt."""

    def __init__(self, folder, Tr: np.ndarray = KITTI_TR) -> None:
        self.folder = Path(folder)
        self.velodyne = self.folder / "velodyne"
        if self.velodyne.is_dir() and any(self.velodyne.glob("*.bin")):
            raise ConfigError(f"{self.velodyne} already holds .bin scans; choose an empty output folder")
        self.Tr = np.asarray(Tr, dtype=float)
        if self.Tr.shape != (4, 4):
            raise ValueError(f"Tr must be a (4, 4) transform, got {self.Tr.shape}")
        self.velodyne.mkdir(parents=True, exist_ok=True)
        self._stamps: list[float] = []
        self._poses: list[np.ndarray] = []

    def write(self, scan: Scan) -> None:
        cloud = np.column_stack([scan.points, scan.intensity]).astype(np.float32)
        cloud.tofile(self.velodyne / f"{len(self._poses):06d}.bin")
        self._stamps.append(scan.stamp)
        self._poses.append(scan.T_world_sensor)

    def close(self) -> int:
        """Write the text files; returns the number of scans."""
        if not self._poses:
            raise ValueError(f"{self.folder}: no scans were written")
        calib = [f"{key}: " + " ".join(f"{v:.12e}" for v in values) for key, values in _KITTI_P.items()]
        calib.append("Tr: " + " ".join(f"{v:.12e}" for v in self.Tr[:3].reshape(-1)))
        (self.folder / "calib.txt").write_text("\n".join(calib) + "\n")
        write_kitti_poses(self.folder / "poses.txt", lidar_to_camera_poses(np.stack(self._poses), self.Tr))
        times = np.asarray(self._stamps) - self._stamps[0]
        (self.folder / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))
        return len(self._poses)

    def __enter__(self) -> "KittiWriter":
        return self

    def __exit__(self, exc_type, *_) -> None:
        if exc_type is None:
            self.close()


def write_kitti_sequence(folder, scans: Iterable[Scan], Tr: np.ndarray = KITTI_TR) -> int:
    """Write the sweeps into the KITTI sequence `folder`; returns the number written."""
    writer = KittiWriter(folder, Tr)
    for scan in scans:
        writer.write(scan)
    return writer.close()


STORAGES = ("sqlite3", "mcap")


class Rosbag2Writer:
    """Streams sweeps into a new rosbag2 directory `path` (must not exist) with `storage`
    "sqlite3" or "mcap": `write(scan, twist)` adds a PointCloud2 on `points_topic` and the
    ground-truth Odometry on `ground_truth_topic`; use it as a context manager."""

    def __init__(self, path, frame_id: str, *, storage: str = "sqlite3", points_topic: str = "/points",
                 ground_truth_topic: str = "/ground_truth", map_frame: str = "map") -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        if storage not in STORAGES:
            raise ConfigError(f"unknown rosbag2 storage {storage!r}; use one of {', '.join(STORAGES)}")
        self.path = Path(path)
        if self.path.exists():
            raise ConfigError(f"{self.path} already exists; rosbag2 writes a new directory")
        self.frame_id, self.map_frame = frame_id, map_frame
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
        self._writer = Writer(self.path, version=Writer.VERSION_LATEST, storage_plugin=plugin)
        self._writer.open()
        self._clouds = self._writer.add_connection(points_topic, "sensor_msgs/msg/PointCloud2",
                                                   typestore=self.typestore)
        self._odometry = self._writer.add_connection(ground_truth_topic, "nav_msgs/msg/Odometry",
                                                     typestore=self.typestore)
        self.count = 0

    def write(self, scan: Scan, twist: np.ndarray | None = None) -> None:
        """Add one sweep; `twist` (6,) is the sensor-frame velocity [v; omega], m/s and
        rad/s, for the Odometry (zeros when None)."""
        types = self.typestore.types
        stamp_ns = int(round(scan.stamp * 1e9))
        if stamp_ns < 0:
            raise ValueError(f"scan {self.count}: negative stamp {scan.stamp} s cannot go into a bag")
        stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000,
                                                      nanosec=stamp_ns % 1_000_000_000)
        header = types["std_msgs/msg/Header"](stamp=stamp, frame_id=self.frame_id)
        cloud = create_cloud_rosbags(
            self.typestore, header, scan.points,
            {"intensity": scan.intensity.astype(np.float32), "ring": scan.ring.astype(np.uint16),
             "time": scan.time.astype(np.float32)})
        self._writer.write(self._clouds, stamp_ns,
                           self.typestore.serialize_cdr(cloud, "sensor_msgs/msg/PointCloud2"))
        twist = np.zeros(6) if twist is None else np.asarray(twist, dtype=float).reshape(6)
        odometry = _odometry(types, stamp, self.map_frame, self.frame_id, scan.T_world_sensor, twist)
        self._writer.write(self._odometry, stamp_ns,
                           self.typestore.serialize_cdr(odometry, "nav_msgs/msg/Odometry"))
        self.count += 1

    def close(self) -> int:
        """Finish the bag; returns the number of sweeps written."""
        self._writer.close()
        return self.count

    def __enter__(self) -> "Rosbag2Writer":
        return self

    def __exit__(self, *_) -> None:
        self.close()


def write_rosbag2(path, scans: Iterable[Scan], frame_id: str, *, storage: str = "sqlite3",
                  twists: np.ndarray | None = None, **topics) -> int:
    """Write the sweeps as a rosbag2 (see `Rosbag2Writer`); `twists` (n, 6) optional.
    Returns the number of sweeps written."""
    with Rosbag2Writer(path, frame_id, storage=storage, **topics) as writer:
        for index, scan in enumerate(scans):
            writer.write(scan, None if twists is None else twists[index])
    return writer.count


def _odometry(types, stamp, map_frame: str, child_frame: str, T: np.ndarray, twist: np.ndarray):
    x, y, z, w = se3.rotation_to_quaternion(T[:3, :3])
    pose = types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        orientation=types["geometry_msgs/msg/Quaternion"](x=float(x), y=float(y), z=float(z), w=float(w)))
    vector = types["geometry_msgs/msg/Vector3"]
    velocity = types["geometry_msgs/msg/Twist"](linear=vector(x=float(twist[0]), y=float(twist[1]), z=float(twist[2])),
                                                angular=vector(x=float(twist[3]), y=float(twist[4]), z=float(twist[5])))
    return types["nav_msgs/msg/Odometry"](
        header=types["std_msgs/msg/Header"](stamp=stamp, frame_id=map_frame),
        child_frame_id=child_frame,
        pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=types["geometry_msgs/msg/TwistWithCovariance"](twist=velocity, covariance=np.zeros(36)))

"""rosbag2 (sqlite3, mcap) and ROS 1 bag reader, through rosbags.highlevel.AnyReader.

Scans come from one sensor_msgs/PointCloud2 topic, decoded by dbicp_ros.pointcloud2;
ground truth, optionally, from an Odometry, PoseStamped or PoseWithCovarianceStamped topic,
interpolated to the scan stamps (dbicp_ros.readers.ground_truth). Stamps are header
stamps (or the bag's receive times, stamp_source="bag"). The ground truth is T_world_gt;
when its body is not the cloud's frame, pass the extrinsic T_gtframe_lidar. Opening the
bag indexes the cloud messages (stamps only) and reads the ground-truth topic; seq[i]
fetches one message through the storage's index, so memory stays at one cloud. Types,
frames and laziness in full: docs/architecture.md.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from dbicp_ros import pointcloud2
from dbicp_ros.errors import ConfigError, InputError
from dbicp_ros.readers.ground_truth import (OUT_OF_RANGE_POLICIES, attach_stamped_poses,
                                             check_transform)
from dbicp_ros.readers.pose_files import pose_from_quaternion
from dbicp_ros.readers.scan import ScanSequence

LOGGER = logging.getLogger(__name__)

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_WITH_COVARIANCE_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
GROUND_TRUTH_TYPES = (ODOMETRY, POSE_STAMPED, POSE_WITH_COVARIANCE_STAMPED)
GT_TOPIC_AUTO = "auto"
STAMP_SOURCES = ("header", "bag")


def is_bag(path: Path) -> bool:
    """A rosbag2 folder (metadata.yaml), a bare .mcap / .db3 file, or a ROS 1 .bag file."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.is_file() and path.suffix in (".bag", ".mcap", ".db3")


def _open_reader(path: Path):
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    if not is_bag(path):
        raise InputError(f"{path} is not a bag: expected a rosbag2 folder with metadata.yaml, "
                         "a .mcap / .db3 file or a ROS 1 .bag file")
    reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY))
    try:
        reader.open()
    except (AnyReaderError, FileNotFoundError) as err:
        raise InputError(f"{path}: cannot open the bag: {err}") from None
    return reader


def ground_truth_topics(topics: dict) -> list[tuple[str, str]]:
    """(name, msgtype) of every topic of a ground-truth type (GROUND_TRUTH_TYPES), sorted by
    name; `topics` is rosbags' {name: TopicInfo}."""
    return sorted((name, info.msgtype) for name, info in topics.items() if info.msgtype in GROUND_TRUTH_TYPES)


def bag_topics(path) -> dict[str, str]:
    """Topic name -> message type of every topic in the bag at `path` (ValueError when it
    cannot be opened)."""
    reader = _open_reader(Path(path))
    try:
        return {name: info.msgtype for name, info in sorted(reader.topics.items())}
    finally:
        reader.close()


def ns_to_seconds(stamps_ns: np.ndarray) -> np.ndarray:
    """Integer nanoseconds to float64 seconds, whole seconds and the rest converted apart."""
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    return (stamps_ns // 1_000_000_000).astype(np.float64) + (stamps_ns % 1_000_000_000) * 1e-9


def _stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _message_pose(msg, msgtype: str, where: str) -> np.ndarray:
    pose = msg.pose if msgtype == POSE_STAMPED else msg.pose.pose
    p, q = pose.position, pose.orientation
    return pose_from_quaternion((p.x, p.y, p.z), (q.x, q.y, q.z, q.w), where)


class RosbagSequence(ScanSequence):
    """Scans of a PointCloud2 topic in a rosbag2 or ROS 1 bag, ground truth from a pose topic.

    path:            rosbag2 folder, .mcap / .db3 file, or ROS 1 .bag file.
    cloud_topic:     PointCloud2 topic; None picks the only PointCloud2 topic of the bag.
    gt_topic:        Odometry / PoseStamped / PoseWithCovarianceStamped topic, None (no
                     ground truth) or GT_TOPIC_AUTO ("auto"): the only topic of those types
                     in the bag (none there: no ground truth; several: InputError listing
                     them, pass one).
    T_gtframe_lidar: fixed (4,4) extrinsic, LiDAR -> ground-truth body frame.
    stamp_source:    "header" (default) or "bag" (receive times), for clouds and poses.
    out_of_range:    "drop" (default, logged) or "error" for scans outside the ground truth.
    frame_id:        overrides the clouds' header.frame_id.
    Scan.extra holds every scalar PointCloud2 field other than x, y, z (e.g. "intensity",
    "ring", "t") as float64; Scan.stamp is seconds of the chosen clock."""

    def __init__(self, path, cloud_topic: str | None = None, gt_topic: str | None = None,
                 T_gtframe_lidar=None, stamp_source: str = "header",
                 out_of_range: str = "drop", frame_id: str | None = None) -> None:
        self.path = Path(path)
        if stamp_source not in STAMP_SOURCES:
            raise ConfigError(f"stamp_source must be one of {STAMP_SOURCES}, got {stamp_source!r}")
        if out_of_range not in OUT_OF_RANGE_POLICIES:
            raise ConfigError(f"out_of_range must be one of {OUT_OF_RANGE_POLICIES}, "
                             f"got {out_of_range!r}")
        if T_gtframe_lidar is not None:
            T_gtframe_lidar = check_transform(T_gtframe_lidar, "T_gtframe_lidar")
        self.stamp_source = stamp_source
        self._reader = None
        reader = _open_reader(self.path)
        try:
            self.cloud_topic = self._choose_cloud_topic(reader, cloud_topic)
            stamps_ns, cloud_frame_id = self._index_clouds(reader)
            super().__init__(ns_to_seconds(stamps_ns), frame_id or cloud_frame_id, str(self.path))
            gt_topic = self._choose_gt_topic(reader, gt_topic)
            self.gt_topic = gt_topic
            self.gt_frame_id: str | None = None
            if gt_topic is not None:
                stamps_gt, poses_gt = self._read_ground_truth(reader, gt_topic, cloud_frame_id,
                                                              T_gtframe_lidar)
                attach_stamped_poses(self, stamps_gt, poses_gt, f"{self.path}:{gt_topic}",
                                     T_gtframe_lidar, out_of_range)
        finally:
            reader.close()

    # -- indexing ----------------------------------------------------------------------------
    def _topic_type(self, reader, topic: str, role: str, allowed: tuple[str, ...]) -> str:
        topics = reader.topics
        if topic not in topics:
            listing = ", ".join(f"{name} ({info.msgtype})" for name, info in sorted(topics.items()))
            raise InputError(f"{self.path}: {role} topic {topic!r} is not in the bag; topics: "
                             f"{listing or 'none'}")
        msgtype = topics[topic].msgtype
        if msgtype not in allowed:
            raise InputError(f"{self.path}: {role} topic {topic!r} has type {msgtype}, expected "
                             f"{' or '.join(allowed)}")
        return msgtype

    def _choose_cloud_topic(self, reader, cloud_topic: str | None) -> str:
        if cloud_topic is None:
            candidates = sorted(name for name, info in reader.topics.items()
                                if info.msgtype == POINTCLOUD2)
            if len(candidates) != 1:
                raise InputError(f"{self.path}: {len(candidates)} PointCloud2 topics "
                                 f"({', '.join(candidates) or 'none'}); pass cloud_topic")
            cloud_topic = candidates[0]
        self._topic_type(reader, cloud_topic, "cloud", (POINTCLOUD2,))
        return cloud_topic

    def _choose_gt_topic(self, reader, gt_topic: str | None) -> str | None:
        if gt_topic != GT_TOPIC_AUTO:
            return gt_topic
        candidates = ground_truth_topics(reader.topics)
        if len(candidates) > 1:
            raise InputError(f"{self.path}: {len(candidates)} ground-truth candidate topics "
                             f"({', '.join(f'{name} ({msgtype})' for name, msgtype in candidates)}); "
                             "pass gt_topic")
        if candidates:
            LOGGER.info("%s: ground truth from %s (%s), the only pose topic", self.path, *candidates[0])
            return candidates[0][0]
        return None

    def _connections(self, reader, topic: str) -> list:
        return [c for c in reader.connections if c.topic == topic]

    def _index_clouds(self, reader) -> tuple[np.ndarray, str]:
        """Fill self._index with (bag_ns, stamp_ns, occurrence) per scan, sorted by stamp."""
        entries: list[tuple[int, int, int]] = []
        seen: dict[tuple[int, int], int] = {}
        frame_ids: set[str] = set()
        for connection, bag_ns, raw in reader.messages(self._connections(reader, self.cloud_topic)):
            msg = reader.deserialize(raw, connection.msgtype)
            stamp_ns = _stamp_ns(msg) if self.stamp_source == "header" else int(bag_ns)
            key = (int(bag_ns), stamp_ns)
            occurrence = seen.get(key, 0)
            seen[key] = occurrence + 1
            entries.append((int(bag_ns), stamp_ns, occurrence))
            frame_ids.add(msg.header.frame_id)
        if not entries:
            raise InputError(f"{self.path}: cloud topic {self.cloud_topic!r} has no messages")
        if len(frame_ids) > 1:
            raise InputError(f"{self.path}: cloud topic {self.cloud_topic!r} mixes frames "
                             f"{sorted(frame_ids)}; scans of one sequence must share a frame")
        order = sorted(range(len(entries)), key=lambda k: entries[k][1])
        self._index = [entries[k] for k in order]
        stamps_ns = np.array([entry[1] for entry in self._index], dtype=np.int64)
        return stamps_ns, frame_ids.pop()

    def _read_ground_truth(self, reader, topic: str, cloud_frame_id: str, T_gtframe_lidar
                           ) -> tuple[np.ndarray, np.ndarray]:
        msgtype = self._topic_type(reader, topic, "ground-truth", GROUND_TRUTH_TYPES)
        stamps_ns, poses, bodies, worlds = [], [], set(), set()
        for connection, bag_ns, raw in reader.messages(self._connections(reader, topic)):
            msg = reader.deserialize(raw, connection.msgtype)
            stamp_ns = _stamp_ns(msg) if self.stamp_source == "header" else int(bag_ns)
            poses.append(_message_pose(msg, msgtype, f"{self.path}:{topic} at {stamp_ns} ns"))
            stamps_ns.append(stamp_ns)
            worlds.add(msg.header.frame_id)
            if msgtype == ODOMETRY:
                bodies.add(msg.child_frame_id)
        if not poses:
            raise InputError(f"{self.path}: ground-truth topic {topic!r} has no messages")
        if len(worlds) > 1:
            raise InputError(f"{self.path}: ground-truth topic {topic!r} mixes fixed frames "
                             f"{sorted(worlds)}")
        self.gt_frame_id = worlds.pop()
        mismatched = sorted(b for b in bodies if b and b != cloud_frame_id)
        if mismatched and T_gtframe_lidar is None:
            raise InputError(
                f"{self.path}: ground-truth topic {topic!r} gives poses of {mismatched}, the "
                f"clouds are in {cloud_frame_id!r}; pass T_gtframe_lidar (LiDAR -> "
                f"{mismatched[0]} extrinsic, numpy.eye(4) if the frames coincide)")
        return ns_to_seconds(np.asarray(stamps_ns, dtype=np.int64)), np.stack(poses)

    # -- reading -----------------------------------------------------------------------------
    def _open(self):
        if self._reader is None:
            self._reader = _open_reader(self.path)
        return self._reader

    def _read_frame(self, k: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        bag_ns, stamp_ns, occurrence = self._index[k]
        reader = self._open()
        connections = self._connections(reader, self.cloud_topic)
        found = -1
        for connection, _, raw in reader.messages(connections, start=bag_ns, stop=bag_ns + 1):
            msg = reader.deserialize(raw, connection.msgtype)
            if self.stamp_source == "header" and _stamp_ns(msg) != stamp_ns:
                continue
            found += 1
            if found == occurrence:
                return self._decode(msg)
        raise InputError(f"{self.path}: cloud message {k} of {self.cloud_topic!r} (bag time "
                         f"{bag_ns} ns) is no longer in the bag; was the file changed?")

    @staticmethod
    def _decode(msg) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        return pointcloud2.read_xyz_and_fields(msg)  # x, y, z and every scalar field

    # -- lifetime ----------------------------------------------------------------------------
    def close(self) -> None:
        """Close the bag (it reopens on the next seq[i])."""
        if self._reader is not None:
            reader, self._reader = self._reader, None
            reader.close()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_reader"] = None
        return state

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - never raise from a finaliser
            pass

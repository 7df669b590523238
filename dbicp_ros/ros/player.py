"""`dbicp play`: a recording's scans published as sensor_msgs/PointCloud2, to feed the node
without a ROS installation: a bag's messages as recorded (rosbag2 CDR as is, ROS 1
converted), or a KITTI or PCD folder's scans encoded (x, y, z and their scalar fields).

Paced by the recording's times (a bag's receive times, a folder's stamps) divided by
`rate`; header stamps as recorded, so a `loop` jumps back in time (the node resets on it).
QoS: keep last `depth`, volatile, best effort (sensor data) or reliable. Large scans need
the shipped Fast DDS profile (config/fastdds_shm.xml), used when none is set.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

from dbicp_ros.errors import ConfigError, InputError

RELIABILITIES = ("best_effort", "reliable")
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
WAIT_POLL_S = 0.05


@dataclass(frozen=True)
class PlayOptions:
    """topic (where to publish), points_topic (a bag's PointCloud2 topic; None: the only
    one), rate (speed factor, > 0), loop, start / end (message indices, end exclusive,
    None: all), reliability, depth, wait (for a subscriber before the first message),
    frame_id (None: the recording's), sequence (a KITTI root's sequence)."""

    topic: str = "points"
    points_topic: str | None = None
    rate: float = 1.0
    loop: bool = False
    start: int = 0
    end: int | None = None
    reliability: str = "best_effort"
    depth: int = 5
    wait: bool = True
    frame_id: str | None = None
    sequence: str | None = None

    def __post_init__(self) -> None:
        if not self.rate > 0.0:
            raise ConfigError(f"--rate must be > 0 (a speed factor, 1: as recorded), got {self.rate}")
        if self.reliability not in RELIABILITIES:
            raise ConfigError(f"--reliability must be one of {', '.join(RELIABILITIES)}, got {self.reliability!r}")
        if self.depth < 1:
            raise ConfigError(f"--depth must be >= 1, got {self.depth}")
        if self.start < 0 or (self.end is not None and self.end <= self.start):
            raise ConfigError(f"--start {self.start} / --end {self.end}: need 0 <= start < end")


@dataclass
class Recording:
    """What a player reads: `count` messages, `times` (s, pacing), `message(k)` the k-th
    as bytes (CDR) or an rclpy PointCloud2, `close()`."""

    name: str
    times: list[float]
    message: Callable[[int], object]
    close: Callable[[], None]

    @property
    def count(self) -> int:
        return len(self.times)


def open_recording(path: Path, options: PlayOptions) -> Recording:
    """The scans of `path`: a bag (readers.rosbag.is_bag) or a KITTI / PCD folder
    (readers.open_sequence); InputError for a missing or unreadable recording or topic."""
    from dbicp_ros.readers import detect_layout

    path = Path(path)
    try:
        layout = detect_layout(path, options.sequence)
    except ValueError as error:
        raise InputError(str(error)) from None
    if layout == "rosbag":
        if options.frame_id is not None:
            raise ConfigError(f"{path} is a bag: its messages are published as recorded; --frame-id applies to "
                              "KITTI and PCD folders")
        recording = _bag_recording(path, options.points_topic)
    elif options.points_topic is not None:
        raise ConfigError(f"{path} is a {layout} folder: --points-topic applies to bags only")
    else:
        recording = _folder_recording(path, options)
    end = recording.count if options.end is None else min(options.end, recording.count)
    if options.start >= recording.count:
        recording.close()
        raise ConfigError(f"--start {options.start} is outside the {recording.count} scans of {path}")
    first, message = options.start, recording.message
    return Recording(recording.name, recording.times[first:end], lambda k: message(k + first), recording.close)


def _bag_recording(path: Path, points_topic: str | None) -> Recording:
    from dbicp_ros.readers.rosbag import POINTCLOUD2, _open_reader

    try:
        reader = _open_reader(path)
    except ValueError as error:
        raise InputError(str(error)) from None
    except Exception as error:  # rosbags' own errors for a corrupt or truncated file
        raise InputError(f"{path}: cannot open the bag (corrupt or truncated?): "
                         f"{type(error).__name__}: {error}") from None
    clouds = sorted(name for name, info in reader.topics.items() if info.msgtype == POINTCLOUD2)
    topic = points_topic if points_topic is not None else (clouds[0] if len(clouds) == 1 else None)
    if topic is None or topic not in clouds:
        reader.close()
        listing = ", ".join(clouds) or "none"
        problem = (f"{points_topic!r} is not a PointCloud2 topic of the bag" if points_topic
                   else f"{len(clouds)} PointCloud2 topics")
        raise InputError(f"{path}: {problem} (PointCloud2 topics: {listing}); pass --points-topic")
    connections = [c for c in reader.connections if c.topic == topic]
    entries = [(int(bag_ns), connection) for connection, bag_ns, _ in reader.messages(connections)]

    def message(k: int):
        bag_ns, connection = entries[k]
        for found, _, raw in reader.messages([connection], start=bag_ns, stop=bag_ns + 1):
            return bytes(raw) if reader.is2 else _rclpy_cloud(reader.deserialize(raw, found.msgtype))
        raise InputError(f"{path}: message {k} of {topic!r} is no longer in the bag; was the file changed?")

    return Recording(f"{path.name}:{topic}", [bag_ns * 1e-9 for bag_ns, _ in entries], message, reader.close)


def _rclpy_cloud(ros1):
    """The rclpy PointCloud2 of a ROS 1 bag's message (its header's seq dropped)."""
    from builtin_interfaces.msg import Time
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header

    stamp = ros1.header.stamp
    cloud = PointCloud2(header=Header(stamp=Time(sec=int(stamp.sec), nanosec=int(stamp.nanosec)),
                                      frame_id=ros1.header.frame_id),
                        height=int(ros1.height), width=int(ros1.width), is_bigendian=bool(ros1.is_bigendian),
                        point_step=int(ros1.point_step), row_step=int(ros1.row_step), is_dense=bool(ros1.is_dense))
    cloud.fields = [PointField(name=f.name, offset=int(f.offset), datatype=int(f.datatype), count=int(f.count))
                    for f in ros1.fields]
    cloud.data = bytes(ros1.data)
    return cloud


def _folder_recording(path: Path, options: PlayOptions) -> Recording:
    import numpy as np

    from dbicp_ros.pointcloud2 import create_cloud
    from dbicp_ros.readers import open_sequence
    from dbicp_ros.ros.conversions import make_header

    extra = {"sequence": options.sequence} if options.sequence is not None else {}
    try:
        seq = open_sequence(path, **extra)
    except ValueError as error:
        raise InputError(str(error)) from None
    frame_id = options.frame_id or seq.frame_id
    stamps = [float(t) for t in seq.stamps]

    def message(k: int):
        scan = seq[k]
        columns = {name: np.asarray(values, np.float32) for name, values in scan.extra.items()}
        return create_cloud(make_header(scan.stamp, frame_id), scan.points, columns)

    return Recording(path.name, stamps, message, seq.close)


def default_profile() -> Path | None:
    """The shipped Fast DDS profile (share/dbicp_ros/config of the installed package, else
    the source tree's config/), or None."""
    from dbicp_ros.model_paths import models_directory

    profile = models_directory().parent / "config" / "fastdds_shm.xml"
    return profile if profile.is_file() else None


def use_default_profile() -> Path | None:
    """Set the shipped Fast DDS profile for this process when neither profile variable is
    set (before rclpy starts); returns it when it was set."""
    if any(os.environ.get(name) for name in PROFILE_VARIABLES):
        return None
    profile = default_profile()
    if profile is not None:
        for name in PROFILE_VARIABLES:
            os.environ[name] = str(profile)
    return profile


def play(path: Path, options: PlayOptions, ros_args: list[str] | None = None,
         on_event: Callable[[str], None] = print, progress: bool = True) -> int:
    """Publish the recording (module docstring) until its end (every loop with `loop`), a
    Ctrl-C or a SIGTERM; returns the number of messages published. `on_event` receives the
    one-line messages (waiting, looping, the summary)."""
    recording = open_recording(path, options)  # before rclpy: a bad recording is one line at once
    profile = use_default_profile()
    import rclpy
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    context = rclpy.Context()
    published = [0]  # counted as they go: a Ctrl-C or SIGTERM keeps the count
    try:
        rclpy.init(args=["dbicp_play", "--ros-args", *(ros_args or [])], context=context)
        node = rclpy.create_node("dbicp_play", context=context)
        try:
            reliability = (ReliabilityPolicy.RELIABLE if options.reliability == "reliable"
                           else ReliabilityPolicy.BEST_EFFORT)
            publisher = node.create_publisher(PointCloud2, options.topic, QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=options.depth, reliability=reliability,
                durability=DurabilityPolicy.VOLATILE))
            if profile is not None:
                on_event(f"Fast DDS profile {profile} (large scans; set FASTRTPS_DEFAULT_PROFILES_FILE to use another)")
            if options.wait:
                on_event(f"waiting for a subscriber on {publisher.topic_name} (--no-wait to publish at once; a "
                         f"node subscribing reliable matches only --reliability reliable)")
                while publisher.get_subscription_count() == 0 and context.ok():
                    time.sleep(WAIT_POLL_S)
            on_event(f"publishing {recording.count} scans of {recording.name} on {publisher.topic_name} "
                     f"({options.reliability}, x{options.rate:g}{', looping' if options.loop else ''})")
            _publish_loop(recording, publisher, options, context, on_event, progress, published)
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM: a player's normal end
            pass
        finally:
            node.destroy_node()
    finally:
        recording.close()
        context.try_shutdown()
    return published[0]


def _publish_loop(recording: Recording, publisher, options: PlayOptions, context, on_event, progress: bool,
                  published: list[int]) -> None:
    """Publish until the end (every loop with `loop`) or the context's shutdown; `published[0]`
    counts the messages sent."""
    from tqdm import tqdm

    loops = 0
    bar = tqdm(total=recording.count, unit="scan", desc="play", disable=not progress, dynamic_ncols=True)
    try:
        while context.ok():
            for k, delay in _schedule(recording.times, options.rate):
                if not context.ok():
                    return
                if delay > 0.0:
                    time.sleep(delay)
                publisher.publish(recording.message(k))
                published[0] += 1
                bar.update(1)
            loops += 1
            if not options.loop:
                break
            on_event(f"loop {loops} done: starting again from scan {options.start} (the stamps jump back)")
            bar.reset()
    finally:
        bar.close()


def _schedule(times: list[float], rate: float) -> Iterator[tuple[int, float]]:
    """(k, seconds to wait before message k) keeping message k at (times[k] - times[0]) /
    rate after the first, measured from when the first is sent; a late message goes at
    once (none is skipped)."""
    if not times:
        return
    start_wall, start_time = time.monotonic(), times[0]
    for k, t in enumerate(times):
        target = start_wall + max(t - start_time, 0.0) / rate
        yield k, max(target - time.monotonic(), 0.0)

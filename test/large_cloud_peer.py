"""Two ends of a large-PointCloud2 DDS link, for test_large_cloud_dds.py and
benchmarks/large_cloud_dds.py.

Run as a script it is a separate process (the DDS transport under test is between processes):

    python test/large_cloud_peer.py publish --topic T --count 10 --rate 5
        waits until a subscriber matches, publishes ``count`` clouds at ``rate`` Hz with
        sensor-data QoS (best effort, depth 5; ``--reliability reliable`` for reliable, depth
        5), lingers, prints one JSON line and exits (exit code 2 when no subscriber matched in
        time).
    python test/large_cloud_peer.py subscribe --topic T --count 10
        counts and checks clouds until ``count`` arrived or a line arrives on stdin (or stdin
        closes), then prints one JSON line {"received", "exact", "indices"}.

Cloud ``i`` carries ``header.stamp.sec = i`` and points drawn from ``numpy`` seed ``i``
(x, y, z, intensity float32, point_step 20 with 4 bytes of padding: 100k points = 2.0 MB),
so the receiver can check every value exactly. The ROS environment (ROS_DOMAIN_ID,
discovery range, FASTRTPS_DEFAULT_PROFILES_FILE) comes from the caller.
"""
from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import numpy as np

from dbicp_ros.pointcloud2 import create_cloud, read_points

FIELDS = ("x", "y", "z", "intensity")
POINT_STEP = 20


def cloud_points(index: int, num_points: int) -> np.ndarray:
    """The (num_points, 4) float32 x, y, z (metres), intensity of cloud ``index``."""
    rng = np.random.default_rng(index)
    points = rng.uniform(-60.0, 60.0, size=(num_points, 4)).astype(np.float32)
    points[:, 3] = rng.uniform(0.0, 255.0, size=num_points)
    return points


def cloud_message(index: int, num_points: int):
    """rclpy PointCloud2 of ``cloud_points(index, num_points)`` in frame ``lidar``."""
    from std_msgs.msg import Header

    points = cloud_points(index, num_points)
    header = Header(frame_id="lidar")
    header.stamp.sec = index
    return create_cloud(header, points[:, :3], {"intensity": points[:, 3]}, point_step=POINT_STEP)


def cloud_qos(reliability: str = "best_effort"):
    """Sensor-data QoS (keep last 5, volatile), best effort or reliable."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

    if reliability == "best_effort":
        return qos_profile_sensor_data
    if reliability == "reliable":
        qos = QoSProfile(depth=qos_profile_sensor_data.depth)
        qos.reliability = ReliabilityPolicy.RELIABLE
        qos.durability = qos_profile_sensor_data.durability
        return qos
    raise ValueError(f"reliability must be 'best_effort' or 'reliable', got {reliability!r}")


class CloudCounter:
    """Subscribes ``topic`` on ``node`` (sensor-data QoS, best effort unless ``reliability``
    is 'reliable'); records which cloud indices arrived and whether each decoded exactly to
    the points that were sent."""

    def __init__(self, node, topic: str, num_points: int, reliability: str = "best_effort"):
        from sensor_msgs.msg import PointCloud2

        self.num_points = num_points
        self.indices: list[int] = []
        self.mismatched: list[int] = []
        self.subscription = node.create_subscription(PointCloud2, topic, self._on_cloud, cloud_qos(reliability))

    def _on_cloud(self, msg) -> None:
        index = msg.header.stamp.sec
        decoded = read_points(msg, FIELDS, skip_nonfinite=False)
        expected = cloud_points(index, self.num_points).astype(np.float64)
        self.indices.append(index)
        if decoded.shape != expected.shape or not np.array_equal(decoded, expected):
            self.mismatched.append(index)

    def summary(self) -> dict:
        return {
            "received": len(set(self.indices)),
            "exact": len(set(self.indices) - set(self.mismatched)),
            "indices": sorted(set(self.indices)),
        }


def publish(args) -> int:
    import rclpy
    from sensor_msgs.msg import PointCloud2

    messages = [cloud_message(index, args.points) for index in range(args.count)]
    rclpy.init()
    node = rclpy.create_node("large_cloud_publisher")
    try:
        publisher = node.create_publisher(PointCloud2, args.topic, cloud_qos(args.reliability))
        start = time.monotonic()
        while publisher.get_subscription_count() < 1:
            if time.monotonic() - start > args.match_timeout:
                print(f"no subscriber matched {args.topic} within {args.match_timeout} s", file=sys.stderr)
                return 2
            time.sleep(0.02)
        matched_after_s = time.monotonic() - start
        time.sleep(args.settle)
        period = 1.0 / args.rate
        publish_start = time.monotonic()
        for index, msg in enumerate(messages):
            delay = publish_start + index * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            publisher.publish(msg)
        publish_s = time.monotonic() - publish_start
        time.sleep(args.linger)
        print(json.dumps({
            "published": len(messages),
            "bytes_per_message": len(messages[0].data) if messages else 0,
            "matched_after_s": round(matched_after_s, 3),
            "publish_s": round(publish_s, 3),
        }), flush=True)
        return 0
    finally:
        node.destroy_node()
        rclpy.shutdown()


def subscribe(args) -> int:
    import rclpy

    stop = threading.Event()

    def wait_for_stdin() -> None:
        sys.stdin.readline()
        stop.set()

    threading.Thread(target=wait_for_stdin, daemon=True).start()
    rclpy.init()
    node = rclpy.create_node("large_cloud_subscriber")
    try:
        counter = CloudCounter(node, args.topic, args.points, args.reliability)
        deadline = time.monotonic() + args.timeout
        print(json.dumps({"ready": True}), flush=True)
        while not stop.is_set() and len(set(counter.indices)) < args.count and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        print(json.dumps(counter.summary()), flush=True)
        return 0
    finally:
        node.destroy_node()
        rclpy.shutdown()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("role", choices=("publish", "subscribe"))
    parser.add_argument("--topic", default="/dbicp_large_cloud/points")
    parser.add_argument("--count", type=int, default=10, help="clouds to publish / to wait for")
    parser.add_argument("--points", type=int, default=100_000, help="points per cloud")
    parser.add_argument("--rate", type=float, default=5.0, help="publishing rate (Hz)")
    parser.add_argument("--match-timeout", type=float, default=10.0, help="s to wait for a subscriber")
    parser.add_argument("--settle", type=float, default=0.3, help="s between matching and publishing")
    parser.add_argument("--linger", type=float, default=1.0, help="s to stay alive after the last cloud")
    parser.add_argument("--reliability", choices=("best_effort", "reliable"), default="best_effort")
    parser.add_argument("--timeout", type=float, default=60.0, help="subscriber: s before giving up")
    args = parser.parse_args(argv)
    if args.count < 1 or args.points < 1 or args.rate <= 0:
        parser.error("--count and --points must be >= 1 and --rate > 0")
    return publish(args) if args.role == "publish" else subscribe(args)


if __name__ == "__main__":
    sys.exit(main())

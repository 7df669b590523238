"""Per-scan cost of the node's live topics (dbicp_ros/ros/live_topics.py), printed as JSON:
switched off (what the node runs after each odometry message: the `enabled` check), each
topic alone and all of them, on a real rclpy node (its own context, localhost discovery,
ROS_DOMAIN_ID from the environment) with a scan of --points points (an Ouster OS1-64 has
about 65k) and a path of --path-poses poses. Median and p95 over --scans scans after a
warm-up, milliseconds; the target is under 1 ms per scan while off.

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python benchmarks/bench_live_topics.py [--scans 200]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from types import SimpleNamespace

import numpy as np

from dbicp_ros import se3
from dbicp_ros.settings import LiveTopicSettings, NodeSettings

OFF_TARGET_MS = 1.0
CONFIGURATIONS = {
    "off": {},
    "path": {"publish_path": True},
    "registered_scan": {"publish_registered_scan": True},
    "covariance_marker": {"publish_covariance_marker": True},
    "tf": {"publish_tf": True},
    "all": {"publish_path": True, "publish_registered_scan": True, "publish_covariance_marker": True,
            "publish_tf": True},
}


def updates(count: int, rng: np.random.Generator) -> list:
    """Odometry updates along a 10 m/s drive at 10 Hz with a growing covariance."""
    T, cov, out = np.eye(4), np.zeros((6, 6)), []
    step = se3.exp(np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.01]))
    for k in range(count):
        T = T @ step
        cov = cov + np.diag([1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6]) * (1 + rng.random())
        out.append(SimpleNamespace(stamp=100.0 + 0.1 * k, T_odom_base=T.copy(), cov_odom_base=cov.copy()))
    return out


def time_configuration(node, switches: dict, scans: int, points: np.ndarray, path_poses: int, warmup: int) -> dict:
    """Milliseconds per scan of the node's live-topic step under `switches`."""
    from dbicp_ros.ros.live_topics import LiveTopics

    settings = NodeSettings(live=dataclasses.replace(LiveTopicSettings(), path_max_poses=path_poses, **switches))
    live = LiveTopics(node, settings)
    stream = updates(warmup + scans + path_poses, np.random.default_rng(0))
    for update in stream[:path_poses]:  # a full path: the steady cost of a long drive
        if live.enabled:
            live.publish(update, points, 0)
    times = []
    for k, update in enumerate(stream[path_poses:]):
        start = time.perf_counter()
        if live.enabled:  # exactly the node's step after publishing the odometry
            live.publish(update, points, 0)
        if k >= warmup:
            times.append(1e3 * (time.perf_counter() - start))
    for publisher in live.publishers():
        node.destroy_publisher(publisher)
    result = {"median_ms": round(float(np.median(times)), 4), "p95_ms": round(float(np.percentile(times, 95)), 4)}
    if switches.get("publish_tf") and live.tf_unavailable:
        result["note"] = "tf2_msgs is not installed: publish_tf publishes nothing here"
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=200, help="scans timed per configuration")
    parser.add_argument("--warmup", type=int, default=20, help="scans before the timing")
    parser.add_argument("--points", type=int, default=65536, help="points of each registered scan")
    parser.add_argument("--path-poses", type=int, default=LiveTopicSettings().path_max_poses,
                        help="poses in the path (path_max_poses)")
    args = parser.parse_args(argv)
    import rclpy

    rng = np.random.default_rng(1)
    points = rng.uniform(-50.0, 50.0, size=(args.points, 3))
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("bench_live_topics", context=context)
    try:
        results = {name: time_configuration(node, switches, args.scans, points, args.path_poses, args.warmup)
                   for name, switches in CONFIGURATIONS.items()}
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
    print(json.dumps({
        "benchmark": "live_topics", "scans": args.scans, "points": args.points, "path_poses": args.path_poses,
        "per_scan": results,
        "off_under_target": results["off"]["p95_ms"] < OFF_TARGET_MS, "off_target_ms": OFF_TARGET_MS,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
    }, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

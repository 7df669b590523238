"""Soak test of the installed covariance_node (JSON, not a test): a long run at the sensor's
rate with the shipped model, stamps that jump back like a looping bag, and per-minute
memory, latency and answered fraction.

A publisher in this process sends simulated OS1-64 scans of a street drive (dbicp_ros.sim)
at --rate Hz to a real covariance_node process over Fast DDS (localhost, the shipped
shared-memory profile). The drive plays forward and back (stamps always increasing, the
motion continuous), and every --loop-s seconds the stamps and the drive restart at their
beginning, as `ros2 bag play --loop` does: the node must reset and carry on each time.

Per minute: the node's resident memory (VmRSS from /proc, MiB), the publish-to-odometry
latency (median and p99, ms, wall clock of this process: publish time to the arrival of the
Odometry with that stamp) and the fraction of scans answered. The verdict fields say
whether the memory grew (last minute against the second, more than --rss-growth-mib) and
whether the latency drifted (last minute's median against the second's, more than 1.5x).

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python benchmarks/soak.py \
        [--minutes 10] [--rate 10] [--loop-s 60] [--mc-samples 20] [--covariance-source auto]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
EXECUTABLE = Path(sys.executable).with_name("covariance_node")
CONFIG = REPO_ROOT / "config" / "covariance_node.yaml"
PROFILE = REPO_ROOT / "config" / "fastdds_shm.xml"


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the run [min]")
    parser.add_argument("--rate", type=float, default=10.0, help="scan rate [Hz]")
    parser.add_argument("--loop-s", type=float, default=60.0, help="stamps restart every this many seconds")
    parser.add_argument("--scans", type=int, default=60, help="distinct simulated scans (played forward and back)")
    parser.add_argument("--mc-samples", type=int, default=20, help="MC-dropout samples of the model")
    parser.add_argument("--covariance-source", default="auto", help="covariance_source of the node")
    parser.add_argument("--rss-growth-mib", type=float, default=50.0, help="memory growth that fails the verdict")
    parser.add_argument("--domain-id", type=int, default=77, help="ROS_DOMAIN_ID of the run")
    parser.add_argument("--seed", type=int, default=3)
    return parser.parse_args(argv)


def simulated_drive(count: int, seed: int) -> list[np.ndarray]:
    """Scans of a slow street drive (2-3 m/s: the turnaround of the forward-and-back play is
    a velocity step of at most 0.6 m per scan, inside ICP's reach)."""
    from dbicp_ros.sim import SENSORS, make_trajectory, make_world, simulate_scan

    world = make_world("street", seed=seed, length=200.0)
    rng = np.random.default_rng(seed)
    trajectory = make_trajectory(world, count, rng, speed_range=(2.0, 3.0))
    return [simulate_scan(world, SENSORS["os1_64"], T, rng).astype(np.float32) for T in trajectory.poses]


def ping_pong(k: int, count: int) -> int:
    """Scan index of the k-th message when `count` scans play forward, back, forward..."""
    period = 2 * count - 2
    phase = k % period
    return phase if phase < count else period - phase


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def main(argv=None) -> int:
    args = parse_args(argv)
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2  # noqa: F401  (the message type of the publisher)
    from std_msgs.msg import Header

    from dbicp_ros.pointcloud2 import create_cloud
    from dbicp_ros.ros.conversions import seconds_to_stamp, stamp_to_seconds

    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(args.domain_id),
               RMW_IMPLEMENTATION="rmw_fastrtps_cpp", FASTRTPS_DEFAULT_PROFILES_FILE=str(PROFILE),
               FASTDDS_DEFAULT_PROFILES_FILE=str(PROFILE), PYTHONUNBUFFERED="1")
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "RMW_IMPLEMENTATION",
                                           "FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")})
    scans = simulated_drive(args.scans, args.seed)
    log_path = Path(os.environ.get("TMPDIR", "/tmp")) / f"soak_node_{os.getpid()}.log"
    node = subprocess.Popen([str(EXECUTABLE), "--ros-args", "--params-file", str(CONFIG),
                             "-p", f"covariance_source:={args.covariance_source}",
                             "-p", f"mc_samples:={args.mc_samples}"],
                            env=env, stdout=open(log_path, "w"), stderr=subprocess.STDOUT)
    rclpy.init()
    probe = rclpy.create_node("soak_probe")
    executor = SingleThreadedExecutor()
    executor.add_node(probe)
    publisher = probe.create_publisher(PointCloud2, "points", qos_profile_sensor_data)
    sent_at: dict[float, float] = {}
    answered: list[tuple[float, float]] = []  # (publish wall time, latency s)

    def on_odometry(msg) -> None:
        stamp = round(stamp_to_seconds(msg.header.stamp), 6)
        if stamp in sent_at:
            answered.append((sent_at[stamp], time.perf_counter() - sent_at.pop(stamp)))

    probe.create_subscription(Odometry, "/covariance_node/odom", on_odometry,
                              QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
    deadline = time.monotonic() + 120.0
    while publisher.get_subscription_count() < 1:
        if node.poll() is not None or time.monotonic() > deadline:
            print(json.dumps({"error": "covariance_node did not come up", "log": log_path.read_text()[-2000:]}))
            return 1
        executor.spin_once(timeout_sec=0.1)

    period, start = 1.0 / args.rate, time.perf_counter()
    minutes: list[dict] = []
    published_times: list[float] = []
    scans_per_loop = int(round(args.loop_s * args.rate))
    total = int(round(args.minutes * 60.0 * args.rate))
    minute_start, rss_samples = start, []
    for k in range(total):
        target = start + k * period
        while (now := time.perf_counter()) < target:
            executor.spin_once(timeout_sec=min(target - now, 0.01))
        in_loop = k % scans_per_loop
        stamp = round(1000.0 + in_loop * period, 6)  # restarts every loop_s: a jump back
        points = scans[ping_pong(in_loop, len(scans))]
        msg = create_cloud(Header(stamp=seconds_to_stamp(stamp), frame_id="os1"), points)
        sent_at[stamp] = time.perf_counter()
        published_times.append(sent_at[stamp])
        publisher.publish(msg)
        if (k + 1) % int(round(10 * args.rate)) == 0:
            rss_samples.append(rss_mib(node.pid))
        if time.perf_counter() - minute_start >= 60.0 or k == total - 1:
            end = time.perf_counter() + 1.0
            while time.perf_counter() < end:  # let the last scans of the minute be answered
                executor.spin_once(timeout_sec=0.01)
            minutes.append(summarise(minute_start, time.perf_counter(), published_times, answered, rss_samples))
            minute_start, published_times, rss_samples = time.perf_counter(), [], []
            answered.clear()
            sent_at = {s: t for s, t in sent_at.items() if t > time.perf_counter() - 2.0}
    node.send_signal(2)
    try:
        exit_code = node.wait(timeout=20)
    except subprocess.TimeoutExpired:
        node.kill()
        exit_code = None
    executor.shutdown()
    probe.destroy_node()
    rclpy.shutdown()
    log = log_path.read_text(errors="replace")
    report = {
        "benchmark": "soak", "minutes": args.minutes, "rate_hz": args.rate, "loop_s": args.loop_s,
        "covariance_source": args.covariance_source, "mc_samples": args.mc_samples,
        "per_minute": minutes, "node_exit_code": exit_code,
        "resets_logged": log.count("time jump"), "tracebacks_in_log": log.count("Traceback"),
        "machine": {"cpus": os.cpu_count(), "load_average": os.getloadavg(), "python": platform.python_version()},
    }
    if len(minutes) >= 3:
        second, last = minutes[1], minutes[-1]
        report["verdict"] = {
            "rss_growth_mib": last["rss_mib_max"] - second["rss_mib_max"],
            "memory_grows": bool(last["rss_mib_max"] - second["rss_mib_max"] > args.rss_growth_mib),
            "latency_ratio_last_to_second": last["latency_ms_median"] / second["latency_ms_median"],
            "latency_drifts": bool(last["latency_ms_median"] > 1.5 * second["latency_ms_median"]),
        }
    print(json.dumps(report, indent=2))
    return 0


def summarise(t0: float, t1: float, published: list[float], answered: list[tuple[float, float]],
              rss_samples: list[float]) -> dict:
    latencies = np.array([latency for _, latency in answered]) * 1e3
    return {
        "seconds": round(t1 - t0, 1), "published": len(published), "answered": len(answered),
        "answered_fraction": round(len(answered) / max(len(published), 1), 4),
        "latency_ms_median": float(np.median(latencies)) if len(latencies) else float("nan"),
        "latency_ms_p99": float(np.percentile(latencies, 99)) if len(latencies) else float("nan"),
        "rss_mib_max": float(max(rss_samples)) if rss_samples else float("nan"),
    }


if __name__ == "__main__":
    sys.exit(main())

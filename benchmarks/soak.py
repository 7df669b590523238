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


def node_environment(domain_id: int) -> dict:
    """The environment of a node under test on ROS_DOMAIN_ID `domain_id` (localhost discovery,
    Fast DDS with the shipped shared-memory profile); this process joins the same setup."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain_id),
               RMW_IMPLEMENTATION="rmw_fastrtps_cpp", FASTRTPS_DEFAULT_PROFILES_FILE=str(PROFILE),
               FASTDDS_DEFAULT_PROFILES_FILE=str(PROFILE), PYTHONUNBUFFERED="1")
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "RMW_IMPLEMENTATION",
                                           "FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")})
    return env


def start_node(env: dict, log_path: Path, *overrides: str) -> subprocess.Popen:
    """The installed covariance_node with the shipped parameter file and `-p` overrides
    ("name:=value"), its output in `log_path`."""
    command = [str(EXECUTABLE), "--ros-args", "--params-file", str(CONFIG)]
    for override in overrides:
        command += ["-p", override]
    return subprocess.Popen(command, env=env, stdout=open(log_path, "w"), stderr=subprocess.STDOUT)


def stop_node(process: subprocess.Popen) -> int | None:
    """SIGINT, then the exit code (None when it had to be killed after 20 s)."""
    process.send_signal(2)
    try:
        return process.wait(timeout=20)
    except subprocess.TimeoutExpired:
        process.kill()
        return None


class OdometryClient:
    """An rclpy node outside the covariance_node: publishes scans on /points (sensor-data
    QoS, as a driver) and records, per stamp, the wall time (time.perf_counter of this
    process) from its publish call to the arrival of the Odometry with that stamp.

    Attributes: sent_at (stamp -> publish time), answered [(publish time, latency s)],
    publish_call_s (wall seconds of each publish call: the client's conversion and
    serialisation of the scan), node_latency_ms (with `record_node_latency`: stamp -> the
    node's own per-stage latencies in ms, `latency_ms.*` of its /diagnostics, where
    "total" runs from the processing thread's take of the scan, its wait in the mailbox
    included, to the end of the Odometry and pose publish calls)."""

    def __init__(self, name: str = "soak_probe", record_node_latency: bool = False):
        import rclpy
        from nav_msgs.msg import Odometry
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from sensor_msgs.msg import PointCloud2

        rclpy.init()
        self.node = rclpy.create_node(name)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.publisher = self.node.create_publisher(PointCloud2, "points", qos_profile_sensor_data)
        self.sent_at: dict[float, float] = {}
        self.answered: list[tuple[float, float]] = []
        self.subscription = self.node.create_subscription(
            Odometry, "/covariance_node/odom", self._on_odometry,
            QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
        self.publish_call_s: list[float] = []
        self.node_latency_ms: dict[float, dict[str, float]] = {}
        if record_node_latency:
            from diagnostic_msgs.msg import DiagnosticArray

            self.diagnostics_subscription = self.node.create_subscription(
                DiagnosticArray, "/diagnostics", self._on_diagnostics,
                QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))

    def _on_odometry(self, msg) -> None:
        from dbicp_ros.ros.conversions import stamp_to_seconds

        stamp = round(stamp_to_seconds(msg.header.stamp), 6)
        if stamp in self.sent_at:
            self.answered.append((self.sent_at[stamp], time.perf_counter() - self.sent_at.pop(stamp)))

    def _on_diagnostics(self, msg) -> None:
        from dbicp_ros.ros.conversions import stamp_to_seconds

        for status in msg.status:
            stages = {value.key[len("latency_ms."):]: float(value.value)
                      for value in status.values if value.key.startswith("latency_ms.")}
            if stages:
                self.node_latency_ms[round(stamp_to_seconds(msg.header.stamp), 6)] = stages

    def wait_for_node(self, process: subprocess.Popen, timeout_s: float = 120.0) -> bool:
        """Spin until the node subscribes to /points and its odometry reaches this client;
        False when it exited or timed out."""
        deadline = time.monotonic() + timeout_s
        while self.publisher.get_subscription_count() < 1 or self.subscription.get_publisher_count() < 1:
            if process.poll() is not None or time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.1)
        return True

    def spin_until(self, target: float) -> None:
        """Handle arrivals until time.perf_counter() reaches `target`."""
        while (now := time.perf_counter()) < target:
            self.executor.spin_once(timeout_sec=min(target - now, 0.01))

    def publish(self, msg, stamp: float) -> float:
        """Publish the PointCloud2 `msg` stamped `stamp` (seconds, rounded to the microsecond
        as the arrivals are matched); returns its publish time."""
        self.sent_at[round(stamp, 6)] = sent = time.perf_counter()
        self.publisher.publish(msg)
        self.publish_call_s.append(time.perf_counter() - sent)
        return sent

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown()


def main(argv=None) -> int:
    args = parse_args(argv)
    from std_msgs.msg import Header

    from dbicp_ros.pointcloud2 import create_cloud
    from dbicp_ros.ros.conversions import seconds_to_stamp

    env = node_environment(args.domain_id)
    scans = simulated_drive(args.scans, args.seed)
    log_path = Path(os.environ.get("TMPDIR", "/tmp")) / f"soak_node_{os.getpid()}.log"
    node = start_node(env, log_path, f"covariance_source:={args.covariance_source}", f"mc_samples:={args.mc_samples}")
    client = OdometryClient("soak_probe")
    if not client.wait_for_node(node):
        print(json.dumps({"error": "covariance_node did not come up", "log": log_path.read_text()[-2000:]}))
        return 1

    period, start = 1.0 / args.rate, time.perf_counter()
    minutes: list[dict] = []
    published_times: list[float] = []
    scans_per_loop = int(round(args.loop_s * args.rate))
    total = int(round(args.minutes * 60.0 * args.rate))
    minute_start, rss_samples = start, []
    for k in range(total):
        client.spin_until(start + k * period)
        in_loop = k % scans_per_loop
        stamp = round(1000.0 + in_loop * period, 6)  # restarts every loop_s: a jump back
        points = scans[ping_pong(in_loop, len(scans))]
        msg = create_cloud(Header(stamp=seconds_to_stamp(stamp), frame_id="os1"), points)
        published_times.append(client.publish(msg, stamp))
        if (k + 1) % int(round(10 * args.rate)) == 0:
            rss_samples.append(rss_mib(node.pid))
        if time.perf_counter() - minute_start >= 60.0 or k == total - 1:
            client.spin_until(time.perf_counter() + 1.0)  # let the last scans of the minute be answered
            minutes.append(summarise(minute_start, time.perf_counter(), published_times, client.answered,
                                     rss_samples))
            minute_start, published_times, rss_samples = time.perf_counter(), [], []
            client.answered.clear()
            client.sent_at = {s: t for s, t in client.sent_at.items() if t > time.perf_counter() - 2.0}
    exit_code = stop_node(node)
    client.close()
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

"""Throughput of `dbicp replay` against the node's, printed as JSON.

A simulated street drive (HDL-64E, about 120k points per scan, dbicp_ros.sim) is written to
an mcap bag. Then, with the same parameters (config/covariance_node.yaml: the shipped model,
--mc-samples MC-dropout passes, one torch thread):

- replay: `dbicp_ros.replay.run.run_replay` on the bag (reading, decoding, the node's
  LidarOdometry, every --methods covariance on the same registration), timed from the
  first scan read to the last record, model loading excluded (both load it once at start);
  also its CPU time (this process, every thread: "cpu_ms_per_scan", what the work costs
  whatever the overlap, less sensitive to a busy machine than the rate);
- node: the installed `covariance_node` (its own process) fed the same clouds over DDS
  (reliable, localhost), one at a time: the next cloud is sent when the node's
  /diagnostics for the previous one arrives, so the rate is the node's processing rate.

Replay has no DDS, so its scans per second should be at least the node's
(`replay_at_least_node_rate`). Issue 12's target for the replay with N = 20 is at least
TARGET_SCANS_PER_SECOND (`replay_target`: value, limit, pass); `--no-node` skips the node.
The machine's load average is reported (the CPU may be shared), and whether a CUDA device
was there ("gpu"; the replay runs the network on the CPU).

    .venv/bin/python benchmarks/bench_replay.py [--scans 30] [--mc-samples 20] [--methods model]
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGET_SCANS_PER_SECOND = 25.0  # issue 12, replay with N = 20
REPO_ROOT = Path(__file__).resolve().parents[1]
CONFIG = REPO_ROOT / "config" / "covariance_node.yaml"
NODE = REPO_ROOT / ".venv" / "bin" / "covariance_node"


def write_drive(folder: Path, scans: int, seed: int) -> Path:
    """An mcap bag of a simulated HDL-64E street drive (dbicp sim's writer)."""
    from dbicp_ros.sim.sensors import get_sensor
    from dbicp_ros.sim.sequence import make_simulated_sequence
    from dbicp_ros.sim.writers import Rosbag2Writer

    sensor = get_sensor("hdl64")
    sequence = make_simulated_sequence("street", sensor, scans, seed, speed_range=(5.0, 12.0))
    path = folder / "drive"
    with Rosbag2Writer(path, sensor.frame_id, storage="mcap") as writer:
        for scan in sequence.sweeps():
            writer.write(scan)
    return path


def time_replay(bag: Path, mc_samples: int, methods: tuple[str, ...], library_threads: int | None = None,
                model_overrides: dict | None = None) -> dict:
    from dbicp_ros.replay.run import ReplayOptions, prepare, run_replay

    overrides = {"mc_samples": mc_samples, **({} if library_threads is None else {"library_threads": library_threads}),
                 **(model_overrides or {})}
    options = ReplayOptions(params_file=CONFIG, overrides=overrides, methods=methods,
                            progress=False, plots=False)
    prepared = prepare(options)  # model loading, as the node does at start
    start, cpu_start = time.perf_counter(), time.process_time()
    run = run_replay(bag, options, prepared)
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    return {"scans": run.scans, "pairs": len(run.records), "seconds": round(elapsed, 3),
            "scans_per_second": round(run.scans / elapsed, 3),
            "cpu_seconds": round(cpu, 3), "cpu_ms_per_scan": round(1e3 * cpu / run.scans, 1),  # all threads
            "methods": list(methods), "library_threads": run.settings.odometry.library_threads,
            "odometry_covariance_source": run.estimators.odometry_source}


def time_node(bag: Path, mc_samples: int, domain_id: int, model_overrides: dict | None = None) -> dict:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header

    from dbicp_ros.pointcloud2 import create_cloud
    from dbicp_ros.readers import open_sequence
    from dbicp_ros.ros.conversions import seconds_to_stamp

    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain_id))
    with open_sequence(bag) as seq:
        clouds = [create_cloud(Header(stamp=seconds_to_stamp(scan.stamp), frame_id=seq.frame_id), scan.points)
                  for scan in seq]
    log = tempfile.TemporaryFile()
    process = subprocess.Popen([str(NODE), "--ros-args", "--params-file", str(CONFIG), "-p",
                                "points_qos.reliability:=reliable", "-p", "points_qos.depth:=50", "-p",
                                f"mc_samples:={mc_samples}",
                                *[arg for name, value in (model_overrides or {}).items()
                                  for arg in ("-p", f"{name}:={value}")]],
                               env=env, stdout=log, stderr=subprocess.STDOUT)
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain_id))
    rclpy.init()
    node = rclpy.create_node("bench_replay_feeder")
    reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    publisher = node.create_publisher(PointCloud2, "points", reliable)
    statuses = []
    node.create_subscription(DiagnosticArray, "/diagnostics", statuses.append, reliable)
    try:
        deadline = time.monotonic() + 120.0
        while publisher.get_subscription_count() < 1:
            if process.poll() is not None or time.monotonic() > deadline:
                log.seek(0)
                raise RuntimeError(f"covariance_node did not subscribe: {log.read().decode()[-2000:]}")
            rclpy.spin_once(node, timeout_sec=0.05)
        start = time.perf_counter()
        for k, cloud in enumerate(clouds):
            publisher.publish(cloud)
            while len(statuses) <= k:
                if time.monotonic() > deadline + 600.0:
                    raise RuntimeError("the node stopped answering")
                rclpy.spin_once(node, timeout_sec=0.05)
        elapsed = time.perf_counter() - start
    finally:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            process.kill()
        node.destroy_node()
        rclpy.shutdown()
    return {"scans": len(clouds), "seconds": round(elapsed, 3), "scans_per_second": round(len(clouds) / elapsed, 3)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scans", type=int, default=30)
    parser.add_argument("--mc-samples", type=int, default=20)
    parser.add_argument("--methods", default="model",
                        help="covariance methods of the replay (comma-separated; the odometry runs the model "
                             "either way)")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--domain-id", type=int, default=77)
    parser.add_argument("--no-node", action="store_true", help="time the replay only")
    parser.add_argument("--library-threads", type=int, default=None, metavar="N",
                        help="the replay's library_threads (default: the parameter file's, 1; 0: the native "
                             "libraries' own thread counts)")
    parser.add_argument("--model", default=None, metavar="PT",
                        help="model_path of the replay and the node (default: the parameter file's, the shipped model)")
    parser.add_argument("--model-worker", default=None, choices=("process", "thread"),
                        help="model_worker of the replay and the node (default: the parameter file's, process)")
    args = parser.parse_args(argv)
    model_overrides = {**({"model_path": args.model} if args.model else {}),
                       **({"model_worker": args.model_worker} if args.model_worker else {})}
    import torch

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as folder:
        bag = write_drive(Path(folder), args.scans, args.seed)
        replay = time_replay(bag, args.mc_samples, tuple(args.methods.split(",")), args.library_threads,
                             model_overrides)
        node = None if args.no_node else time_node(bag, args.mc_samples, args.domain_id, model_overrides)
    rate = replay["scans_per_second"]
    report = {"benchmark": "replay_throughput", "sensor": "hdl64", "mc_samples": args.mc_samples,
              "model_overrides": model_overrides,
              "replay": replay, "node": node,
              "replay_target": {"value": rate, "limit": TARGET_SCANS_PER_SECOND,
                                "pass": bool(rate >= TARGET_SCANS_PER_SECOND),
                                "applies": args.mc_samples == 20}}
    if node is not None:
        report.update({"replay_over_node": round(rate / node["scans_per_second"], 3),
                       "replay_at_least_node_rate": rate >= node["scans_per_second"]})
    report.update({"load_average_1_5_15": [round(v, 2) for v in os.getloadavg()],
                   "cpu_count": os.cpu_count(), "python": sys.version.split()[0],
                   "gpu": {"cuda_available": bool(torch.cuda.is_available()),
                           "note": "the replay ran the network on the CPU" + (
                               "" if torch.cuda.is_available() else "; no CUDA device on this machine")}})
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Publish-to-odometry latency of the installed covariance_node seen from an outside ROS
client (issue 12's definition), printed as JSON; a benchmark, not a test.

For each configuration (default: hessian, the shipped model with N = 1, with N = 20), one
after the other on the same scans: a fresh covariance_node process (the shipped parameter
file, `-p covariance_source:=... -p mc_samples:=...`, Fast DDS with the shipped
shared-memory profile, localhost; started and stopped as benchmarks/soak.py does, with its
code) is fed real-size simulated scans at --rate Hz by an rclpy client in this process:
HDL-64E sweeps of a street (about 120k points, x, y, z, intensity, ring, time, motion
distortion on; benchmarks/bench_pipeline.py's scans), sensor-data QoS as a driver
publishes them. The latency of a scan is the wall time from the client's publish call to
the arrival of the Odometry with that stamp: DDS both ways, the node's queue, decoding and
its whole pipeline. The first --warmup scans of each run are not timed (the first is the
reference and answers nothing).

Per configuration: published, answered (fraction), latency median / p95 / p99 / mean (ms),
and the targets of issue 12 judged as bench_pipeline.py judges its totals (hessian: median
<= 30 ms; model with N = 20: median <= 40 ms, p95 <= 60 ms, <= 1.3 x the Hessian's median
and <= 1.3 x N = 1's median of the same invocation). A run that left scans unanswered (the
node keeps only the newest scan when it falls behind) says so in "answered_fraction".

    .venv/bin/python benchmarks/latency_node.py [--scans 100] [--rate 10] \
        [--configs hessian model:1 model:20] [--model-runtime compiled aot] [--cpu-affinity 0 1] \
        [--library-threads 0] [--model PT] [--model-worker process|thread]

`--cpu-affinity P W` runs every node with its processing thread pinned to CPU P and its
workers to CPU W (the node's cpu_affinity.* parameters, docs/node.md); `--library-threads N`
sets the node's library_threads (0: the native libraries' own thread counts).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench_pipeline import judge_targets, simulated_scans, summary  # benchmarks/, beside this script
from soak import OdometryClient, node_environment, start_node, stop_node


def parse_configuration(text: str) -> tuple[str, int | None]:
    """"hessian" -> ("hessian", None); "model:20" -> ("model", 20)."""
    source, _, samples = text.partition(":")
    if source not in ("hessian", "censi", "constant", "model") or (source == "model") != bool(samples):
        raise argparse.ArgumentTypeError(f"{text!r}: use hessian, censi, constant or model:N")
    try:
        return source, int(samples) if samples else None
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: N must be an integer") from None


def time_configuration(clouds: list, stamps: np.ndarray, source: str, mc_samples: int | None,
                       args: argparse.Namespace, env: dict, runtime: str | None = None) -> dict:
    """One node process fed every cloud at args.rate Hz; the run's latency summary.
    `runtime`: the node's model_runtime for a model configuration (None: the parameter file's)."""
    log_path = Path(tempfile.gettempdir()) / f"latency_node_{os.getpid()}_{source}_{mc_samples}_{runtime}.log"
    overrides = [f"covariance_source:={source}"] + ([f"mc_samples:={mc_samples}"] if mc_samples else []) + \
        ([f"model_runtime:={runtime}"] if runtime and source == "model" else []) + \
        ([f"cpu_affinity.processing:={args.cpu_affinity[0]}", f"cpu_affinity.workers:={args.cpu_affinity[1]}"]
         if args.cpu_affinity else []) + \
        ([f"library_threads:={args.library_threads}"] if args.library_threads is not None else []) + \
        ([f"model_path:={args.model}"] if args.model and source == "model" else []) + \
        ([f"model_worker:={args.model_worker}"] if args.model_worker and source == "model" else [])
    node = start_node(env, log_path, *overrides)
    client = OdometryClient("latency_client", record_node_latency=True)
    try:
        if not client.wait_for_node(node, timeout_s=180.0):
            raise RuntimeError(f"covariance_node did not come up: {log_path.read_text()[-2000:]}")
        period = 1.0 / args.rate
        published: dict[float, int] = {}  # publish time -> scan index
        start = time.perf_counter() + 0.5
        for k, (msg, stamp) in enumerate(zip(clouds, stamps)):
            client.spin_until(start + k * period)
            published[client.publish(msg, float(stamp))] = k
        client.spin_until(time.perf_counter() + 2.0)  # the last answers
    finally:
        exit_code = stop_node(node)
        client.close()
    timed_answers = [(published[sent], 1e3 * latency) for sent, latency in client.answered
                     if published[sent] >= args.warmup]
    timed = [latency for _, latency in timed_answers]
    sent_timed = sum(k >= args.warmup for k in published.values())
    log = log_path.read_text(errors="replace")
    run = {"covariance_source": source, "mc_samples": mc_samples, "published_timed": sent_timed,
           "answered_timed": len(timed), "answered_fraction": round(len(timed) / max(sent_timed, 1), 4),
           "latency_ms": summary(timed) if timed else None,
           "load_average_1_5_15": [round(v, 2) for v in os.getloadavg()],
           "node_exit_code": exit_code, "tracebacks_in_log": log.count("Traceback"),
           "client_publish_call_ms": summary([1e3 * s for s in client.publish_call_s[args.warmup:]]),
           **node_breakdown(timed_answers, stamps, client.node_latency_ms)}
    if source == "model":  # what the node ran, from its start log ("..., runtime X, input alignment A, W")
        ran = re.search(r"mean correction \w+, runtime (.+), input alignment (\w+), (.+)", log)
        run["model_runtime"], run["model_input_alignment"], run["model_worker"] = \
            (ran.group(1).strip(), ran.group(2), ran.group(3).strip()) if ran else (None, None, None)
    return run


def node_breakdown(timed_answers: list[tuple[int, float]], stamps: np.ndarray,
                   node_latency_ms: dict[float, dict[str, float]]) -> dict:
    """Where an answered scan's latency went: the node's own per-stage medians (ms, from
    its /diagnostics; "total" from the processing thread's take, mailbox wait included, to
    its publish calls) and, scan by scan, the outside latency minus the node's total: the
    client's publish call, DDS both ways and the node's executor hand-off."""
    rows = [(latency, node_latency_ms[round(float(stamps[k]), 6)]) for k, latency in timed_answers
            if round(float(stamps[k]), 6) in node_latency_ms]
    if not rows:
        return {"node_latency_ms": None, "outside_minus_node_ms": None}
    stages = sorted({stage for _, values in rows for stage in values})
    return {"node_latency_ms": {stage: round(float(np.median([v[stage] for _, v in rows if stage in v])), 3)
                                for stage in stages},
            "outside_minus_node_ms": summary([latency - values["total"] for latency, values in rows
                                              if "total" in values]),
            "scans_with_node_latency": len(rows)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=100, help="timed scans per configuration")
    parser.add_argument("--warmup", type=int, default=5, help="scans sent before timing starts")
    parser.add_argument("--rate", type=float, default=10.0, help="publish rate [Hz]")
    parser.add_argument("--configs", nargs="+", type=parse_configuration,
                        default=[("hessian", None), ("model", 1), ("model", 20)],
                        help="configurations, one node run each: hessian, censi, constant or model:N")
    parser.add_argument("--model-runtime", nargs="+", default=[None], choices=("auto", "aot", "compiled", "file"),
                        help="model_runtime of the node for each model configuration, one run each (default: "
                             "the parameter file's)")
    parser.add_argument("--cpu-affinity", type=int, nargs=2, default=None, metavar=("PROCESSING", "WORKERS"),
                        help="the node's cpu_affinity.processing and cpu_affinity.workers in every run "
                             "(default: the parameter file's, not pinned)")
    parser.add_argument("--library-threads", type=int, default=None, metavar="N",
                        help="the node's library_threads in every run (default: the parameter file's, 1; "
                             "0: the native libraries' own defaults)")
    parser.add_argument("--model", default=None, metavar="PT",
                        help="the node's model_path for the model configurations (None: the parameter "
                             "file's, the shipped model); a file with its NAME.json and manifest.json beside it")
    parser.add_argument("--model-worker", default=None, choices=("process", "thread"),
                        help="the node's model_worker (None: the parameter file's, process): where a model "
                             "read through the initial guess predicts beside ICP")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--domain-id", type=int, default=79, help="ROS_DOMAIN_ID of the runs")
    args = parser.parse_args(argv)
    if args.scans < 1 or args.warmup < 1 or args.rate <= 0.0:
        parser.error("--scans and --warmup must be >= 1 and --rate > 0")
    from std_msgs.msg import Header

    from dbicp_ros.pointcloud2 import create_cloud
    from dbicp_ros.ros.conversions import seconds_to_stamp

    env = node_environment(args.domain_id)
    xyz, extra, stamps = simulated_scans(args.warmup + args.scans, args.seed)
    clouds = [create_cloud(Header(stamp=seconds_to_stamp(s), frame_id="velodyne"), p, e)
              for p, e, s in zip(xyz, extra, stamps)]
    runs = [time_configuration(clouds, stamps, source, samples, args, env, runtime)
            for source, samples in args.configs
            for runtime in (args.model_runtime if source == "model" else [None])]
    judge_targets([run for run in runs if run["latency_ms"] is not None], latency=lambda run: run["latency_ms"])
    print(json.dumps({
        "benchmark": "latency_node", "definition": "client publish call to arrival of the Odometry of that stamp",
        "sensor": "hdl64 (simulated street, motion distortion on)",
        "points_per_scan": {"median": int(np.median([len(p) for p in xyz])), "min": int(min(len(p) for p in xyz))},
        "rate_hz": args.rate, "scans_timed": args.scans, "warmup_scans": args.warmup,
        "transport": "Fast DDS, config/fastdds_shm.xml, localhost; sensor-data QoS publisher",
        "cpu_affinity": ({"processing": args.cpu_affinity[0], "workers": args.cpu_affinity[1]}
                         if args.cpu_affinity else "not pinned"),
        "library_threads": args.library_threads if args.library_threads is not None else "parameter file's",
        "model": args.model or "parameter file's (the shipped model)",
        "runs": runs,
        "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                    "python": platform.python_version()},
    }, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

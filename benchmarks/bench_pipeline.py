"""Per-scan latency of covariance_node's pipeline on 120k-point scans, printed as JSON.

The scans are simulated HDL-64E sweeps of a street (dbicp_ros.sim, about 120k returns,
with motion distortion as a real unrectified sensor gives), encoded once as PointCloud2
(x, y, z, intensity float32, ring uint16, time float32, like a Velodyne driver). Each scan
then goes through exactly what the node's callback runs:

    decode         dbicp_ros.pointcloud2.read_xyz
    crop_sampling  range crop and seeded random sampling
    preprocess     crop_sampling with its copies and checks
    reference_wait waiting for the reference's normals, deferred from the scan before
    icp            register (point-to-plane ICP) of the reading's samples
    covariance     the covariance estimator (--covariance-source)
    model_inference  (model only) the MC-dropout passes of the network, inside covariance
    integration    extrinsic, 4th-order compounding, twist
    publish        Odometry + PoseWithCovarianceStamped built and published with rclpy,
                   once on topics no one subscribes to (publish_no_subscriber) and once on
                   topics a subscriber of this process reads (publish, used in the total)
    total          decode + preprocess + reference_wait + icp + covariance + integration
                   + publish (+ normals with --normals in-line)
    normals        k-d tree of the cropped cloud, k-NN (icp.normal_neighbours), normals at the samples: with
                   --normals deferred (the node's default) on the worker thread after the
                   update, outside the total (the benchmark waits for them before the next
                   scan, as the sensor's period does); in line, inside the total

crop_sampling and normals are measured by timing the preprocess functions that prepare_scan
calls (the real chain runs; nothing is re-implemented here). Reported per stage: median,
p99 and mean in milliseconds over the timed scans (after --warmup scans).

With `--covariance-source model --model PATH` the learned covariance runs (the node's
estimator: make_covariance_estimator("model", ...), verified against the manifest beside
PATH, warmed up at load, torch threads --model-threads); `--mc-samples 1 10 20` times the
same scans once per N and reports one entry of "runs" per N; `--model-runtime compiled file`
times both forms of the model (dbicp_ros/model/runtime.py: the compiled form the node runs,
and the file's TorchScript module as it is, the form before it; `compiled-sequential` is the
compiled form without the reading's grouping computed beside ICP; `aot` the AOTInductor
artefact of dbicp_ros/model/aot.py, built beforehand for each N with `dbicp compile-model`).
A model read through the initial guess predicts beside ICP in a process of its own
(`--model-worker process`, the node's default) or on a thread (`--model-worker thread`).

"cpu_total" is the process CPU time of a scan (every thread), beside the wall "total". `--with-hessian` times the
Hessian-only pipeline on the same scans first, in the same run. `--normals deferred in-line`
times each configuration with a scan's normals deferred (the node's LidarOdometry default,
defer_normals) and in line (the same outputs): one odometry per mode, every scan through each
of them in turn (order alternating), so the modes see the same machine state, and
"total_minus_deferred_ms" summarises the scan-by-scan difference of the totals.

Targets (issue 12), judged per run in "targets" with the value, the limit and "pass":
hessian: median total <= 30 ms; model with N = 20: median total <= 40 ms, p95 <= 60 ms, at
most 1.3 x the Hessian's median of the same run (with --with-hessian) and at most 1.3 x the
median of N = 1 of the same run and runtime (when N = 1 is timed too), each with the same
--normals. The machine's load
average is reported with every run (the CPU may be shared); "gpu" says whether a CUDA
device was there (this benchmark times the CPU only).

    .venv/bin/python benchmarks/bench_pipeline.py [--scans 100] [--covariance-source hessian]
    .venv/bin/python benchmarks/bench_pipeline.py --covariance-source model \
        --model models/realtime.pt --mc-samples 1 10 20
    .venv/bin/python benchmarks/bench_pipeline.py --covariance-source model --model models/realtime.pt \
        --mc-samples 1 20 --model-runtime compiled file --with-hessian      # issue 12's comparison
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import time

import numpy as np

from provenance import recorded_path  # benchmarks/provenance.py, beside this script

TARGET_MEDIAN_MS = 30.0  # hessian
MODEL_TARGETS = {"median_ms": 40.0, "p95_ms": 60.0, "over_hessian_median": 1.3, "over_n1_median": 1.3}
MODEL_TARGET_SAMPLES = 20  # the model targets are for N = 20


def simulated_scans(count: int, seed: int) -> tuple[list[np.ndarray], list[dict], np.ndarray]:
    """HDL-64E sweeps of a street: (xyz list, extra-field list, stamps)."""
    from dbicp_ros.sim import SENSORS, make_trajectory, make_world, simulate_sweep

    world = make_world("street", seed=seed, length=max(200.0, 1.5 * count + 100.0))
    rng = np.random.default_rng(seed)
    trajectory = make_trajectory(world, count, rng, speed_range=(5.0, 12.0))
    xyz, extra = [], []
    for T, stamp in zip(trajectory.poses, trajectory.stamps):
        sweep = simulate_sweep(world, SENSORS["hdl64"], T, rng, trajectory.pose_at, stamp)
        xyz.append(sweep.points)
        extra.append({"intensity": sweep.intensity, "ring": sweep.ring, "time": sweep.time})
    return xyz, extra, trajectory.stamps


class StageClock:
    """Accumulates the time spent in wrapped functions, per stage, for the current scan."""

    def __init__(self):
        self.current: dict[str, float] = {}

    def wrap(self, stage: str, function):
        @functools.wraps(function)
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                self.current[stage] = self.current.get(stage, 0.0) + 1e3 * (time.perf_counter() - start)
        return timed


def instrument_preprocess(clock: StageClock) -> None:
    """Time the preprocess functions prepare_scan calls (module attributes, so the real
    prepare_scan runs unchanged through the wrappers)."""
    from dbicp_ros.registration import preprocess

    for name, stage in (("crop_indices", "crop_sampling"), ("sample_indices", "crop_sampling"),
                        ("neighbourhoods", "normals"), ("normals_from_neighbourhoods", "normals"),
                        ("orient_towards_origin", "normals")):
        setattr(preprocess, name, clock.wrap(stage, getattr(preprocess, name)))


def summary(values: list[float]) -> dict:
    array = np.asarray(values)
    return {"median": round(float(np.median(array)), 3), "p95": round(float(np.percentile(array, 95)), 3),
            "p99": round(float(np.percentile(array, 99)), 3), "mean": round(float(array.mean()), 3)}


def _target(value: float, limit: float) -> dict:
    return {"value": round(float(value), 3), "limit": limit, "pass": bool(value <= limit)}


def judge_targets(runs: list[dict], latency=lambda run: run["stages_ms"]["total"]) -> None:
    """Add "targets" to every run (module docstring): hessian runs against TARGET_MEDIAN_MS,
    model runs with N = MODEL_TARGET_SAMPLES against MODEL_TARGETS. `latency(run)` is the
    run's summary() of the latency judged (here the pipeline's total; benchmarks/latency_node.py
    passes the publish-to-odometry latency seen by an outside client)."""
    for run in runs:
        hessian = next((r for r in runs if r["covariance_source"] == "hessian"
                        and r.get("normals") == run.get("normals")), None)
        total = latency(run)
        if run["covariance_source"] == "hessian":
            run["targets"] = {"median_ms": _target(total["median"], TARGET_MEDIAN_MS)}
        elif run["covariance_source"] == "model" and run["mc_samples"] == MODEL_TARGET_SAMPLES:
            targets = {"median_ms": _target(total["median"], MODEL_TARGETS["median_ms"]),
                       "p95_ms": _target(total["p95"], MODEL_TARGETS["p95_ms"])}
            if hessian is not None:
                targets["over_hessian_median"] = _target(total["median"] / latency(hessian)["median"],
                                                         MODEL_TARGETS["over_hessian_median"])
            n1 = next((r for r in runs if r["covariance_source"] == "model" and r["mc_samples"] == 1
                       and r.get("model_runtime") == run.get("model_runtime")
                       and r.get("normals") == run.get("normals")), None)
            if n1 is not None:
                targets["over_n1_median"] = _target(total["median"] / latency(n1)["median"],
                                                    MODEL_TARGETS["over_n1_median"])
            run["targets"] = targets
        else:
            continue
        run["meets_targets"] = all(t["pass"] for t in run["targets"].values())


def make_estimator(args, config, source: str, mc_samples: int | None, runtime: str | None):
    """The covariance estimator of `source` (the node's factory)."""
    from dbicp_ros.covariance.estimators import make_covariance_estimator
    from dbicp_ros.model_paths import existing_model_file

    params = {"hessian": {}, "censi": {"sensor_noise_std": config.sensor_noise_std},
              "constant": {"std": [0.02, 0.02, 0.02, 0.002, 0.002, 0.002]},
              "model": {"model_path": existing_model_file(args.model) if source == "model" else None,
                        "icp_config": config, "mc_samples": mc_samples, "seed": config.seed,
                        "num_threads": args.model_threads,
                        "model_runtime": {"compiled-sequential": "compiled"}.get(runtime, runtime),
                        "worker": args.model_worker}}[source]
    estimator = make_covariance_estimator(source, **params)
    if runtime == "compiled-sequential":  # no announcement of the reading: its levels after ICP
        estimator.prepare_reading = None
    return estimator


def run(args) -> dict:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from std_msgs.msg import Header

    from dbicp_ros import native_threads
    from dbicp_ros.odometry import LidarOdometry
    from dbicp_ros.pointcloud2 import create_cloud, read_xyz
    from dbicp_ros.registration import ICPConfig
    from dbicp_ros.ros.conversions import (make_odometry_msg, make_pose_with_covariance_stamped,
                                           seconds_to_stamp)

    count = args.warmup + args.scans + 1
    xyz, extra, stamps = simulated_scans(count, args.seed)
    clouds = [create_cloud(Header(stamp=seconds_to_stamp(s), frame_id="velodyne"), p, e)
              for p, e, s in zip(xyz, extra, stamps)]

    native_threads.configure(args.library_threads)  # as the node, before the model
    clock = StageClock()
    instrument_preprocess(clock)
    config = ICPConfig.from_yaml(args.config) if args.config else ICPConfig()
    learned = args.covariance_source == "model"
    sources = [("hessian", None, None)] if (args.with_hessian or not learned) else []
    if not learned and args.covariance_source != "hessian":
        sources = [(args.covariance_source, None, None)]
    if learned:
        sources += [("model", n, runtime) for runtime in args.model_runtime for n in args.mc_samples]

    rclpy.init(domain_id=args.domain_id)
    node = rclpy.create_node("bench_pipeline")
    publishers = {
        "quiet": (node.create_publisher(Odometry, "bench/quiet/odom", 10),
                  node.create_publisher(PoseWithCovarianceStamped, "bench/quiet/pose", 10)),
        "heard": (node.create_publisher(Odometry, "bench/heard/odom", 10),
                  node.create_publisher(PoseWithCovarianceStamped, "bench/heard/pose", 10)),
    }
    listener = rclpy.create_node("bench_pipeline_listener")
    received = []
    listener.create_subscription(Odometry, "bench/heard/odom", received.append, 10)
    listener.create_subscription(PoseWithCovarianceStamped, "bench/heard/pose", received.append, 10)
    deadline = time.monotonic() + 10.0
    while publishers["heard"][0].get_subscription_count() < 1 and time.monotonic() < deadline:
        rclpy.spin_once(listener, timeout_sec=0.05)

    def publish(which: str, update) -> float:
        start = time.perf_counter()
        odom_publisher, pose_publisher = publishers[which]
        odom_publisher.publish(make_odometry_msg(update.stamp, "odom", "base_link", update.T_odom_base,
                                                 update.cov_odom_base, update.twist, update.cov_twist))
        pose_publisher.publish(make_pose_with_covariance_stamped(update.stamp, "odom", update.T_odom_base,
                                                                 update.cov_odom_base))
        return 1e3 * (time.perf_counter() - start)

    def time_scan(odometry, k: int, cloud) -> dict | None:
        """The stages of one scan through `odometry`, None for the reference scan."""
        clock.current = {}
        start, cpu_start = time.perf_counter(), time.process_time()
        scan_points = read_xyz(cloud)
        decode_ms = 1e3 * (time.perf_counter() - start)
        update = odometry.process(scan_points, stamps[k])
        if update is None:
            if odometry.last_drop_reason is not None:
                raise RuntimeError(f"scan {k} dropped: {odometry.last_drop_detail}")
            return None
        quiet_ms = publish("quiet", update)
        heard_ms = publish("heard", update)
        cpu_end = time.process_time()
        # Untimed: the deferred normals finish (at the sensor rate they run while the node
        # waits for the next scan), so that their time lands in this scan's "normals".
        odometry.reference_scan()
        stages = {"decode": decode_ms, **clock.current,
                  **{stage: update.timings_ms[stage] for stage in ("preprocess", "covariance", "integration")},
                  **update.covariance.timings_ms,
                  "icp": update.timings_ms["registration"],
                  "publish_no_subscriber": quiet_ms, "publish": heard_ms}
        stages["total"] = decode_ms + update.timings_ms["total"] + heard_ms
        stages["cpu_total"] = 1e3 * (cpu_end - cpu_start)  # every thread of the process
        stages["reference_wait"] = update.timings_ms["reference_wait"]
        for _ in range(4):  # deliver to the subscriber, outside the timed region
            rclpy.spin_once(listener, timeout_sec=0.0)
        stages["_points"], stages["_iterations"] = len(scan_points), update.result.num_iterations
        return stages

    def time_scans(odometries: list) -> list[list[dict]]:
        """Rows of every odometry, each scan through all of them one after the other (their
        order alternating from scan to scan), so that they see the same machine state."""
        rows: list[list[dict]] = [[] for _ in odometries]
        for k, cloud in enumerate(clouds):
            order = list(range(len(odometries)))
            for which in (order if k % 2 == 0 else order[::-1]):
                stages = time_scan(odometries[which], k, cloud)
                if stages is not None and k > args.warmup:
                    rows[which].append(stages)
        return rows

    runs, model, points, iterations = [], None, [], []
    try:
        for source, mc_samples, runtime in sources:
            estimators = [make_estimator(args, config, source, mc_samples, runtime) for _ in args.normals]
            if estimators[0].source == "model":
                model = {k: v for k, v in estimators[0].describe().items() if k not in ("mc_samples", "runtime")}
                model["path"] = recorded_path(model["path"])  # identified by its sha256 beside it
            odometries = [LidarOdometry(config, estimator, defer_normals=normals == "deferred")
                          for estimator, normals in zip(estimators, args.normals)]
            all_rows = time_scans(odometries)
            for normals, estimator, rows in zip(args.normals, estimators, all_rows):
                points += [row["_points"] for row in rows]
                iterations += [row["_iterations"] for row in rows]
                stage_names = ["decode", "crop_sampling", "normals", "preprocess", "reference_wait", "icp",
                               "covariance", *(["model_inference"] if source == "model" else []),
                               "integration", "publish_no_subscriber", "publish", "total", "cpu_total"]
                stages_ms = {name: summary([row[name] for row in rows]) for name in stage_names}
                run_entry = {"covariance_source": source, "mc_samples": mc_samples, "normals": normals,
                             "scans_timed": len(rows),
                             "load_average_1_5_15": [round(v, 2) for v in os.getloadavg()],
                             "stages_ms": stages_ms}
                if source == "model":
                    run_entry["model_runtime"] = runtime if estimator.runtime in ("compiled", "aot") \
                        else estimator.runtime
                    run_entry["model_worker"] = estimator.worker  # none: a model read through T_hat
                    if estimator.runtime == "aot":  # calls the artefact handed to the TorchScript form
                        run_entry["aot_fallbacks"] = estimator.module.aot_fallbacks
                if len(all_rows) > 1 and rows is not all_rows[0]:  # scan by scan against the first mode
                    run_entry["total_minus_" + args.normals[0] + "_ms"] = summary(
                        [row["total"] - first["total"] for row, first in zip(rows, all_rows[0])])
                runs.append(run_entry)
            for odometry in odometries:  # its workers: threads, the model's process
                odometry.close()
        judge_targets(runs)

    finally:
        node.destroy_node()
        listener.destroy_node()
        rclpy.shutdown()

    report = {
        "benchmark": "bench_pipeline",
        "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                    "python": platform.python_version()},
        "sensor": "hdl64 (simulated street, motion distortion on)",
        "scans_timed": runs[0]["scans_timed"], "warmup_scans": args.warmup,
        "points_per_scan": {"median": int(np.median(points)), "min": int(np.min(points))},
        "icp_iterations": {"median": float(np.median(iterations)), "max": int(np.max(iterations))},
        "covariance_source": args.covariance_source,
        "icp_config": {k: v if not isinstance(v, float) or np.isfinite(v) else str(v)
                       for k, v in config.to_dict().items()},  # JSON has no Infinity
        "targets": {"hessian_median_total_ms": TARGET_MEDIAN_MS,
                    f"model_n{MODEL_TARGET_SAMPLES}": MODEL_TARGETS},
        "subscriber_messages_received": len(received),
        "library_threads": args.library_threads,
        "gpu": gpu_note(),
    }
    if learned or len(runs) > 1:
        report.update({"model": model, "model_threads": args.model_threads,
                       "runs": [{k: v for k, v in r.items() if k != "scans_timed"} for r in runs]})
    else:
        report.update({"load_average_1_5_15": runs[0]["load_average_1_5_15"],
                       "stages_ms": runs[0]["stages_ms"], "targets_met": runs[0].get("targets"),
                       "meets_target": runs[0].get("meets_targets")})
    return report


def gpu_note() -> dict:
    """Whether torch sees a CUDA device; this benchmark runs the network on the CPU only."""
    import torch

    available = bool(torch.cuda.is_available())
    return {"cuda_available": available,
            "note": ("a CUDA device is present, but this benchmark times the CPU only" if available else
                     "no CUDA device on this machine: no GPU figures (the network ran on the CPU)")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scans", type=int, default=100, help="timed scans")
    parser.add_argument("--warmup", type=int, default=3, help="scans run before timing starts")
    parser.add_argument("--covariance-source", default="hessian", choices=("hessian", "censi", "constant", "model"))
    parser.add_argument("--model", default=None, metavar="PATH",
                        help="exported model for --covariance-source model (relative: the package's models/)")
    parser.add_argument("--mc-samples", type=int, nargs="+", default=[20], metavar="N",
                        help="MC-dropout samples of the model; several values time one run each")
    parser.add_argument("--model-threads", type=int, default=1, help="torch threads of the model")
    parser.add_argument("--library-threads", type=int, default=1,
                        help="the node's library_threads: threads of each OpenMP and BLAS pool "
                             "(dbicp_ros.native_threads; 0: the libraries' defaults)")
    parser.add_argument("--model-runtime", nargs="+", default=["compiled"],
                        choices=("compiled", "compiled-sequential", "file", "aot"),
                        help="form of the model: compiled (the TorchScript form), compiled-sequential (the same "
                             "without the reading's levels computed beside ICP), file (the file's own module) "
                             "and/or aot (the AOTInductor artefact `dbicp compile-model` built for each N; none "
                             "usable: exit with its reason)")
    parser.add_argument("--model-worker", default="process", choices=("process", "thread"),
                        help="where a model read through the initial guess predicts beside ICP (the "
                             "node's model_worker; no effect for a model read through T_hat)")
    parser.add_argument("--normals", nargs="+", default=["deferred"], choices=("deferred", "in-line"),
                        help="a scan's normals on a worker thread after its update (deferred, the node's "
                             "default) and/or in line before it returns; one set of runs each, same scans")
    parser.add_argument("--with-hessian", action="store_true",
                        help="with --covariance-source model: time the Hessian-only pipeline first, same scans")
    parser.add_argument("--config", default="config/covariance_node.yaml",
                        help="parameter file whose icp section sets the ICP chain ('' for defaults)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--domain-id", type=int, default=97, help="ROS_DOMAIN_ID of the publishing nodes")
    args = parser.parse_args()
    if args.scans < 1 or args.warmup < 0:
        parser.error("--scans must be >= 1 and --warmup >= 0")
    if (args.covariance_source == "model") != (args.model is not None):
        parser.error("--model PATH goes with --covariance-source model, and only with it")
    if args.library_threads < 0:
        parser.error("--library-threads must be >= 0")
    if min(args.mc_samples) < 1 or args.model_threads < 1:
        parser.error("--mc-samples and --model-threads must be >= 1")
    print(json.dumps(run(args), indent=2))


if __name__ == "__main__":
    main()

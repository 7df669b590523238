"""Benchmark of the ICP-error data set builder: registrations built per second.

Builds the same small simulated data set (one sequence of `--scans` scans per world in
`--worlds`, one sensor, `--guesses` guesses per pair) once per worker count into a temporary folder and times the whole
`build_dataset` call (opening the sources, simulating the scans, sampling, ICP, covariances,
writing the shards; worker start-up included). Also times the stages of one registration in
this process. Prints one JSON object; next to the wall time of each build it gives the CPU
seconds spent (this process and its finished workers) and the load average before and after,
since on a shared machine the wall-clock rate depends on what else runs.

    .venv/bin/python benchmarks/bench_dataset.py [--worlds street corridor] [--sensor hdl64]
        [--scans 21] [--guesses 2] [--pairs-per-shard 5] [--workers 1 2]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import tempfile
import time

import numpy as np

from dbicp_ros.covariance.analytic import censi_covariance, hessian_covariance
from dbicp_ros.dataset import BuildSettings, SimulatedSource, build_dataset, make_strategy
from dbicp_ros.registration import ICPConfig, prepare_scan, register


def stage_times_ms(source: SimulatedSource, config: ICPConfig, repeats: int = 3) -> dict:
    """Median wall time of each stage of one registration, milliseconds."""
    seq = source.open()
    times = {"simulate_scan": [], "prepare_scan": [], "register": [], "covariances": []}
    for k in range(repeats):
        start = time.perf_counter()
        reference_full, reading_full = seq[k].points, seq[k + 1].points
        times["simulate_scan"].append((time.perf_counter() - start) / 2)
        rng = np.random.default_rng(k)
        start = time.perf_counter()
        reference = prepare_scan(reference_full, config, rng)
        reading = prepare_scan(reading_full, config, rng)
        times["prepare_scan"].append((time.perf_counter() - start) / 2)
        T_init = np.linalg.inv(seq.gt_poses[k]) @ seq.gt_poses[k + 1]
        start = time.perf_counter()
        result = register(reading, reference, T_init, config)
        times["register"].append(time.perf_counter() - start)
        start = time.perf_counter()
        hessian_covariance(result)
        censi_covariance(result, source.censi_noise_std)
        times["covariances"].append(time.perf_counter() - start)
    return {name: 1000.0 * float(np.median(values)) for name, values in times.items()}


def _cpu_seconds() -> float:
    """User + system CPU seconds of this process and of its terminated children."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worlds", nargs="+", default=["street"])
    parser.add_argument("--sensor", default="hdl64")
    parser.add_argument("--scans", type=int, default=21, help="scans of the simulated sequence")
    parser.add_argument("--guesses", type=int, default=2)
    parser.add_argument("--pairs-per-shard", type=int, default=5)
    parser.add_argument("--strategy", default="mixture")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    sources = tuple(SimulatedSource(world=world, sensor=args.sensor, num_scans=args.scans, seed=args.seed)
                    for world in args.worlds)
    config = ICPConfig()
    settings = BuildSettings(icp_config=config, strategy=make_strategy(args.strategy), sources=sources,
                             guesses=args.guesses, pairs_per_shard=args.pairs_per_shard, seed=args.seed)
    runs = []
    for workers in args.workers:
        with tempfile.TemporaryDirectory(prefix="bench_dataset_") as folder:
            load_before = os.getloadavg()[0]
            cpu_before = _cpu_seconds()
            start = time.perf_counter()
            report = build_dataset(folder, settings, workers=workers, progress=False)
            elapsed = time.perf_counter() - start
            cpu = _cpu_seconds() - cpu_before
            count = sum(entry["num_registrations"] for entry in report.manifest["shards"])
            size = sum(os.path.getsize(os.path.join(folder, e["file"])) for e in report.manifest["shards"])
        runs.append({"workers": workers, "registrations": count, "shards": len(report.manifest["shards"]),
                     "seconds": elapsed, "registrations_per_s": count / elapsed,
                     "cpu_seconds": cpu, "registrations_per_cpu_s": count / cpu,
                     "load_average_before_after": [load_before, os.getloadavg()[0]],
                     "bytes_per_registration": size / max(count, 1)})
    print(json.dumps({
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "python": platform.python_version()},
        "settings": {"worlds": args.worlds, "sensor": args.sensor, "scans": args.scans,
                     "guesses": args.guesses, "pairs_per_shard": args.pairs_per_shard,
                     "strategy": args.strategy, "num_samples": config.num_samples},
        "builds": runs,
        "stage_ms": {source.world: stage_times_ms(source, config) for source in sources},
    }, indent=2))


if __name__ == "__main__":
    main()

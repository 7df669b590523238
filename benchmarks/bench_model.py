"""Time MC-dropout inference of the covariance network on one 2048-point pair; print JSON.

For each config (default: realtime and paper) the TorchScript module (what the node runs,
built with `torch.jit.script`, untrained weights: speed does not depend on them) is timed
on a synthetic 2048 + 2048-point street-like pair for N = 1, 10 and 20 MC samples: median
and 90th percentile wall time of `forward(reading, reference, T_hat, N)` in milliseconds,
plus parameter counts. Torch runs with `torch.set_num_threads(2)` (the target machine has
2 cores) unless --threads says otherwise. The load average before and after is printed
too: the cores are shared, and a busy neighbour inflates the numbers.

    .venv/bin/python benchmarks/bench_model.py
    .venv/bin/python benchmarks/bench_model.py --configs realtime --repeats 50
    .venv/bin/python benchmarks/bench_model.py --configs realtime \
        --override '{"dropout_start": "sa4"}'        # what moving the dropout start costs
    .venv/bin/python benchmarks/bench_model.py --model models/realtime.pt   # the shipped file

--model times exported model files (verified against their manifest, as the node loads
them) instead of freshly built configs; `--runtime file compiled` times each file as it is
and in the compiled form the node runs (dbicp_ros/model/runtime.py; the same pair every
call, so the reference's levels are not reused as in the node's chain of scans). Besides
the wall time, "cpu_median_ms" is the calling thread's CPU time (time.thread_time), less
sensitive to a busy machine than the wall time with one torch thread.

    .venv/bin/python benchmarks/bench_model.py --model models/realtime.pt --runtime file compiled --threads 1
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings

import numpy as np
import torch

from dbicp_ros.model.network import build_model, count_parameters, network_config
from provenance import recorded_path  # benchmarks/provenance.py, beside this script


def synthetic_pair(num_points: int = 2048, seed: int = 0):
    """A street-like pair: ground plane, two walls and clutter around a sensor, sampled
    twice with noise; the reading is the reference seen 1 m further along x."""
    rng = np.random.default_rng(seed)

    def scan():
        n_ground, n_wall = num_points // 2, num_points // 4
        r = rng.uniform(2.0, 40.0, n_ground)
        a = rng.uniform(-np.pi, np.pi, n_ground)
        ground = np.c_[r * np.cos(a), r * np.sin(a), np.full(n_ground, -1.7)]
        x = rng.uniform(-40.0, 40.0, (2, n_wall))
        z = rng.uniform(-1.7, 3.0, (2, n_wall))
        walls = np.r_[np.c_[x[0], np.full(n_wall, 6.0), z[0]], np.c_[x[1], np.full(n_wall, -7.0), z[1]]]
        clutter = rng.uniform([-30, -6, -1.7], [30, 6, 1.0], (num_points - n_ground - 2 * n_wall, 3))
        return np.r_[ground, walls, clutter] + rng.normal(0.0, 0.02, (num_points, 3))

    T_hat = np.eye(4)
    T_hat[0, 3] = 1.0
    reference = scan()
    reading = scan() - T_hat[:3, 3]
    return (torch.from_numpy(reading.astype(np.float32)), torch.from_numpy(reference.astype(np.float32)),
            torch.from_numpy(T_hat))


def time_forward(module, pair, num_samples: int, repeats: int, warmup: int) -> dict:
    reading, reference, T_hat = pair
    with torch.no_grad():
        for _ in range(warmup):
            module(reading, reference, T_hat, num_samples)
        times, cpu_times = [], []
        for _ in range(repeats):
            start, cpu_start = time.perf_counter(), time.thread_time()
            module(reading, reference, T_hat, num_samples)
            times.append(time.perf_counter() - start)
            cpu_times.append(time.thread_time() - cpu_start)
    times_ms = np.array(times) * 1e3
    return {"median_ms": round(float(np.median(times_ms)), 2),
            "p90_ms": round(float(np.percentile(times_ms, 90)), 2),
            "cpu_median_ms": round(float(np.median(cpu_times) * 1e3), 2),
            "repeats": repeats}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", nargs="+", default=["realtime", "paper"])
    parser.add_argument("--samples", nargs="+", type=int, default=[1, 10, 20])
    parser.add_argument("--repeats", type=int, default=30, help="timed calls per N (paper: a third)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--override", type=json.loads, default={},
                        help="JSON dict of NetworkConfig fields applied to every config")
    parser.add_argument("--eager", action="store_true", help="time the eager module, not TorchScript")
    parser.add_argument("--model", nargs="+", default=None, metavar="PT",
                        help="exported model files to time instead of --configs")
    parser.add_argument("--runtime", nargs="+", default=["file"], choices=("file", "compiled"),
                        help="with --model: the file's module as it is and/or its compiled form")
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    warnings.filterwarnings("ignore", message=".*torch.jit.script.*deprecated.*")
    pair = synthetic_pair()
    report = {"torch": torch.__version__, "threads": torch.get_num_threads(),
              "num_points": int(pair[0].shape[0]), "scripted": not args.eager,
              "loadavg_before": [round(v, 2) for v in os.getloadavg()], "configs": {}}
    for path in args.model or []:
        from dbicp_ros.model.loader import load_network

        from dbicp_ros.model.runtime import compile_for_inference

        stored = load_network(path, exported_only=True)
        file_module, metadata = stored.model, stored.metadata
        entry = {"file": recorded_path(path), "sha256": metadata["model_sha256"], "config": metadata["config_name"],
                 "parameters": metadata["num_parameters"], "dropout_start": metadata["dropout"]["start"],
                 "dropout_p": metadata["dropout"]["p"]}
        for runtime in args.runtime:
            module = file_module if runtime == "file" else compile_for_inference(file_module, metadata)
            timings = {f"N={n}": time_forward(module, pair, n, args.repeats, warmup=5) for n in args.samples}
            if len(args.runtime) == 1 and runtime == "file":
                entry.update(timings)  # the layout before --runtime existed
            else:
                entry[runtime] = timings
        report["configs"][recorded_path(path)] = entry
    for name in [] if args.model else args.configs:
        config = network_config(name).replace(**args.override) if args.override else network_config(name)
        model = build_model(config).eval()
        module = model if args.eager else torch.jit.script(model)
        repeats = max(3, args.repeats // 3) if name == "paper" else args.repeats
        entry = {"parameters": count_parameters(model), "dropout_start": config.dropout_start,
                 "dropout_p": config.dropout_p}
        for n in args.samples:
            entry[f"N={n}"] = time_forward(module, pair, n, repeats, warmup=2 if name == "paper" else 5)
        report["configs"][name] = entry
    report["loadavg_after"] = [round(v, 2) for v in os.getloadavg()]
    json.dump(report, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())

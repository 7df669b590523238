"""Probe: a guess-aligned model in a process of its own, beside ICP (a probe of the
initial-guess record, not a benchmark of the node). Prints JSON.

Scans: benchmarks/bench_pipeline.py's simulated HDL-64E street (seed 3), prepared as the
node prepares them (`prepare_scan`). Each consecutive pair is registered from the previous
pair's T_hat, three ways, in turn, twice over the sequence (median and p95 ms):
- icp_alone: `register` only;
- sequential: `register`, then the model's prediction (N = 20, AOTInductor) here;
- beside_in_a_process: the pair and T_init sent through a pipe to a child process that holds
  the same model, `register` here, then waiting for the child's covariance.

    PYTHONPATH=. .venv/bin/python docs/results/v2/experiments/initial_guess_alignment/process_probe.py MODEL.pt [SCANS]
"""
import json, sys, time
import multiprocessing as mp
import numpy as np

MODEL = sys.argv[1]
SCANS = int(sys.argv[2]) if len(sys.argv) > 2 else 40


def server(connection, model_path):
    import torch
    torch.set_num_threads(1)
    from dbicp_ros.covariance.learned import LearnedCovariance
    from dbicp_ros.registration import ICPConfig
    estimator = LearnedCovariance(model_path, ICPConfig(), mc_samples=20, model_runtime="aot")
    connection.send("ready")
    while True:
        message = connection.recv()
        if message is None:
            return
        reading, reference, T_init, seed = message
        estimate = estimator.predict(reading, reference, T_init, seed)
        connection.send((estimate.cov, estimate.mean))


def main():
    sys.path.insert(0, "benchmarks")
    import torch
    torch.set_num_threads(1)
    from bench_pipeline import simulated_scans
    from dbicp_ros.covariance.learned import LearnedCovariance
    from dbicp_ros.registration import ICPConfig, prepare_scan, register
    config = ICPConfig()
    xyz, _, _ = simulated_scans(SCANS + 1, 3)
    prepared = [prepare_scan(points, config, np.random.default_rng(k)) for k, points in enumerate(xyz)]
    local = LearnedCovariance(MODEL, config, mc_samples=20, model_runtime="aot")
    parent, child = mp.get_context("spawn").Pipe()
    process = mp.get_context("spawn").Process(target=server, args=(child, MODEL), daemon=True)
    process.start()
    assert parent.recv() == "ready"
    rows = {"icp_alone": [], "sequential": [], "beside_in_a_process": []}
    for rep in range(2):
        T_prev = np.eye(4)
        for k in range(1, len(prepared)):
            reading, reference = prepared[k], prepared[k - 1]
            t0 = time.perf_counter()
            result = register(reading, reference, T_prev, config)
            t1 = time.perf_counter()
            rows["icp_alone"].append(1e3 * (t1 - t0))
            t0 = time.perf_counter()
            result = register(reading, reference, T_prev, config)
            local.predict(result.reading_points, result.reference_points, result.T_init, k)
            rows["sequential"].append(1e3 * (time.perf_counter() - t0))
            t0 = time.perf_counter()
            parent.send((reading.points, reference.points, T_prev, k))
            result = register(reading, reference, T_prev, config)
            cov, mean = parent.recv()
            rows["beside_in_a_process"].append(1e3 * (time.perf_counter() - t0))
            T_prev = result.T_hat
    parent.send(None)
    process.join(5)
    print(json.dumps({name: {"median_ms": round(float(np.median(v)), 3), "p95_ms": round(float(np.percentile(v, 95)), 3),
                             "n": len(v)} for name, v in rows.items()}, indent=1))


if __name__ == "__main__":
    main()

"""Benchmark of the ICP chain: per-stage wall time of the node's per-scan work.

Each scan is prepared once (crop, sample, normals), as the node does, and registered to the
previous one (ICP), then both analytic covariances are computed (hessian, censi). Prints one
JSON object: median, p99 and mean milliseconds per stage over the registrations, the
per-scan total of the node's chain with the Hessian covariance (crop + sample + normals +
ICP + hessian), ICP iteration counts, the registration errors against the ground truth, the
machine and the ICPConfig.

Scans (generated before timing):
    scene: test/fixtures/structured_scene.py's walled yard, uniform surface samples with 1 cm noise,
           the sensor moving 0.5 m and turning 1 degree per scan;
    sim:   dbicp_ros.sim ray-cast sweeps (HDL-64 in the street world) along its trajectory.
The initial guess is the true motion perturbed by 10 cm and 0.5 degree.

    .venv/bin/python benchmarks/bench_registration.py [--source scene|sim] [--pairs 50]
        [--points 120000] [--seed 0] [--fine-correspondence-distance M] [--fine-kernel-scale M]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from dbicp_ros import se3
from dbicp_ros.covariance import analytic
from dbicp_ros.registration import ICPConfig, prepare_scan, register

GUESS_ERROR = np.array([0.1, 0.0, 0.0, 0.0, 0.0, np.radians(0.5)])
PREPARE_STAGES = ("crop", "sample", "normals")


def scene_scans(count: int, num_points: int, seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """`count` scans of the structured yard and their sensor poses T_world_sensor."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test" / "fixtures"))
    from structured_scene import pose, scan_from_pose, structured_scene

    scene, rng = structured_scene(), np.random.default_rng(seed)
    poses = [pose(x=-12.0 + 0.5 * k, y=0.3 * np.sin(0.2 * k), z=1.8, yaw=np.radians(k)) for k in range(count)]
    return [scan_from_pose(scene, T, num_points, 0.01, rng) for T in poses], poses


def sim_scans(count: int, seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """`count` simulated HDL-64 sweeps of the street world (no motion distortion)."""
    from dbicp_ros.sim import SENSORS, make_trajectory, make_world, simulate_scan

    world, rng = make_world("street", seed=seed), np.random.default_rng(seed)
    trajectory = make_trajectory(world, count, rng, speed_range=(5.0, 10.0))
    poses = [trajectory.poses[k] for k in range(count)]
    return [simulate_scan(world, SENSORS["hdl64"], T, rng) for T in poses], poses


def summary(values) -> dict:
    values = np.asarray(values, dtype=float)
    return {"median_ms": float(np.median(values)), "p99_ms": float(np.percentile(values, 99)),
            "mean_ms": float(values.mean())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--source", choices=("scene", "sim"), default="scene")
    parser.add_argument("--pairs", type=int, default=50, help="timed registrations")
    parser.add_argument("--points", type=int, default=120_000, help="points per scan (scene source)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fine-correspondence-distance", type=float, default=None, metavar="M",
                        help="icp.fine_correspondence_distance (default: ICPConfig's; 0: one pass)")
    parser.add_argument("--fine-kernel-scale", type=float, default=None, metavar="M",
                        help="icp.fine_kernel_scale (default: ICPConfig's, 0: least squares)")
    args = parser.parse_args()

    fine = {} if args.fine_correspondence_distance is None else {
        "fine_correspondence_distance": args.fine_correspondence_distance}
    if args.fine_kernel_scale is not None:
        fine["fine_kernel_scale"] = args.fine_kernel_scale
    config = ICPConfig(seed=args.seed, **fine)
    if args.source == "scene":
        scans, poses = scene_scans(args.pairs + 1, args.points, args.seed)
    else:
        scans, poses = sim_scans(args.pairs + 1, args.seed)
    rng = np.random.default_rng(config.seed)
    prepare_scan(scans[0], config, np.random.default_rng(0))  # warm-up (imports, caches)

    stages = {name: [] for name in (*PREPARE_STAGES, "icp", "hessian", "censi", "total_hessian")}
    iterations, converged, errors_mm, errors_deg = [], [], [], []
    reference = None
    for k, points in enumerate(scans):
        timings: dict = {}
        scan = prepare_scan(points, config, rng, timings)
        if reference is not None:
            T = se3.inverse(poses[k - 1]) @ poses[k]
            start = time.perf_counter()
            result = register(scan, reference, T @ se3.exp(GUESS_ERROR), config)
            icp_done = time.perf_counter()
            analytic.hessian_covariance(result)
            hessian_done = time.perf_counter()
            analytic.censi_covariance(result, config.sensor_noise_std)
            censi_done = time.perf_counter()
            timings.update(icp=1e3 * (icp_done - start), hessian=1e3 * (hessian_done - icp_done),
                           censi=1e3 * (censi_done - hessian_done))
            timings["total_hessian"] = sum(timings[s] for s in (*PREPARE_STAGES, "icp", "hessian"))
            for name in stages:
                stages[name].append(timings[name])
            iterations.append(result.num_iterations)
            converged.append(result.converged)
            xi = se3.xi_error(result.T_hat, T)
            errors_mm.append(1e3 * float(np.linalg.norm(xi[:3])))
            errors_deg.append(float(np.degrees(np.linalg.norm(xi[3:]))))
        reference = scan

    import open3d
    import scipy

    report = {
        "benchmark": "registration", "source": args.source, "registrations": len(iterations),
        "points_per_scan_median": int(np.median([len(p) for p in scans])),
        "stages": {name: summary(values) for name, values in stages.items()},
        "icp_iterations": {"median": float(np.median(iterations)), "max": int(max(iterations)),
                           "converged_fraction": float(np.mean(converged))},
        "error": {"translation_mm_median": float(np.median(errors_mm)),
                  "rotation_deg_median": float(np.median(errors_deg))},
        "machine": {"cpu_count": os.cpu_count(), "machine": platform.machine(), "python": platform.python_version(),
                    "numpy": np.__version__, "scipy": scipy.__version__, "open3d": open3d.__version__},
        "config": config.to_dict(),
    }
    print(json.dumps(report, indent=2, default=str))


if __name__ == "__main__":
    main()

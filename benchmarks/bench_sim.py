"""Benchmark of the LiDAR simulator: sweeps simulated per second per world and sensor.

Prints one JSON object: the machine (CPU count, open3d version), and per world (400 m of
path) the build time of the world and of its ray-casting scene, its triangle count, the
platform driven through it (dbicp_ros.sim.platforms.PLATFORM_FOR_WORLD; the car at 5-15
m/s), and per sensor the sweeps per second, rays
cast per second and mean returns per sweep, with motion distortion on (each column cast
from its own pose) as `dbicp sim` runs by default.

    .venv/bin/python benchmarks/bench_sim.py [--scans 10] [--worlds street corridor]
        [--sensors hdl64 vlp16]

With --icp-errors it instead measures the realism of the simulated sensor: the project's
ICP on consecutive sweeps of each world with the paper's initial guesses (PaperGuess, K per
pair), over several seeds (a world, trajectory at 6-15 m/s and sensor draws per seed), and
prints the std and mean of xi = log(T_hat^-1 T) per axis (cm, deg), to compare with the
KITTI figures of issue 3 (std 2.2, 1.0, 0.8 cm, 0.10, 0.05, 0.06 deg; x mean +1.5 cm):

    .venv/bin/python benchmarks/bench_sim.py --icp-errors --worlds street --sensors hdl64 \
        --seeds 0 1 2 3 --scans 50 --guesses 4
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from dbicp_ros.sim import SENSORS, WORLD_KINDS, make_trajectory, make_world, simulate_sweep
from dbicp_ros.sim.platforms import PLATFORM_FOR_WORLD


def bench_world(kind: str, sensors: list[str], scans: int, seed: int, moving_objects: int = 0,
                vegetation: int = 0) -> dict:
    from dbicp_ros.sim.worlds import MOVING_OBJECT_WORLDS, VEGETATION_WORLDS

    options = {"moving_objects": moving_objects if kind in MOVING_OBJECT_WORLDS else 0,
               "vegetation": vegetation if kind in VEGETATION_WORLDS else 0}
    start = time.perf_counter()
    world = make_world(kind, seed, length=400.0, **options)
    built = time.perf_counter()
    world.scene()
    scene_built = time.perf_counter()
    carrier = PLATFORM_FOR_WORLD[kind]
    trajectory = make_trajectory(world, scans + 1, np.random.default_rng(seed), platform=carrier,
                                 speed_range=(5.0, 15.0) if carrier == "car" else None)
    result = {"build_world_s": built - start, "build_scene_s": scene_built - built,
              "triangles": world.num_triangles, "platform": carrier, **options, "sensors": {}}
    for name in sensors:
        sensor = SENSORS[name]
        rng = np.random.default_rng(seed)
        simulate_sweep(world, sensor, trajectory.poses[0], rng, trajectory.pose_at, trajectory.stamps[0])  # warm-up
        points = 0
        start = time.perf_counter()
        for k in range(1, scans + 1):
            points += len(simulate_sweep(world, sensor, trajectory.poses[k], rng, trajectory.pose_at,
                                         trajectory.stamps[k]))
        elapsed = time.perf_counter() - start
        result["sensors"][name] = {"scans_per_s": scans / elapsed, "rays_per_s": scans * sensor.num_rays / elapsed,
                                   "points_per_scan": points / scans, "rays_per_scan": sensor.num_rays}
    return result


def icp_errors(kind: str, sensor_name: str, seeds: list[int], scans: int, guesses: int,
               motion_distortion: bool) -> dict:
    from dbicp_ros import se3
    from dbicp_ros.dataset.initial_guess import PairMotion, PaperGuess
    from dbicp_ros.registration.config import ICPConfig
    from dbicp_ros.registration.icp import prepare_scan, register
    from dbicp_ros.sim.sequence import SimulatedSequence

    config, guess, xis, speeds = ICPConfig(), PaperGuess(), [], []
    start = time.perf_counter()
    for seed in seeds:
        world = make_world(kind, seed, length=max(300.0, 1.6 * scans + 60.0))
        trajectory = make_trajectory(world, scans, np.random.default_rng([seed, 1]), speed_range=(6.0, 15.0))
        sequence = SimulatedSequence(world, SENSORS[sensor_name], trajectory, seed, motion_distortion)
        prepared = [prepare_scan(scan.points, config, np.random.default_rng([seed, 2, k]))
                    for k, scan in enumerate(sequence)]
        rng = np.random.default_rng([seed, 3])
        for k, T in enumerate(trajectory.relative_poses()):
            for T_init in guess.sample(PairMotion(T_gt=T), guesses, rng).T_init:
                xis.append(se3.xi_error(register(prepared[k + 1], prepared[k], T_init, config).T_hat, T))
        speeds.append(float(trajectory.speeds.mean()))
    xis = np.array(xis)
    in_cm_deg = np.array([100.0] * 3 + [180.0 / np.pi] * 3)
    return {"registrations": len(xis), "mean_speed_mps": float(np.mean(speeds)),
            "std_cm_deg": (xis.std(axis=0) * in_cm_deg).round(3).tolist(),
            "mean_cm_deg": (xis.mean(axis=0) * in_cm_deg).round(3).tolist(),
            "seconds": time.perf_counter() - start}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scans", type=int, default=10, help="timed sweeps per world and sensor")
    parser.add_argument("--worlds", nargs="+", default=list(WORLD_KINDS), choices=WORLD_KINDS)
    parser.add_argument("--sensors", nargs="+", default=list(SENSORS), choices=list(SENSORS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--icp-errors", action="store_true", help="measure ICP error statistics instead")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3], help="--icp-errors: seeds")
    parser.add_argument("--guesses", type=int, default=4, help="--icp-errors: initial guesses per pair")
    parser.add_argument("--no-motion-distortion", action="store_true")
    parser.add_argument("--moving-objects", type=int, default=0,
                        help="moving cars and pedestrians in the worlds that take them (street, campus)")
    parser.add_argument("--vegetation", type=int, default=0,
                        help="vegetation clumps per 100 m^2 in the worlds that take them (forest, campus, plain)")
    args = parser.parse_args()
    if args.icp_errors:
        report = {"benchmark": "sim-icp-errors", "protocol": "paper initial guesses, ICPConfig defaults",
                  "motion_distortion": not args.no_motion_distortion,
                  "worlds": {kind: {name: icp_errors(kind, name, args.seeds, args.scans, args.guesses,
                                                     not args.no_motion_distortion)
                                    for name in args.sensors} for kind in args.worlds}}
        print(json.dumps(report, indent=2))
        return
    import open3d

    report = {"benchmark": "sim", "cpu_count": os.cpu_count(), "machine": platform.machine(),
              "open3d": open3d.__version__, "scans_timed": args.scans, "motion_distortion": True,
              "worlds": {kind: bench_world(kind, args.sensors, args.scans, args.seed, args.moving_objects,
                                           args.vegetation) for kind in args.worlds}}
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()

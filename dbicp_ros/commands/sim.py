"""`dbicp sim`: simulate a LiDAR sequence in a procedural world and write it to disk.

Output folder layout (--out DIR):
    DIR/kitti/     KITTI odometry sequence (velodyne/*.bin, calib.txt, poses.txt, times.txt)
    DIR/rosbag2/   rosbag2 with /points (PointCloud2) and /ground_truth (Odometry)
    DIR/sim.json   everything needed to regenerate the sequence (world, sensor, trajectory
                   settings, seed) and the world pose of the first scan
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from dbicp_ros.sim.sensors import SENSORS
from dbicp_ros.sim.worlds import WORLD_KINDS

FORMATS = ("kitti", "rosbag2", "both")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "sim", help="simulate a LiDAR sequence (KITTI folder and/or rosbag2)",
        description="Ray-cast a spinning LiDAR along a random vehicle trajectory through a "
                    "procedurally generated, seeded world, and write the sweeps with exact "
                    "ground-truth poses.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--world", choices=WORLD_KINDS, default="street",
                        help="world kind: corridor (tunnel, featureless along its axis), plain "
                             "(wide, nearly flat, few objects), street (city blocks, cars, poles, "
                             "trees, kerbs), forest (trees on uneven ground)")
    parser.add_argument("--sensor", choices=sorted(SENSORS), default="hdl64",
                        help="sensor model: hdl64 (Velodyne HDL-64E, KITTI), hdl32 (HDL-32E, "
                             "nuScenes), vlp16 (VLP-16), os1_64 (Ouster OS1-64)")
    parser.add_argument("--scans", type=int, default=50, help="number of sweeps to simulate")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the world, the trajectory and every sensor effect")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="output folder (kitti/, rosbag2/ and sim.json are written inside)")
    parser.add_argument("--format", choices=FORMATS, default="both", help="what to write")
    parser.add_argument("--storage", choices=("sqlite3", "mcap"), default="sqlite3",
                        help="rosbag2 storage plugin")
    parser.add_argument("--preview", type=Path, default=None, metavar="PNG",
                        help="also write a bird's-eye-view PNG of one sweep, coloured by height")
    parser.add_argument("--preview-scan", type=int, default=0, metavar="INDEX",
                        help="which sweep the preview shows (0-based)")
    parser.add_argument("--rate", type=float, default=10.0, help="sensor rate, Hz (sweeps per second)")
    parser.add_argument("--min-speed", type=float, default=0.0, help="lowest target speed, m/s")
    parser.add_argument("--max-speed", type=float, default=15.0, help="highest target speed, m/s")
    parser.add_argument("--mount-height", type=float, default=1.73,
                        help="sensor height above the ground, m (KITTI: 1.73)")
    parser.add_argument("--world-length", type=float, default=None, metavar="M",
                        help="length of the world's drivable path, m (default: enough for the "
                             "trajectory at --max-speed, at least 300)")
    parser.add_argument("--no-motion-distortion", action="store_true",
                        help="cast every column from the sweep's reference pose (no skew)")
    parser.add_argument("--range-noise", type=float, default=None, metavar="M",
                        help="override the sensor's Gaussian range noise std, m")
    parser.add_argument("--beam-jitter", type=float, default=None, metavar="DEG",
                        help="override the sensor's beam-angle jitter std, degrees")
    parser.add_argument("--elevation-bias", type=float, default=None, metavar="DEG",
                        help="override the sensor's systematic elevation error, degrees (true beam "
                             "elevation minus reported; KITTI's HDL-64E: about 0.22)")
    parser.add_argument("--beam-elevation-error", type=float, default=None, metavar="DEG",
                        help="override the std of the per-laser elevation calibration error, degrees "
                             "(fixed per unit)")
    parser.add_argument("--beam-range-offset", type=float, default=None, metavar="M",
                        help="override the std of the per-laser range offset, m (fixed per unit)")
    parser.add_argument("--calibration-seed", type=int, default=None, metavar="N",
                        help="which sensor unit: seeds the per-laser calibration errors")
    parser.add_argument("--dropout", type=float, default=None, metavar="P",
                        help="override the sensor's random dropout probability, 0-1")
    parser.add_argument("--range-dropout", type=float, default=None, metavar="P",
                        help="override the extra dropout probability at max range, 0-1 "
                             "(grows with (range / max range)^2)")
    parser.add_argument("--azimuth-steps", type=int, default=None, metavar="N",
                        help="override the columns per revolution (horizontal resolution 360/N deg)")
    parser.set_defaults(func=run)


def sensor_from_args(args: argparse.Namespace):
    """The chosen sensor model with the command-line overrides applied."""
    overrides = {"range_noise_std": args.range_noise, "beam_jitter_std_deg": args.beam_jitter,
                 "elevation_bias_deg": args.elevation_bias,
                 "beam_elevation_error_std_deg": args.beam_elevation_error,
                 "beam_range_offset_std": args.beam_range_offset, "calibration_seed": args.calibration_seed,
                 "dropout_prob": args.dropout, "range_dropout_prob": args.range_dropout,
                 "azimuth_steps": args.azimuth_steps}
    sensor = SENSORS[args.sensor]
    changes = {key: value for key, value in overrides.items() if value is not None}
    sweep_period = 1.0 / args.rate if args.rate > 0 else sensor.sweep_period
    return sensor.replace(sweep_period=sweep_period, **changes)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from dbicp_ros.sim.preview import save_preview
    from dbicp_ros.sim.sequence import make_simulated_sequence, world_length_for
    from dbicp_ros.sim.writers import KITTI_TR, KittiWriter, Rosbag2Writer

    if args.scans < 1:
        raise SystemExit("dbicp sim: --scans must be >= 1")
    if args.rate <= 0:
        raise SystemExit("dbicp sim: --rate must be positive (Hz)")
    if not 0 <= args.preview_scan < args.scans:
        raise SystemExit(f"dbicp sim: --preview-scan must lie in [0, {args.scans - 1}]")
    try:
        sensor = sensor_from_args(args)
        length = args.world_length or world_length_for(args.scans, args.max_speed, args.rate)
        sequence = make_simulated_sequence(
            args.world, sensor, args.scans, args.seed, rate=args.rate,
            speed_range=(args.min_speed, args.max_speed), mount_height=args.mount_height,
            motion_distortion=not args.no_motion_distortion, world_length=length)
    except ValueError as error:
        raise SystemExit(f"dbicp sim: {error}") from None
    trajectory = sequence.trajectory
    twists = trajectory.twist_at(trajectory.stamps)

    args.out.mkdir(parents=True, exist_ok=True)
    try:
        kitti = KittiWriter(args.out / "kitti") if args.format in ("kitti", "both") else None
        bag = (Rosbag2Writer(args.out / "rosbag2", sensor.frame_id, storage=args.storage)
               if args.format in ("rosbag2", "both") else None)
    except ValueError as error:
        raise SystemExit(f"dbicp sim: {error}") from None
    num_points = []
    try:
        for index, scan in enumerate(tqdm(sequence.sweeps(), total=len(sequence), unit="scan",
                                          desc=f"sim {args.world}/{args.sensor}")):
            num_points.append(len(scan))
            if kitti:
                kitti.write(scan)
            if bag:
                bag.write(scan, twists[index])
            if args.preview is not None and index == args.preview_scan:
                relative = np.linalg.solve(scan.T_world_sensor, np.column_stack(
                    [trajectory.poses[:, :3, 3], np.ones(len(trajectory))]).T).T
                save_preview(scan.points, args.preview, trajectory_xy=relative[:, :2],
                             title=f"{args.world} / {args.sensor} / seed {args.seed} / scan {index}: "
                                   f"{len(scan)} points")
    finally:
        if bag:
            bag.close()
    if kitti:
        kitti.close()

    metadata = {
        "world": {"kind": sequence.world.kind, "seed": sequence.world.seed,
                  "length_m": length, "triangles": sequence.world.num_triangles},
        "sensor": dataclasses.asdict(sensor),
        "trajectory": {"scans": args.scans, "rate_hz": args.rate, "speed_range_mps": [args.min_speed, args.max_speed],
                       "mount_height_m": args.mount_height, "seed": [args.seed, 1],
                       "distance_m": float(np.sum(np.linalg.norm(np.diff(trajectory.poses[:, :3, 3], axis=0), axis=1)))},
        "motion_distortion": not args.no_motion_distortion,
        "scan_seeds": f"numpy.random.default_rng([{args.seed}, index])",
        "frames": {"world": "map", "sensor": sensor.frame_id,
                   "bag_ground_truth": f"nav_msgs/Odometry map -> {sensor.frame_id}"},
        "T_map_sensor_first_scan": trajectory.poses[0].tolist(),
        "kitti_Tr_cam0_lidar": KITTI_TR.tolist() if kitti else None,
        "rosbag2_storage": args.storage if bag else None,
        "points_per_scan": {"mean": float(np.mean(num_points)), "min": int(np.min(num_points)),
                            "max": int(np.max(num_points))},
    }
    (args.out / "sim.json").write_text(json.dumps(metadata, indent=2) + "\n")
    print(json.dumps({"out": str(args.out), "scans": args.scans,
                      "points_per_scan": metadata["points_per_scan"],
                      "distance_m": metadata["trajectory"]["distance_m"]}))
    return 0

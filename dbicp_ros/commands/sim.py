"""`dbicp sim`: simulate a LiDAR sequence in a procedural world and write it to disk
(argument parsing and printing; dbicp_ros.sim.recording.record_simulation simulates and
writes).

Output folder (--out DIR): DIR/kitti/ (a KITTI odometry sequence), DIR/rosbag2/ (/points
and /ground_truth) and DIR/sim.json (everything needed to regenerate the sequence, the
world pose of the first scan and the environment label, which `dbicp dataset --source
DIR/rosbag2` reads). Exit codes: 0 written; 1 a file that cannot be written; 2 bad
arguments or an output folder that already holds a recording; 130 interrupted.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from dbicp_ros.commands.common import HelpFormatter, add_progress_argument
from dbicp_ros.commands.exit_codes import EXIT_OK
from dbicp_ros.sim.platforms import PLATFORMS
from dbicp_ros.sim.recording import FORMATS
from dbicp_ros.sim.sensors import SENSORS
from dbicp_ros.sim.worlds import MOVING_OBJECT_WORLDS, VEGETATION_WORLDS, WORLD_KINDS


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "sim", help="simulate a LiDAR sequence (KITTI folder and/or rosbag2)",
        description="Ray-cast a spinning or Livox-class LiDAR along a random vehicle trajectory through a "
                    "procedurally generated, seeded world, and write the sweeps with exact "
                    "ground-truth poses.",
        formatter_class=HelpFormatter)
    parser.add_argument("--world", choices=WORLD_KINDS, default="street",
                        help="world kind: corridor (tunnel, featureless along its axis), plain "
                             "(wide, nearly flat, few objects), street (city blocks, cars, poles, "
                             "trees, kerbs), forest (trees on uneven ground), indoor (rooms, "
                             "corridors, doorways, furniture, ceiling), stairwell (switch-back "
                             "flights in a shaft; the path climbs), garage (low ceiling, pillars, "
                             "parked cars, a ramp), campus (buildings, lawns, walkways, trees, "
                             "benches), construction (containers, piles, fences, machines, "
                             "uneven ground)")
    parser.add_argument("--sim-platform", "--platform", dest="platform", choices=tuple(PLATFORMS),
                        default="car",
                        help="what carries the sensor: car (0-15 m/s by default, up to 25), handheld "
                             "(walking 0.5-1.8 m/s, yaw up to 90 deg/s, pitch and roll 30-60 deg/s, "
                             "hand shake), legged (0.3-1.5 m/s, gait oscillation, turns on the spot), "
                             "indoor (wheeled robot 0.2-1.2 m/s, planar, rotations on the spot)")
    parser.add_argument("--sim-moving-objects", "--moving-objects", dest="moving_objects", type=int,
                        default=0, metavar="N",
                        help=f"cars and pedestrians moving between sweeps ({', '.join(MOVING_OBJECT_WORLDS)} "
                             "only; 0: none)")
    parser.add_argument("--sim-vegetation", "--vegetation", dest="vegetation", type=int, default=0,
                        metavar="N",
                        help=f"grass tufts and small bushes per 100 square metres near the path "
                             f"({', '.join(VEGETATION_WORLDS)} only; 0: none)")
    parser.add_argument("--sensor", choices=sorted(SENSORS), default="hdl64",
                        help="sensor model: hdl64 (Velodyne HDL-64E, KITTI), hdl32 (HDL-32E, "
                             "nuScenes), vlp16 (VLP-16), vlp32c, os0/os1/os2_{32,64,128} (Ouster), "
                             "hesai_xt32, hesai_p64, os1_64 (Ouster OS1-64); livox_avia, livox_mid360: "
                             "non-repetitive Livox-class patterns (not spinning: deskew them by the "
                             "per-point time field, never by azimuth)")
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
    parser.add_argument("--min-speed", type=float, default=None,
                        help="lowest target speed, m/s (default: the platform's; car 0)")
    parser.add_argument("--max-speed", type=float, default=None,
                        help="highest target speed, m/s (default: the platform's; car 15)")
    parser.add_argument("--rotation-scale", type=float, default=1.0, metavar="F",
                        help="multiply the platform's rotation rates (turns, the handheld look-around "
                             "and hand shake) by F: below 1 a calmer operator, above 1 a hurried one")
    parser.add_argument("--mount-height", type=float, default=None,
                        help="sensor height above the ground, m (default: the platform's; car 1.73 "
                             "as KITTI)")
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
                        help="override the columns per revolution (horizontal resolution 360/N deg; "
                             "for the Livox patterns: the firings per sweep)")
    parser.add_argument("--randomise-noise", action="store_true",
                        help="draw every measurement effect of the sensor for this sequence "
                             "(domain randomisation, dbicp_ros.sim.sensors.NoiseRanges) instead of "
                             "the model's values and the overrides above")
    parser.add_argument("--randomise-layout", action="store_true",
                        help="draw the spinning sensor's beam layout for this sequence: vertical "
                             "field of view stretched and shifted, every second beam dropped or not, "
                             "another column count (dbicp_ros.sim.sensors.LayoutRanges)")
    add_progress_argument(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dbicp_ros.sim.recording import record_simulation, sensor_with_overrides

    sensor = sensor_with_overrides(
        args.sensor, args.rate, range_noise_std=args.range_noise, beam_jitter_std_deg=args.beam_jitter,
        elevation_bias_deg=args.elevation_bias, beam_elevation_error_std_deg=args.beam_elevation_error,
        beam_range_offset_std=args.beam_range_offset, calibration_seed=args.calibration_seed,
        dropout_prob=args.dropout, range_dropout_prob=args.range_dropout, azimuth_steps=args.azimuth_steps)
    platform = PLATFORMS[args.platform]
    speed_range = (platform.speed_range[0] if args.min_speed is None else args.min_speed,
                   platform.speed_range[1] if args.max_speed is None else args.max_speed)
    recording = record_simulation(
        args.out, args.world, sensor, args.scans, args.seed, rate=args.rate,
        speed_range=speed_range, mount_height=args.mount_height, platform=args.platform,
        moving_objects=args.moving_objects, vegetation=args.vegetation,
        motion_distortion=not args.no_motion_distortion, world_length=args.world_length,
        output_format=args.format, storage=args.storage, preview=args.preview,
        preview_scan=args.preview_scan, progress=not args.no_progress, randomise_noise=args.randomise_noise,
        randomise_layout=args.randomise_layout, rotation_scale=args.rotation_scale)
    print(json.dumps(recording.summary()))
    return EXIT_OK

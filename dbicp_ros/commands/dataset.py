"""`dbicp dataset`: build the ICP-error data set (argument parsing and printing;
dbicp_ros.dataset.builder builds, dbicp_ros.dataset.presets holds the named recipes).

    dbicp dataset --output data/train --sim-world street corridor --sim-sensor hdl64 \\
        --sim-scans 100 --preset realtime --workers 2
    dbicp dataset --output data/kitti00 --source /data/kitti/sequences/00 --environment kitti

Defaults without --preset: the constant-velocity strategy, K = 2 guesses per pair,
ICPConfig(); explicit options override a preset. Exit codes: 0 built (or merged); 1 a
source that cannot be read; 2 bad arguments or settings (or a folder holding a data set of
other settings); 130 interrupted (finished shards are kept, the same command resumes).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from dbicp_ros.commands.common import HelpFormatter
from dbicp_ros.commands.exit_codes import EXIT_OK
from dbicp_ros.dataset.presets import PRESETS, get_preset
from dbicp_ros.errors import ConfigError
from dbicp_ros.registration.deskew import DESKEWING_MODES, MODE_OFF, TIME_REFERENCES, TIME_UNITS, DeskewSettings

DEFAULT_PAPER_FRACTION = 0.5


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "dataset", help="build the ICP-error data set (registrations, errors, covariances)",
        description="Register consecutive scans from drawn initial guesses and store the "
                    "filtered pairs, T_hat, T_gt, T_init, xi, ICP diagnostics and analytic "
                    "covariances in shards with a manifest. Deterministic for a seed, resumable.",
        formatter_class=HelpFormatter)
    parser.add_argument("--out", "--output", "-o", dest="output", required=True,
                        help="data set folder (--out as in the other commands; --output is the same)")
    sources = parser.add_argument_group("sources")
    sources.add_argument("--source", action="append", default=[], metavar="PATH",
                         help="a recorded sequence with ground truth (KITTI folder, PCD folder, "
                              "rosbag2 / ROS 1 bag; a bag's only Odometry / PoseStamped / "
                              "PoseWithCovarianceStamped topic is taken as ground truth); repeatable")
    sources.add_argument("--source-option", action="append", default=[], metavar="KEY=VALUE",
                         help="open_sequence option for every --source (e.g. cloud_topic=/points, "
                              "gt_topic=/odom, gt_file=poses.txt); value parsed as JSON if it can be")
    sources.add_argument("--environment", action="append", default=[], metavar="LABEL",
                         help="environment label of each --source, in order (default: the world "
                              "kind in the sim.json beside it, written by dbicp sim, else its name)")
    sources.add_argument("--censi-noise-std", type=float, default=None, metavar="M",
                         help="sensor noise std (m) for the Censi covariance of recorded sources "
                              "(default: the ICP configuration's sensor_noise_std; simulated "
                              "sources use their sensor's range noise)")
    sources.add_argument("--sim-world", nargs="+", default=[], metavar="KIND",
                         help="simulated worlds generated on the fly (corridor, plain, street, forest, "
                              "indoor, stairwell, garage, campus, construction)")
    sources.add_argument("--sim-platform", nargs="+", default=["car"], metavar="NAME",
                         help="platforms carrying the simulated sensor (car, handheld, legged, indoor); "
                              "every world with every sensor and platform")
    sources.add_argument("--sim-moving-objects", type=int, default=0, metavar="N",
                         help="moving cars and pedestrians in each street and campus sequence (other "
                              "worlds have none; recorded per source)")
    sources.add_argument("--sim-vegetation", type=int, default=0, metavar="N",
                         help="grass tufts and bushes per 100 square metres in each forest, campus and "
                              "plain sequence (other worlds have none; recorded per source)")
    sources.add_argument("--sim-sensor", nargs="+", default=["hdl64"], metavar="NAME",
                         help="simulated sensors (dbicp_ros.sim.SENSORS: hdl64, hdl32, vlp16, vlp32c, "
                              "os0_32 ... os2_128, hesai_xt32, hesai_p64, os1_64, livox_avia, livox_mid360); "
                              "every world with every sensor")
    sources.add_argument("--sim-scans", type=int, default=100, help="scans per simulated sequence")
    sources.add_argument("--sim-seed", type=int, default=0,
                         help="seed of the first simulated sequence of each world and sensor")
    sources.add_argument("--sim-sequences", type=int, default=1, metavar="R",
                         help="sequences per world and sensor, seeds sim-seed .. sim-seed+R-1")
    sources.add_argument("--sim-rotation-scale", type=float, default=1.0, metavar="F",
                         help="multiply the simulated platform's rotation rates (turns, the handheld "
                              "look-around and hand shake) by F")
    sources.add_argument("--sim-max-speed", type=float, default=None, metavar="M_S",
                         help="top target speed of the simulated platform, m/s (default: the "
                              "platform's: car 15, handheld 1.8, legged 1.5, indoor 1.2)")
    sources.add_argument("--sim-rate", nargs="+", type=float, default=[10.0], metavar="HZ",
                         help="sensor rates, Hz (every world and sensor at each; default 10)")
    sources.add_argument("--sim-randomise-noise", action="store_true",
                         help="draw each simulated sequence's sensor noise, calibration, dropouts "
                              "and mixed pixels (domain randomisation, dbicp_ros.sim.sensors.NoiseRanges)")
    sources.add_argument("--sim-randomise-layout", action="store_true",
                         help="draw each simulated sequence's beam layout from its spinning sensor's: "
                              "vertical field of view stretched and shifted, every second beam "
                              "dropped or not, another column count (dbicp_ros.sim.sensors.LayoutRanges)")
    sources.add_argument("--sim-no-distortion", action="store_true",
                         help="simulate sweeps without motion distortion")
    guesses = parser.add_argument_group("initial guesses")
    guesses.add_argument("--preset", choices=sorted(PRESETS), default=None,
                         help="named recipe: realtime = the shipped realtime model's (mixture "
                              "strategy, paper fraction 0.3, --guesses 4, the node's ICP settings "
                              "with normals from 10 neighbours, the paper's); v2 = the same with "
                              "10%% heavy-tailed wide guesses and paper fraction 0.25; explicit "
                              "options override it")
    guesses.add_argument("--strategy", choices=("paper", "constant-velocity", "mixture", "wide"),
                         default=None,
                         help="initial-guess strategy (constant-velocity is the node's prior; "
                              "None: the preset's, else constant-velocity)")
    guesses.add_argument("--paper-fraction", type=float, default=None,
                         help="mixture: probability that a guess comes from the paper strategy "
                              f"(None: the preset's, else {DEFAULT_PAPER_FRACTION})")
    guesses.add_argument("--strategy-params", default=None, metavar="JSON",
                         help='strategy parameters as JSON, e.g. \'{"a": 0.25, "b": 0.2}\' for paper, '
                              '\'{"accel_std": [1, 0.5, 0.5]}\' for constant-velocity, or '
                              '\'{"paper": {...}, "constant_velocity": {...}}\' for mixture')
    guesses.add_argument("--guesses", "-k", type=int, default=None,
                         help="initial guesses per pair (K; None: the preset's, else 2)")
    build = parser.add_argument_group("build")
    build.add_argument("--config", default=None, metavar="YAML",
                       help="ICP configuration (ICPConfig YAML, e.g. config/covariance_node.yaml; "
                            "None: the preset's, else ICPConfig())")
    build.add_argument("--pair-stride", type=int, default=1, metavar="S",
                       help="register scan i+S to scan i instead of i+1 (a slower key-frame rate from a "
                            "sensor-rate recording, as nuScenes' 2 Hz key frames of a 20 Hz LiDAR: S = 10)")
    build.add_argument("--resample", choices=("guess", "pair"), default="guess",
                       help="re-sample the clouds for every guess, or once per pair")
    build.add_argument("--seed", type=int, default=0, help="base seed of the data set")
    build.add_argument("--deskew", choices=(MODE_OFF, *DESKEWING_MODES), default=MODE_OFF,
                       help="deskew every scan before sampling (the node's deskew.mode), under the "
                            "ground-truth motion of the two scans before it")
    build.add_argument("--deskew-time-field", default="time", metavar="FIELD",
                       help="per-point time field for --deskew field (the simulator's: time)")
    build.add_argument("--deskew-time-unit", choices=tuple(TIME_UNITS), default="s",
                       help="unit of --deskew-time-field")
    build.add_argument("--deskew-time-reference", choices=TIME_REFERENCES, default="stamp",
                       help="--deskew-time-field counts from the header stamp or is absolute")
    build.add_argument("--shard-size", type=int, default=256,
                       help="registrations per shard (rounded down to a multiple of --guesses)")
    build.add_argument("--workers", "-j", type=int, default=1, help="parallel worker processes")
    build.add_argument("--shard", default="0/1", metavar="I/N",
                       help="build only the shards with index %% N == I (cluster jobs); writes "
                            "manifest-I-of-N.json")
    build.add_argument("--overwrite", action="store_true",
                       help="start afresh if the folder holds a data set with other settings")
    build.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--merge-manifests", nargs="*", default=None, metavar="PART",
                        help="merge manifest-I-of-N.json parts (default: all in --output) into "
                             "manifest.json, checking every shard's checksum, and exit")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dbicp_ros.dataset import build_dataset, merge_dataset
    from dbicp_ros.dataset.manifest import parse_job

    if args.merge_manifests is not None:
        merged = merge_dataset(args.output, args.merge_manifests or None)
        print(json.dumps(_summary(merged, Path(args.output) / "manifest.json"), indent=2))
        return EXIT_OK
    settings = settings_from_args(args)
    report = build_dataset(args.output, settings, workers=args.workers, job=parse_job(args.shard),
                           progress=not args.no_progress, overwrite=args.overwrite)
    summary = _summary(report.manifest, report.manifest_path)
    summary.update(built_now=len(report.built), reused=len(report.reused))
    print(json.dumps(summary, indent=2))
    return EXIT_OK


def settings_from_args(args: argparse.Namespace):
    """BuildSettings from the parsed command line (explicit options over the --preset's
    values over the defaults); ConfigError for inconsistent options."""
    from dbicp_ros.dataset import BuildSettings, SequenceSource, SimulatedSource, make_strategy
    from dbicp_ros.registration import ICPConfig

    preset = get_preset(args.preset)
    guesses = preset.guesses if args.guesses is None else args.guesses
    if guesses < 1:
        raise ConfigError(f"--guesses must be >= 1, got {guesses}")
    if args.shard_size < guesses:
        raise ConfigError(f"--shard-size ({args.shard_size}) must be at least --guesses ({guesses})")
    if args.environment and len(args.environment) != len(args.source):
        raise ConfigError(f"{len(args.environment)} --environment labels for {len(args.source)} --source paths")
    if args.sim_sequences < 1:
        raise ConfigError(f"--sim-sequences must be >= 1, got {args.sim_sequences}")
    options = dict(_parse_option(text) for text in args.source_option)
    sources = [SequenceSource(path, options=options,
                              environment=args.environment[n] if args.environment else "",
                              censi_noise_std=args.censi_noise_std)
               for n, path in enumerate(args.source)]
    from dbicp_ros.sim.platforms import get_platform
    from dbicp_ros.sim.worlds import MOVING_OBJECT_WORLDS, VEGETATION_WORLDS

    for option, value in (("--sim-moving-objects", args.sim_moving_objects), ("--sim-vegetation", args.sim_vegetation)):
        if value < 0:
            raise ConfigError(f"{option} must be >= 0, got {value}")

    for world in args.sim_world:
        for sensor in args.sim_sensor:
            for platform in args.sim_platform:
                spec = get_platform(platform)
                speed_range = (None if args.sim_max_speed is None else
                               (min(spec.speed_range[0], args.sim_max_speed), args.sim_max_speed))
                for rate in args.sim_rate:
                    for r in range(args.sim_sequences):
                        sources.append(SimulatedSource(
                            world=world, sensor=sensor, num_scans=args.sim_scans, seed=args.sim_seed + r,
                            speed_range=speed_range, motion_distortion=not args.sim_no_distortion,
                            platform=platform,
                            moving_objects=args.sim_moving_objects if world in MOVING_OBJECT_WORLDS else 0,
                            vegetation=args.sim_vegetation if world in VEGETATION_WORLDS else 0,
                            rate_hz=rate, randomise_noise=args.sim_randomise_noise,
                            randomise_layout=args.sim_randomise_layout,
                            rotation_scale=args.sim_rotation_scale))
    if not sources:
        raise ConfigError("no sources: give --source PATH and/or --sim-world KIND")
    strategy_name = args.strategy or preset.strategy
    params = dict(preset.strategy_params) if strategy_name == preset.strategy else {}
    if args.strategy_params:
        try:
            given = json.loads(args.strategy_params)
        except json.JSONDecodeError as error:
            raise ConfigError(f"--strategy-params is not JSON: {error}") from None
        if not isinstance(given, dict):
            raise ConfigError("--strategy-params must be a JSON object")
        params.update(given)
    if strategy_name == "mixture":
        if args.paper_fraction is not None:
            params["paper_fraction"] = args.paper_fraction
        params.setdefault("paper_fraction", DEFAULT_PAPER_FRACTION)
    strategy = make_strategy(strategy_name, **params)
    if args.config:
        config = ICPConfig.from_yaml(args.config)
    else:
        config = ICPConfig.from_dict(preset.icp_config) if preset.icp_config else ICPConfig()
    return BuildSettings(icp_config=config, strategy=strategy, sources=tuple(sources),
                         guesses=guesses, pairs_per_shard=args.shard_size // guesses,
                         resample=args.resample, seed=args.seed, pair_stride=args.pair_stride,
                         deskew=DeskewSettings(mode=args.deskew, time_field=args.deskew_time_field,
                                               time_unit=args.deskew_time_unit,
                                               time_reference=args.deskew_time_reference))


def _parse_option(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise ConfigError(f"--source-option expects KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _summary(manifest: dict, path: Path) -> dict:
    shards = manifest["shards"]
    return {
        "manifest": str(path),
        "shards_built": len(shards),
        "shards_planned": manifest["plan"]["num_shards"],
        "job": f"{manifest['job']['index']}/{manifest['job']['count']}",
        "registrations": int(sum(entry["num_registrations"] for entry in shards)),
        "skipped": int(sum(len(entry.get("skipped", [])) for entry in shards)),
        "sources": len(manifest["settings"]["sources"]),
        "strategy": manifest["settings"]["strategy"]["name"],
    }

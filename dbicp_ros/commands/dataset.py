"""`dbicp dataset`: build the ICP-error data set (see dbicp_ros.dataset.builder).

Examples:

    # every simulated environment, the node's strategy mixed with the paper's
    dbicp dataset --output data/train --sim-world street corridor plain forest \\
        --sim-sensor hdl64 --sim-scans 100 --sim-sequences 2 --sim-seed 3 \\
        --strategy mixture --paper-fraction 0.3 --guesses 4 --workers 2

    # a recorded sequence (any layout dbicp_ros.readers reads)
    dbicp dataset --output data/kitti00 --source /data/kitti/sequences/00 --environment kitti

    # split over 4 cluster jobs, then merge
    dbicp dataset ... --shard 2/4
    dbicp dataset --output data/train --merge-manifests
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "dataset", help="build the ICP-error data set (registrations, errors, covariances)",
        description="Register consecutive scans from drawn initial guesses and store the "
                    "filtered pairs, T_hat, T_gt, T_init, xi, ICP diagnostics and analytic "
                    "covariances in shards with a manifest. Deterministic for a seed, resumable.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--output", "-o", required=True, help="data set folder")
    sources = parser.add_argument_group("sources")
    sources.add_argument("--source", action="append", default=[], metavar="PATH",
                         help="a recorded sequence with ground truth (KITTI folder, PCD folder, "
                              "rosbag2 / ROS 1 bag); repeatable")
    sources.add_argument("--source-option", action="append", default=[], metavar="KEY=VALUE",
                         help="open_sequence option for every --source (e.g. cloud_topic=/points, "
                              "gt_topic=/odom, gt_file=poses.txt); value parsed as JSON if it can be")
    sources.add_argument("--environment", action="append", default=[], metavar="LABEL",
                         help="environment label of each --source, in order (default: its name)")
    sources.add_argument("--censi-noise-std", type=float, default=None, metavar="M",
                         help="sensor noise std (m) for the Censi covariance of recorded sources "
                              "(default: the ICP configuration's sensor_noise_std; simulated "
                              "sources use their sensor's range noise)")
    sources.add_argument("--sim-world", nargs="+", default=[], metavar="KIND",
                         help="simulated worlds generated on the fly (corridor, plain, street, forest)")
    sources.add_argument("--sim-sensor", nargs="+", default=["hdl64"], metavar="NAME",
                         help="simulated sensors (hdl64, hdl32, vlp16, os1_64); every world with every sensor")
    sources.add_argument("--sim-scans", type=int, default=100, help="scans per simulated sequence")
    sources.add_argument("--sim-seed", type=int, default=0,
                         help="seed of the first simulated sequence of each world and sensor")
    sources.add_argument("--sim-sequences", type=int, default=1, metavar="R",
                         help="sequences per world and sensor, seeds sim-seed .. sim-seed+R-1")
    sources.add_argument("--sim-max-speed", type=float, default=15.0, metavar="M_S",
                         help="top target speed of the simulated vehicle, m/s")
    sources.add_argument("--sim-no-distortion", action="store_true",
                         help="simulate sweeps without motion distortion")
    guesses = parser.add_argument_group("initial guesses")
    guesses.add_argument("--strategy", choices=("paper", "constant-velocity", "mixture"),
                         default="constant-velocity",
                         help="initial-guess strategy (constant-velocity is the node's prior)")
    guesses.add_argument("--paper-fraction", type=float, default=0.5,
                         help="mixture: probability that a guess comes from the paper strategy")
    guesses.add_argument("--strategy-params", default=None, metavar="JSON",
                         help='strategy parameters as JSON, e.g. \'{"a": 0.25, "b": 0.2}\' for paper, '
                              '\'{"accel_std": [1, 0.5, 0.5]}\' for constant-velocity, or '
                              '\'{"paper": {...}, "constant_velocity": {...}}\' for mixture')
    guesses.add_argument("--guesses", "-k", type=int, default=2, help="initial guesses per pair (K)")
    build = parser.add_argument_group("build")
    build.add_argument("--config", default=None, metavar="YAML",
                       help="ICP configuration (ICPConfig YAML; default: ICPConfig())")
    build.add_argument("--resample", choices=("guess", "pair"), default="guess",
                       help="re-sample the clouds for every guess, or once per pair")
    build.add_argument("--seed", type=int, default=0, help="base seed of the data set")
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
    try:
        return _run(args)
    except (ValueError, FileNotFoundError) as error:
        print(f"dbicp dataset: error: {error}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    from dbicp_ros.dataset import build_dataset, merge_dataset
    from dbicp_ros.dataset.manifest import parse_job

    if args.merge_manifests is not None:
        merged = merge_dataset(args.output, args.merge_manifests or None)
        print(json.dumps(_summary(merged, Path(args.output) / "manifest.json"), indent=2))
        return 0
    settings = settings_from_args(args)
    report = build_dataset(args.output, settings, workers=args.workers, job=parse_job(args.shard),
                           progress=not args.no_progress, overwrite=args.overwrite)
    summary = _summary(report.manifest, report.manifest_path)
    summary.update(built_now=len(report.built), reused=len(report.reused))
    print(json.dumps(summary, indent=2))
    return 0


def settings_from_args(args: argparse.Namespace):
    """BuildSettings from the parsed command line; ValueError for inconsistent options."""
    from dbicp_ros.dataset import BuildSettings, SequenceSource, SimulatedSource, make_strategy
    from dbicp_ros.registration import ICPConfig

    if args.guesses < 1:
        raise ValueError(f"--guesses must be >= 1, got {args.guesses}")
    if args.shard_size < args.guesses:
        raise ValueError(f"--shard-size ({args.shard_size}) must be at least --guesses ({args.guesses})")
    if args.environment and len(args.environment) != len(args.source):
        raise ValueError(f"{len(args.environment)} --environment labels for {len(args.source)} --source paths")
    if args.sim_sequences < 1:
        raise ValueError(f"--sim-sequences must be >= 1, got {args.sim_sequences}")
    options = dict(_parse_option(text) for text in args.source_option)
    sources = [SequenceSource(path, options=options,
                              environment=args.environment[n] if args.environment else "",
                              censi_noise_std=args.censi_noise_std)
               for n, path in enumerate(args.source)]
    for world in args.sim_world:
        for sensor in args.sim_sensor:
            for r in range(args.sim_sequences):
                sources.append(SimulatedSource(world=world, sensor=sensor, num_scans=args.sim_scans,
                                               seed=args.sim_seed + r,
                                               speed_range=(0.0, args.sim_max_speed),
                                               motion_distortion=not args.sim_no_distortion))
    if not sources:
        raise ValueError("no sources: give --source PATH and/or --sim-world KIND")
    params = json.loads(args.strategy_params) if args.strategy_params else {}
    if not isinstance(params, dict):
        raise ValueError("--strategy-params must be a JSON object")
    if args.strategy == "mixture":
        params.setdefault("paper_fraction", args.paper_fraction)
    strategy = make_strategy(args.strategy, **params)
    config = ICPConfig.from_yaml(args.config) if args.config else ICPConfig()
    return BuildSettings(icp_config=config, strategy=strategy, sources=tuple(sources),
                         guesses=args.guesses, pairs_per_shard=args.shard_size // args.guesses,
                         resample=args.resample, seed=args.seed)


def _parse_option(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise ValueError(f"--source-option expects KEY=VALUE, got {text!r}")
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

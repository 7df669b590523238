"""`dbicp replay`: replay recordings through the node's own pipeline and report how well
every covariance method describes the real errors against their ground truth; without
ground truth, the odometry alone (estimate.tum, odometry.mcap) (dbicp_ros/replay; docs/replay.md).

    dbicp replay run.mcap --out replay_out
    dbicp replay kitti/sequences/07 --gt-file poses/07.txt --out out07 --methods model,hessian
    dbicp replay a.mcap b.mcap c.mcap --out fleet --workers 2 --shard 0/2

The arguments and inputs are checked before the model loads. Exit codes
(commands/exit_codes.py): 0 done, 1 unusable input, 2 bad arguments, configuration or
model, 130 Ctrl-C and 143 SIGTERM (the report of the scans replayed so far is written).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from dbicp_ros.commands.common import HelpFormatter
from dbicp_ros.commands.exit_codes import EXIT_OK, interrupted_code
from dbicp_ros.settings import CovarianceSettings

NODE_DEFAULTS = CovarianceSettings()


def add_source_arguments(parser: argparse.ArgumentParser) -> None:
    """The options that choose and read the recording (shared with `dbicp calibrate`)."""
    source = parser.add_argument_group("input")
    source.add_argument("--points-topic", default=None, metavar="TOPIC",
                        help="PointCloud2 topic of a bag (default: the only one)")
    source.add_argument("--gt-topic", default=None, metavar="TOPIC",
                        help="ground-truth topic of a bag: Odometry, PoseStamped or PoseWithCovarianceStamped "
                             "(default: the only such topic)")
    source.add_argument("--gt-file", type=Path, default=None, metavar="FILE",
                        help="ground-truth pose file, TUM (interpolated to the scan stamps) or KITTI (one per scan)")
    source.add_argument("--gt-format", choices=("tum", "kitti"), default=None,
                        help="format of --gt-file (default: detected from the number of values per line)")
    source.add_argument("--sequence", default=None, help="KITTI root with sequences/: which sequence")
    source.add_argument("--drop-uncovered", action="store_true",
                        help="drop scans outside the ground-truth time range instead of failing")
    config = parser.add_argument_group("pipeline (the node's settings)")
    config.add_argument("--params", type=Path, action="append", default=None, metavar="YAML",
                        help="the node's parameter file (covariance_node: ros__parameters: ...; same names: "
                             "icp.*, base_to_sensor.*, covariance_source, mc_samples, model_path, ...; "
                             "default: the node's defaults); given again, later files win, as the node's "
                             "repeated --params-file (a preset after your robot's file)")
    config.add_argument("--model", default=None, metavar="PT",
                        help="model file (sets model_path; relative names resolve as the node's; default: the "
                             f"--params file's model_path, else {NODE_DEFAULTS.model_path}); a model named here "
                             "that is missing or unusable stops the command (exit 2)")
    config.add_argument("--mc-samples", type=int, default=None, metavar="N",
                        help="MC-dropout passes per pair (sets mc_samples; default: the --params file's, else "
                             f"{NODE_DEFAULTS.mc_samples})")
    config.add_argument("--model-runtime", choices=("auto", "aot", "compiled", "file"), default=None,
                        help="what runs the model (sets model_runtime; aot: the artefact `dbicp compile-model` "
                             f"built; default: the --params file's, else {NODE_DEFAULTS.model_runtime})")
    config.add_argument("--strict", action="store_true", default=None,
                        help="stop (exit 2) on a name that is not a parameter and on a parameter file without "
                             "the node's section, as strict_parameters: true does (default: the --params "
                             "file's strict_parameters, else a warning)")
    config.add_argument("--start", type=int, default=0, metavar="I", help="first scan index")
    config.add_argument("--end", type=int, default=None, metavar="J",
                        help="scan index to stop before (exclusive; default: after the last scan)")
    config.add_argument("--stride", type=int, default=1, metavar="S", help="replay every S-th scan")
    config.add_argument("--init", choices=("constant-velocity", "paper"), default="constant-velocity",
                        help="constant-velocity: exactly what the node does; paper: --inits guesses per pair "
                             "around the ground truth (the paper's protocol, no trajectory)")
    config.add_argument("--inits", type=int, default=4, metavar="K", help="guesses per pair with --init paper")
    config.add_argument("--seed", type=int, default=0, help="seed of the --init paper guesses")
    config.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    config.add_argument("--failure-threshold", type=failure_threshold, default="0.3,3", metavar="M,DEG",
                        help="a pair whose error exceeds M metres or DEG degrees failed (metrics.json's failures)")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "replay", help="replay recordings through the node's pipeline and score the covariances",
        description="Run LidarOdometry (the node's code: constant-velocity prior, extrinsic, compounding) "
                    "over recordings; with ground truth, evaluate every covariance method on the same "
                    "registrations; write metrics.json, per_pair.csv, TUM trajectories, odometry.mcap, "
                    "plots and report.md under --out. Without ground truth: the trajectory (estimate.tum), "
                    "odometry.mcap and a report without the error sections.",
        formatter_class=HelpFormatter)
    parser.add_argument("inputs", nargs="+", type=Path, metavar="INPUT",
                        help="rosbag2 folder, .mcap / .db3 / ROS 1 .bag, KITTI sequence folder, PCD folder")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="report folder")
    parser.add_argument("--methods", default=None,
                        help="comma-separated covariance methods (default: model, model-aleatoric, hessian, "
                             "censi, constant; the model ones only when the model file is there)")
    parser.add_argument("--workers", type=int, default=1, help="inputs replayed in parallel (several inputs)")
    parser.add_argument("--shard", default=None, metavar="i/n", help="replay only shard i of n of the inputs")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    add_source_arguments(parser)
    parser.set_defaults(func=run)


def options_from_args(args: argparse.Namespace, methods: tuple[str, ...] | None = None,
                      require_ground_truth: bool = False):
    """ReplayOptions of the parsed source and pipeline arguments (the methods resolved
    later, `resolve_methods`, unless given)."""
    from dbicp_ros.pipeline import METHODS
    from dbicp_ros.replay.run import ReplayOptions, SourceOptions

    overrides = {}
    if args.model is not None:
        overrides["model_path"] = model_argument(args.model)
    if args.mc_samples is not None:
        overrides["mc_samples"] = args.mc_samples
    if getattr(args, "model_runtime", None) is not None:
        overrides["model_runtime"] = args.model_runtime
    source = SourceOptions(points_topic=args.points_topic, gt_topic=args.gt_topic, gt_file=args.gt_file,
                           gt_format=args.gt_format, sequence=args.sequence, drop_uncovered=args.drop_uncovered)
    return ReplayOptions(source=source, params_files=tuple(args.params or ()), overrides=overrides,
                         methods=methods or METHODS, start=args.start, end=args.end,
                         stride=args.stride, init=args.init, inits=args.inits, seed=args.seed,
                         progress=not args.no_progress, plots=not getattr(args, "no_plots", False),
                         strict=args.strict, model_named=True if args.model is not None else None,
                         require_ground_truth=require_ground_truth,
                         failure_threshold=args.failure_threshold)


def failure_threshold(text: str) -> tuple[float, float]:
    """`M,DEG` as (metres, degrees), both finite and > 0; argparse reports anything else."""
    try:
        metres, degrees = (float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected M,DEG (e.g. 0.3,3), got {text!r}") from None
    if not (math.isfinite(metres) and math.isfinite(degrees) and metres > 0 and degrees > 0):
        raise argparse.ArgumentTypeError(f"both bounds must be finite and > 0, got {text!r}")
    return metres, degrees


def model_argument(model: str) -> str:
    """--model as the replay passes it on as model_path: a path that exists from the
    working directory made absolute (models/NAME.pt in the source tree), anything else as
    given (resolved as the node resolves model_path: the package's models folder)."""
    return str(Path(model).resolve()) if Path(model).exists() else model


def resolve_methods(args: argparse.Namespace, settings) -> tuple[str, ...]:
    """--methods, or every method (the model ones only when the model file is there).
    ConfigError for an unknown method and for a --model that names no file: checked here,
    before anything loads."""
    from dbicp_ros.errors import ConfigError
    from dbicp_ros.model_paths import existing_model_file, resolve_model_path
    from dbicp_ros.pipeline import METHODS, MODEL_METHODS

    if args.model is not None:
        try:
            existing_model_file(settings.model_path)
        except ConfigError as error:
            raise ConfigError(f"--model {args.model}: {str(error).split(': ', 1)[-1]}") from None
    if getattr(args, "methods", None):
        methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
        unknown = sorted(set(methods) - set(METHODS))
        if unknown:
            raise ConfigError(f"--methods: unknown method(s) {unknown}; choose from {', '.join(METHODS)}")
        return methods
    path = resolve_model_path(settings.model_path)
    if path is not None and path.is_file():
        return METHODS
    return tuple(m for m in METHODS if m not in MODEL_METHODS)


def warner(prog: str):
    """A function printing `prog: warning: MESSAGE` on stderr."""
    def warn(message: str) -> None:
        print(f"{prog}: warning: {' '.join(message.split())}", file=sys.stderr)
    return warn


def announce_covariance(prog: str, settings):
    """What run_replay calls once the estimators are built: the auto fallback as a warning,
    and a model without a calibration for the deskewed sweeps of `settings.deskew` as a note
    (pipeline.calibration_note)."""
    from dbicp_ros.pipeline import calibration_note

    def announce(estimators) -> None:
        if estimators.odometry_fallback:
            warner(prog)(f"odometry covariance {estimators.odometry_source}: {estimators.odometry_source_reason}")
        note = None if estimators.model_info is None else calibration_note(estimators.model_info, settings.deskew)
        if note is not None:
            print(f"{prog}: note: {note}", file=sys.stderr)
    return announce


def run(args: argparse.Namespace) -> int:
    """The command; errors become exit codes in dbicp_ros.commands.exit_codes.run_command (ConfigError 2,
    InputError 1, Ctrl-C 130, SIGTERM 143)."""
    import dataclasses

    from dbicp_ros.evaluation.replay_report import summary_text
    from dbicp_ros.replay.fleet import parse_shard, replay_fleet, shard_inputs
    from dbicp_ros.replay.run import check_input, replay_settings, run_replay, write_replay_outputs

    options = options_from_args(args)
    inputs = shard_inputs(args.inputs, parse_shard(args.shard))
    if not inputs:
        print(f"dbicp replay: shard {args.shard} holds none of the {len(args.inputs)} inputs", file=sys.stderr)
        return EXIT_OK
    for path in inputs:
        check_input(path, options)
    settings = replay_settings(options, on_warning=warner("dbicp replay"))
    options = dataclasses.replace(options, methods=resolve_methods(args, settings))
    if len(inputs) > 1:
        document = replay_fleet(inputs, args.out, options, workers=args.workers)
        print(summary_text(document))
        print(f"\npooled metrics: {args.out / 'metrics.json'}; per input: "
              + ", ".join(str(args.out / row["folder"]) for row in document["inputs"]))
        return interrupted_code() if any(row["interrupted"] for row in document["inputs"]) else EXIT_OK
    run = run_replay(inputs[0], options, settings=settings, announce=announce_covariance("dbicp replay", settings))
    if run.interrupted and not run.records:
        print("dbicp replay: interrupted before the first pair; nothing written", file=sys.stderr)
        return interrupted_code()
    written, document = write_replay_outputs(run, args.out)
    print(summary_text(document))
    print(f"\nreport: {written['report.md']}")
    images = [str(p) for name, p in written.items() if name.endswith(".png")]
    if images:
        print("plots: " + ", ".join(images))
    trajectory = f"trajectory: {written['estimate.tum']}; " if "estimate.tum" in written else ""
    print(f"{trajectory}metrics: {written['metrics.json']}; {run.scans} scans in {run.run_time_s:.1f} s "
          f"({run.scans / max(run.run_time_s, 1e-9):.2f} scans/s)")
    if run.interrupted:
        print("dbicp replay: interrupted; the report covers the scans replayed so far", file=sys.stderr)
        return interrupted_code()
    return EXIT_OK

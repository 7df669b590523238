"""`dbicp calibrate`: from "my covariance is over-confident on my robot" to a fixed model in
one command: replay each INPUT through the node's pipeline with a model, fit the translation
and rotation standard-deviation factors on their pairs together and write the calibrated copy
(dbicp_ros/replay/calibrate.py; docs/replay.md).

    dbicp calibrate my_robot.mcap --out my_models/realtime_mine.pt --end 200
    dbicp calibrate monday.mcap tuesday.mcap --out my_models/mine.pt --params my_robot.yaml
    covariance_node --ros-args -p model_path:=$PWD/my_models/realtime_mine.pt

Exit codes as `dbicp replay` (0, 1 input, 2 arguments / model, 130 Ctrl-C and 143 SIGTERM:
nothing written).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dbicp_ros.commands.common import HelpFormatter
from dbicp_ros.commands.exit_codes import EXIT_OK, interrupted_code
from dbicp_ros.errors import ConfigError
from dbicp_ros.commands.replay import add_source_arguments, options_from_args, resolve_methods, warner


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "calibrate", help="fit a model's covariance calibration on recordings, write the calibrated copy",
        description="Replay each INPUT with the model (the node's pipeline, the same settings and scan range "
                    "for every INPUT), fit one standard-deviation factor for translation and one for rotation "
                    "by maximum likelihood on all their pairs together, and write NEW.pt, NEW.json and "
                    "manifest.json beside it (loadable by covariance_node -p model_path:=NEW.pt).",
        formatter_class=HelpFormatter)
    parser.add_argument("inputs", type=Path, nargs="+", metavar="INPUT",
                        help="rosbag2 folder, .mcap / .db3 / ROS 1 .bag, KITTI sequence folder, PCD folder; "
                             "several are replayed one after the other and fitted together")
    parser.add_argument("--out", type=Path, required=True, metavar="NEW.pt", help="calibrated model to write")
    parser.add_argument("--max-error-m", type=float, default=None, metavar="M",
                        help="leave pairs with a translation error above M metres out of the fit (failed "
                             "registrations, not noise; listed in NEW.json); default: every pair")
    add_source_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """The command; errors become exit codes in dbicp_ros.commands.exit_codes.run_command (ConfigError 2,
    InputError 1, Ctrl-C 130)."""
    from dbicp_ros.replay.calibrate import calibrate_from_replays
    from dbicp_ros.replay.run import check_input, replay_settings, run_replay

    if len(args.inputs) > 1 and args.gt_file is not None:
        raise ConfigError(f"--gt-file {args.gt_file} is the ground truth of one recording; calibrate on "
                          f"{len(args.inputs)} needs recordings that carry their own (bags, KITTI folders with poses)")
    options = options_from_args(args, methods=("model",), require_ground_truth=True)
    for path in args.inputs:
        check_input(path, options)
    settings = replay_settings(options, on_warning=warner("dbicp calibrate"))
    resolve_methods(args, settings)  # a --model that names no file: exit 2 before anything loads
    runs = []
    for path in args.inputs:
        run = run_replay(path, options, settings=settings)
        if run.interrupted:
            print("dbicp calibrate: interrupted; nothing written", file=sys.stderr)
            return interrupted_code()
        runs.append(run)
    summary = calibrate_from_replays(runs, args.out, args.max_error_m)
    print(json.dumps(summary, indent=2))
    print(f"\ncalibrated model: {summary['model']} (manifest {summary['manifest']}); use it with\n"
          f"  covariance_node --ros-args -p model_path:={Path(summary['model']).resolve()}\n"
          f"  dbicp replay INPUT --model {summary['model']} --out DIR")
    return EXIT_OK

"""`dbicp fuse`: fuse a replay's odometry with simulated position fixes in a GTSAM pose
graph, once per covariance method, and report how far the fused estimate is from the
ground truth and whether its marginal covariances can be trusted (dbicp_ros/fusion;
docs/fusion.md).

    dbicp replay run.mcap --out replay_out
    dbicp fuse replay_out --out fusion_out
    dbicp fuse replay_out --out fusion_out --outage 20s,60s --fix-std 1.0 --seed 3

Exit codes (dbicp_ros/commands/exit_codes.py): 0 done, 1 --out cannot be written, 2 bad
arguments or an unusable replay folder (no pairs.npz, no ground truth, a method without
covariances).
"""
from __future__ import annotations

import argparse

from dbicp_ros.commands.common import HelpFormatter
from dbicp_ros.commands.exit_codes import EXIT_OK
from dbicp_ros.fusion.fixes import DEFAULT_OUTAGE
from dbicp_ros.fusion.inputs import KISS_ICP_VARIANCE


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "fuse", help="fuse a replay's odometry with simulated position fixes (GTSAM) per covariance method",
        description="Build a GTSAM pose graph per covariance method of a `dbicp replay` folder: a "
                    "BetweenFactorPose3 per published pair with that method's covariance, GPSFactors of "
                    "position fixes simulated from the ground truth (the same fixes for every method) with "
                    "outages, the first pose anchored at its ground truth; solve it in batch "
                    "(Levenberg-Marquardt, Marginals) and with iSAM2; write fusion.json, fixes.csv, "
                    "report.md and fusion.png under --out.",
        formatter_class=HelpFormatter)
    parser.add_argument("replay", metavar="REPLAY_DIR", help="output folder of `dbicp replay` (its pairs.npz)")
    parser.add_argument("--out", required=True, metavar="DIR", help="report folder")
    parser.add_argument("--methods", default=None,
                        help="comma-separated covariance methods (default: every method of the replay, then "
                             "fixed)")
    fixes = parser.add_argument_group("position fixes")
    fixes.add_argument("--fix-std", type=float, default=0.5, metavar="M",
                       help="standard deviation of each fix coordinate, metres")
    fixes.add_argument("--fix-rate", type=float, default=1.0, metavar="HZ", help="fixes per second")
    fixes.add_argument("--seed", type=int, default=0, help="seed of the fixes' noise")
    fixes.add_argument("--outage", action="append", default=None, metavar="START,END",
                       help="a stretch without fixes: fractions of the recording (0.25,0.75) or seconds from "
                            f"its first stamp (20s,45s); repeat for several; none for no outage "
                            f"(default: {DEFAULT_OUTAGE})")
    parser.add_argument("--fixed-variance", default=f"{KISS_ICP_VARIANCE[0]},{KISS_ICP_VARIANCE[1]}",
                        metavar="POS,ROT",
                        help="the fixed method's per-pair variances, m^2 and rad^2 (KISS-ICP's ROS node "
                             "publishes 0.1,0.1)")
    parser.add_argument("--anchor-std", type=float, default=1e-4, metavar="S",
                        help="standard deviation of the prior on the first pose (m and rad)")
    parser.add_argument("--no-plots", action="store_true", help="skip fusion.png")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def options_from_args(args: argparse.Namespace):
    """FuseOptions of the parsed arguments (ConfigError for bad values)."""
    from dbicp_ros.errors import ConfigError
    from dbicp_ros.fusion.fixes import FixOptions, parse_outage
    from dbicp_ros.fusion.graph import GraphSettings
    from dbicp_ros.fusion.run import FuseOptions

    methods = None
    if args.methods is not None:
        methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    outages = tuple(o for o in (parse_outage(t) for t in (args.outage or [DEFAULT_OUTAGE])) if o is not None)
    try:
        variance = tuple(float(v) for v in args.fixed_variance.split(","))
    except ValueError:
        variance = ()
    if len(variance) != 2:
        raise ConfigError(f"--fixed-variance {args.fixed_variance!r}: expected POS,ROT (m^2, rad^2)")
    if not (args.anchor_std > 0.0 and args.anchor_std < float("inf")):
        raise ConfigError(f"--anchor-std must be a positive number, got {args.anchor_std}")
    return FuseOptions(methods=methods,
                       fixes=FixOptions(std_m=args.fix_std, rate_hz=args.fix_rate, seed=args.seed, outages=outages),
                       fixed_variance=variance,
                       graph=GraphSettings(anchor_std_m=args.anchor_std, anchor_std_rad=args.anchor_std),
                       plots=not args.no_plots, progress=not args.no_progress)


def run(args: argparse.Namespace) -> int:
    """The command; errors become exit codes in dbicp_ros.cli.run_command."""
    from dbicp_ros.fusion.inputs import fixed_covariance
    from dbicp_ros.fusion.report import results_table
    from dbicp_ros.fusion.run import run_fusion, write_fusion_outputs

    options = options_from_args(args)
    fixed_covariance(*options.fixed_variance)  # checked before any work
    result = run_fusion(args.replay, options)
    written, document = write_fusion_outputs(result, args.out)
    print(results_table(document))
    print(f"\nreport: {written['report.md']}; fusion: {written['fusion.json']}; "
          f"{result.input.nodes} poses, {len(result.methods)} methods in {result.run_time_s:.1f} s")
    return EXIT_OK

"""`dbicp fit-outcome REPLAY_DIR [REPLAY_DIR ...]`: fit the failure model of the published
covariance (`outcome.bias`, `outcome.weights`, and the failure covariance's
`outcome.prior_spread_factor` from the failed pairs) on replays of simulated drives, and print
the parameters as node parameter YAML with the fit's quality (JSON on stderr).

    dbicp replay sim/handheld/kitti --out replays/handheld --no-plots
    dbicp fit-outcome replays/* > outcome.yaml

Exit codes: 0 fitted; 1 folders that are not replays with ground truth, or pairs without
both failed and good registrations; 2 bad arguments.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dbicp_ros.commands.exit_codes import EXIT_OK
from dbicp_ros.commands.replay import failure_threshold


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "fit-outcome", help="fit the failure model of the published covariance on simulated replays",
        description="Read the pairs of `dbicp replay` folders (ICP statistics against the recent pairs, and "
                    "whether each failed against the ground truth), fit the logistic failure model by "
                    "maximum likelihood and print the outcome.* node parameters.")
    parser.add_argument("replays", nargs="+", type=Path, metavar="REPLAY_DIR", help="dbicp replay output folders")
    parser.add_argument("--failure-threshold", type=failure_threshold, default="0.3,3", metavar="M,DEG",
                        help="a pair whose error exceeds M metres or DEG degrees failed (default 0.3,3)")
    parser.add_argument("--l2", type=float, default=1e-2, help="L2 penalty on the weights (default 0.01)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dbicp_ros.replay.outcome_fit import fit_outcome

    fit = fit_outcome(args.replays, args.failure_threshold, args.l2)
    weights = ", ".join(f"{w:g}" for w in fit["parameters"]["outcome.weights"])
    print("# dbicp fit-outcome: the failure model fitted on " + ", ".join(str(p) for p in args.replays))
    print(f"# {fit['failed']} of {fit['pairs']} pairs failed; AUROC {fit['auroc']}")
    print("/**:\n  ros__parameters:\n    outcome:")
    print(f"      bias: {fit['parameters']['outcome.bias']:g}\n      weights: [{weights}]")
    factors = fit["parameters"].get("outcome.prior_spread_factor")
    if factors is not None:
        print(f"      prior_spread_factor: [{factors[0]:g}, {factors[1]:g}]  # [translation, rotation], "
              f"fitted on {fit['failure_spread_fit']['pairs']} failed pairs")
    print(json.dumps(fit, indent=2), file=sys.stderr)
    return EXIT_OK

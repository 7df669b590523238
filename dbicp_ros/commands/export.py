"""`dbicp export`: a training checkpoint to a TorchScript model with its metadata and its
sha256 in the models manifest (dbicp_ros.training.export exports; this parses and prints).

    dbicp export --checkpoint runs/realtime/best.pt --out models/realtime.pt \\
        --calibrate-on data/val    # realtime.pt, realtime.json, manifest.json updated

--calibrate-on DIR fits the post-hoc covariance calibration on that data set (validation,
never the test set) and bakes it into the exported network; --recipe names the recipe that
rebuilds the training data. Exit codes: 0 exported; 1 unreadable calibration data or files
that cannot be written; 2 bad arguments, a checkpoint that cannot be read or is calibrated
already, calibration data of other ICP settings; 130 interrupted.
"""
from __future__ import annotations

import argparse
import json

from dbicp_ros.commands.common import HelpFormatter, set_torch_threads
from dbicp_ros.commands.exit_codes import EXIT_OK


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "export", help="export a training checkpoint as a TorchScript model with metadata",
        description="Script the network of a training checkpoint, write NAME.pt and NAME.json "
                    "(metadata) and record both sha256 in the models manifest.",
        formatter_class=HelpFormatter)
    parser.add_argument("--checkpoint", required=True, metavar="PT",
                        help="training checkpoint (RUN_DIR/best.pt or RUN_DIR/last.pt)")
    parser.add_argument("--out", required=True, metavar="NAME.pt", help="model file to write")
    parser.add_argument("--manifest", default=None, metavar="JSON",
                        help="models manifest to update (None: manifest.json beside --out)")
    parser.add_argument("--no-manifest", action="store_true", help="do not write a manifest entry")
    parser.add_argument("--note", default=None, help="free text stored in the metadata notes")
    parser.add_argument("--recipe", default=None, metavar="YAML",
                        help="the recipe that rebuilds the training data and this model (e.g. "
                             "scripts/recipes/v2_4.yaml), recorded beside the training data's sha256")
    parser.add_argument("--calibrate-on", default=None, nargs="+", metavar="DIR",
                        help="ICP-error data set(s) (validation, not test) to fit the covariance "
                             "calibration on, several fitted together (None: export uncalibrated)")
    parser.add_argument("--calibration-mc-samples", type=int, default=20, metavar="N",
                        help="MC-dropout samples per pair for the calibration fit")
    parser.add_argument("--calibration-max-pairs", type=int, default=None, metavar="N",
                        help="fit on N evenly spaced pairs (None: all)")
    parser.add_argument("--dropout-start", default=None, metavar="STAGE",
                        help="stage from which the exported network's MC dropout acts (sa1 ... regression, head; "
                             "None: the training's); the weights stay the checkpoint's, a later start makes the "
                             "N passes cheaper and changes the covariance: calibrate and evaluate the export")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own, one per core)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dbicp_ros.training.export import default_manifest_path, export_checkpoint

    set_torch_threads(args.threads)
    manifest = None if args.no_manifest else (args.manifest or default_manifest_path(args.out))
    summary = export_checkpoint(args.checkpoint, args.out, manifest, note=args.note,
                                calibrate_on=args.calibrate_on,
                                calibration_mc_samples=args.calibration_mc_samples,
                                calibration_max_pairs=args.calibration_max_pairs,
                                dropout_start=args.dropout_start, recipe=args.recipe)
    print(json.dumps(summary, indent=2))
    return EXIT_OK

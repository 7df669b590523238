"""`dbicp compile-model`: build the AOTInductor artefact of a verified model file for one N
on this machine (dbicp_ros.model.aot builds and checks it; this parses and prints).

    dbicp compile-model --model models/realtime.pt --mc-samples 20            # the cache folder
    dbicp compile-model --model models/realtime.pt --mc-samples 20 --out models/

The artefact is native code for this machine's CPU and torch build: built where it runs,
never shipped. The runtime looks for it beside the model, then in the cache folder (the
default of --out). Prints the sidecar as JSON. Exit codes: 0 built and checked; 1 files that
cannot be written; 2 bad arguments, no C++ compiler, a model that cannot be loaded or
verified, or a build that fails or does not pass its check; 130 interrupted.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from dbicp_ros.commands.common import HelpFormatter
from dbicp_ros.commands.exit_codes import EXIT_OK


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "compile-model", help="build the AOTInductor artefact of a model for one N on this machine",
        description="Export the verified model's prediction after the sampling and grouping with "
                    "torch.export, compile it with AOTInductor (needs a C++ compiler) for this CPU and "
                    "torch, check it against the compiled TorchScript form and write it with a JSON "
                    "sidecar (model sha256, N, torch version, CPU capability).",
        formatter_class=HelpFormatter)
    parser.add_argument("--model", required=True, metavar="PT",
                        help="model file (NAME.pt with NAME.json and manifest.json beside it; relative names "
                             "resolve as the node's model_path)")
    parser.add_argument("--mc-samples", type=int, required=True, metavar="N",
                        help="MC-dropout passes N the artefact is built for (the node's mc_samples)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="folder to write to (None: the cache folder the runtime searches)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dbicp_ros.errors import ConfigError
    from dbicp_ros.model.aot import build_artefact, cache_folder, find_cpp_compiler
    from dbicp_ros.model.loader import load_network
    from dbicp_ros.model_paths import existing_model_file

    if args.mc_samples < 1:
        raise ConfigError(f"--mc-samples must be >= 1, got {args.mc_samples}")
    find_cpp_compiler()  # before loading anything
    path = Path(args.model).resolve() if Path(args.model).is_file() else Path(existing_model_file(args.model))
    stored = load_network(path, require_manifest=True, exported_only=True)
    file_module, metadata = stored.model, stored.metadata
    sidecar = build_artefact(file_module, metadata, args.mc_samples, args.out or cache_folder())
    print(json.dumps({"sidecar": str(sidecar), **json.loads(sidecar.read_text())}, indent=2))
    return EXIT_OK

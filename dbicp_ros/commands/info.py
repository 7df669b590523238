"""`dbicp info`: versions of the package and of the libraries it runs on, and whether the
default model (the node's model_path) was found and verified.

    dbicp info                     # versions and the shipped model
    dbicp info --model tuned.pt    # another model file (relative: the package's models folder)

The model is resolved as the node resolves model_path and loaded as the node loads it
(dbicp_ros.model.loader: the sha256 in its metadata and in the manifest.json beside it);
printed as JSON under "model" with its calibration factors, or the error. Exit codes: 0 the
model verified, or the default one is not there (the node's auto source then uses the
Hessian covariance); 2 a model file that fails its verification, or a --model that is missing.
"""
from __future__ import annotations

import argparse
import json
import sys

from dbicp_ros.commands.common import HelpFormatter
from dbicp_ros.commands.exit_codes import EXIT_OK, EXIT_USAGE
from dbicp_ros.settings import CovarianceSettings

# The node's default model_path (config/covariance_node.yaml; a test keeps them equal).
DEFAULT_MODEL = CovarianceSettings().model_path
LIBRARIES = ("numpy", "scipy", "torch", "open3d-cpu", "rosbags", "ros-jazzy-rclpy")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "info", help="print package and library versions and the default model's state as JSON",
        description="Print the versions of dbicp_ros and its libraries, and whether the default "
                    "model (the node's model_path) was found and verified against its sha256 "
                    "(metadata and manifest.json), with its calibration factors. Exit codes: 0 "
                    "verified or no default model, 2 a model that fails verification or a --model "
                    "that is missing.",
        formatter_class=HelpFormatter)
    parser.add_argument("--model", default=None, metavar="PT",
                        help="model file to check; relative: the package's models folder, as the "
                             f"node resolves model_path (default: the node's, {DEFAULT_MODEL}); a model "
                             "named here that is missing is an error (exit 2)")
    parser.set_defaults(func=run)


def library_versions() -> dict:
    """{distribution: version or None} of dbicp_ros and the libraries it runs on."""
    import importlib.metadata as metadata

    import dbicp_ros

    versions = {"dbicp_ros": dbicp_ros.__version__}
    for dist in LIBRARIES:
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    return versions


def model_status(model_path: str) -> dict:
    """Where `model_path` resolves, whether the file is there and whether it verifies
    (see the module docstring); never raises for a missing or bad model, it reports it."""
    from dbicp_ros.model_paths import resolve_model_path

    path = resolve_model_path(model_path)
    status = {"name": str(model_path), "path": None if path is None else str(path),
              "found": bool(path is not None and path.is_file()), "verified": False, "sha256": None,
              "manifest": None, "config": None, "calibration_std_scale": None,
              "calibration_std_scale_mean_corrected": None, "calibration_deskewed": None, "error": None}
    if not status["found"]:
        status["error"] = "no such file (the node's auto covariance source falls back to hessian)"
        return status
    from dbicp_ros.errors import ModelError
    from dbicp_ros.model.loader import load_network  # torch: only for a file that is there
    from dbicp_ros.model.model_file import DEFAULT_MANIFEST_NAME

    manifest = path.parent / DEFAULT_MANIFEST_NAME
    status["manifest"] = str(manifest) if manifest.is_file() else None
    try:
        metadata = load_network(path, exported_only=True).metadata
    except ModelError as error:
        status["error"] = " ".join(str(error).split())
        return status
    config = metadata.get("network_config", {})
    status.update(verified=True, sha256=metadata.get("model_sha256"), config=metadata.get("config_name"),
                  calibration_std_scale=config.get("calibration_std_scale"),
                  calibration_std_scale_mean_corrected=config.get("calibration_std_scale_mean_corrected"),
                  calibration_deskewed=(metadata.get("output") or {}).get("calibration_deskewed"))
    if status["manifest"] is None:
        status["error"] = "verified against its metadata only: no manifest.json beside it"
    return status


def run(args: argparse.Namespace) -> int:
    named = args.model is not None
    model = model_status(args.model if named else DEFAULT_MODEL)
    if named and not model["found"]:
        model["error"] = "no such file"
    print(json.dumps({**library_versions(), "model": model}, indent=2))
    if (model["found"] or named) and not model["verified"]:
        print(f"dbicp info: error: model {model['path']}: {model['error']}", file=sys.stderr)
        return EXIT_USAGE
    return EXIT_OK

"""`dbicp info`: versions of the package and of the libraries it runs on."""
from __future__ import annotations

import argparse
import json


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("info", help="print package and library versions as JSON")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import importlib.metadata as metadata

    import dbicp_ros

    versions = {"dbicp_ros": dbicp_ros.__version__}
    for dist in ("numpy", "scipy", "torch", "open3d-cpu", "rosbags", "ros-jazzy-rclpy"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    print(json.dumps(versions, indent=2))
    return 0

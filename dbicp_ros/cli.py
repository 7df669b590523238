"""The `dbicp` command line: one entry point, one subcommand per tool.

Each subcommand lives in its own module under `dbicp_ros.commands` and exposes
`add_parser(subparsers)`, which registers an argparse sub-parser whose `func` default
takes the parsed arguments and returns an exit code. The core libraries never import this.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# Subcommand modules, in the order `dbicp --help` lists them.
COMMANDS = (
    "info",
    "sim",
    "dataset",
    "train",
    "export",
    "evaluate",
    "replay",
    "calibrate",
)


def build_parser() -> argparse.ArgumentParser:
    """Return the top-level parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="dbicp",
        description="dbicp_ros tools: simulate, build data sets, train, replay, evaluate, bench.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"dbicp_ros.commands.{name}").add_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run `dbicp`; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())

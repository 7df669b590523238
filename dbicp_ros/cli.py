"""The `dbicp` command line: one entry point, one subcommand per tool.

Each subcommand lives in its own module under `dbicp_ros.commands` and exposes
`add_parser(subparsers)`, which registers an argparse sub-parser whose `func` default
takes the parsed arguments, calls the library and prints, and returns an exit code. The
core libraries never import this.

Exit codes, the same for every command (dbicp_ros.commands.exit_codes.run_command): 0 done
(`dbicp train` also 3: stopped at its time budget); 2 an argparse error, a ConfigError or
a ModelError, nothing was run; 1 an InputError or OSError; 130 Ctrl-C and 143 SIGTERM, what
was written so far is valid. Any other exception is a bug and surfaces with its traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from dbicp_ros.commands.common import HelpFormatter
from dbicp_ros.commands.exit_codes import EXIT_OK, EXIT_USAGE, run_command, sigterm_as_interrupt

# Subcommand modules, in the order `dbicp --help` lists them.
COMMANDS = (
    "info",
    "sim",
    "dataset",
    "train",
    "export",
    "compile_model",
    "evaluate",
    "replay",
    "calibrate",
    "fit_outcome",
    "fuse",
    "play",
)

ROS_ARGS = "--ros-args"
ROS_COMMANDS = ("play",)  # the commands that are ROS nodes and take --ros-args last
EPILOG = ("exit codes: 0 done; 1 unusable input data or a file that cannot be read or written; "
          "2 bad arguments, configuration or model; 130 interrupted by Ctrl-C, 143 by SIGTERM (outputs "
          "written so far are valid); dbicp train also 3 (stopped at --max-minutes, resume it); dbicp "
          "play 0 when stopped by Ctrl-C or SIGTERM.")


def build_parser() -> argparse.ArgumentParser:
    """Return the top-level parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="dbicp",
        description="dbicp_ros tools: simulate, build data sets, train, replay, evaluate, fuse, play.",
        epilog=EPILOG, formatter_class=HelpFormatter)
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"dbicp_ros.commands.{name}").add_parser(subparsers)
    parser.set_defaults(subcommand_parsers=subparsers.choices)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run `dbicp`; returns the process exit code (see the module docstring). An argparse
    error prints the usage and `dbicp <cmd>: error: ...` and returns EXIT_USAGE; --help
    prints the help and returns EXIT_OK."""
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = []
    if ROS_ARGS in argv:  # dbicp play ... --ros-args ...: ROS arguments for the player's node
        argv, ros_args = argv[:argv.index(ROS_ARGS)], argv[argv.index(ROS_ARGS) + 1:]
    try:
        args, unknown = parser.parse_known_args(argv)
        if ros_args and args.command not in ROS_COMMANDS:
            unknown.append(ROS_ARGS)
        args.ros_args = ros_args
        if unknown:  # reported by the subcommand's parser: "dbicp <cmd>: error: ..."
            subcommand = args.subcommand_parsers.get(args.command) if args.command else None
            (subcommand or parser).error(f"unrecognized arguments: {' '.join(unknown)}")
    except SystemExit as stop:  # argparse exits 2 on an error, 0 after --help
        return EXIT_OK if stop.code in (None, 0) else EXIT_USAGE
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_OK
    with sigterm_as_interrupt():
        return run_command(args.func, args, f"dbicp {args.command}")


if __name__ == "__main__":
    sys.exit(main())

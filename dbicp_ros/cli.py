"""The `dbicp` command line: one entry point, one subcommand per tool.

Each subcommand lives in its own module under `dbicp_ros.commands` and exposes
`add_parser(subparsers)`, which registers an argparse sub-parser whose `func` default
takes the parsed arguments, calls the library and prints, and returns an exit code. The
core libraries never import this.

Exit codes, the same for every command (dbicp_ros.commands.exit_codes), decided here:

- EXIT_OK (0): done (or what the command returned: `dbicp train` returns 3 when it
  stopped at its time budget).
- EXIT_USAGE (2): an argparse error (usage, then `dbicp <cmd>: error: ...`), a
  dbicp_ros.errors.ConfigError or ModelError (bad
  option, bad configuration, a model that cannot be loaded, verified or used); one line
  `dbicp <cmd>: error: ...` on stderr, nothing was run.
- EXIT_FAILURE (1): a dbicp_ros.errors.InputError (unusable input data) or an OSError
  (a file that cannot be read or written); one line on stderr.
- EXIT_INTERRUPTED (130): Ctrl-C; what was written so far is valid.
Any other exception is a bug and surfaces with its traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from dbicp_ros.commands.exit_codes import EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE
from dbicp_ros.errors import ConfigError, InputError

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
    "fuse",
)

EPILOG = ("exit codes: 0 done; 1 unusable input data or a file that cannot be read or written; "
          "2 bad arguments, configuration or model; 130 interrupted (outputs written so far "
          "are valid); dbicp train also 3 (stopped at --max-minutes, resume it).")


def build_parser() -> argparse.ArgumentParser:
    """Return the top-level parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="dbicp",
        description="dbicp_ros tools: simulate, build data sets, train, replay, evaluate, fuse, bench.",
        epilog=EPILOG)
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
    try:
        args, unknown = parser.parse_known_args(argv)
        if unknown:  # reported by the subcommand's parser: "dbicp <cmd>: error: ..."
            subcommand = args.subcommand_parsers.get(args.command) if args.command else None
            (subcommand or parser).error(f"unrecognized arguments: {' '.join(unknown)}")
    except SystemExit as stop:  # argparse exits 2 on an error, 0 after --help
        return EXIT_OK if stop.code in (None, 0) else EXIT_USAGE
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_OK
    return run_command(args.func, args, f"dbicp {args.command}")


def run_command(func, args: argparse.Namespace, prog: str) -> int:
    """Call a command's `func(args)` and turn the typed errors into the exit codes of the
    convention (see the module docstring); `prog` prefixes the one-line message."""
    try:
        return int(func(args) or EXIT_OK)
    except ConfigError as error:  # ModelError included
        _report(prog, error)
        return EXIT_USAGE
    except InputError as error:
        _report(prog, error)
        return EXIT_FAILURE
    except OSError as error:
        _report(prog, error)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _report(prog: str, error: BaseException) -> None:
    message = " ".join(str(error).split()) or type(error).__name__
    print(f"{prog}: error: {message}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())

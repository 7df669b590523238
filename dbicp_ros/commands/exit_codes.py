"""Exit codes of every `dbicp` subcommand and the one place that maps errors to them
(`run_command`, used by cli.main and by `python -m dbicp_ros.commands.train`).

- EXIT_OK (0): done.
- EXIT_FAILURE (1): the run failed on its inputs (dbicp_ros.errors.InputError: a corrupt
  bag, a missing topic, no ground truth) or could not write its outputs.
- EXIT_USAGE (2): bad arguments or configuration (argparse errors,
  dbicp_ros.errors.ConfigError and ModelError), nothing was run.
- EXIT_STOPPED (3): `dbicp train` only: stopped at its --max-minutes budget after writing
  the checkpoint; the same command with --resume continues.
- EXIT_INTERRUPTED (130): stopped by Ctrl-C (128 + SIGINT); outputs written so far are valid.
"""
from __future__ import annotations

import sys

from dbicp_ros.errors import ConfigError, InputError

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_STOPPED = 3
EXIT_INTERRUPTED = 130


def run_command(func, args, prog: str) -> int:
    """Call a command's `func(args)` and turn the typed errors into the exit codes above
    (ConfigError and ModelError 2, InputError and OSError 1, Ctrl-C 130; anything else is a
    bug and propagates); `prog` prefixes the one-line message on stderr."""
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

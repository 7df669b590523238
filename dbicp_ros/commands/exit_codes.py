"""Exit codes of every `dbicp` subcommand and the one place that maps errors to them
(`run_command`, used by cli.main and by `python -m dbicp_ros.commands.train`).

- EXIT_OK (0): done.
- EXIT_FAILURE (1): the run failed on its inputs (dbicp_ros.errors.InputError: a corrupt
  bag, a missing topic, no ground truth) or could not write its outputs.
- EXIT_USAGE (2): bad arguments or configuration (argparse errors,
  dbicp_ros.errors.ConfigError and ModelError), nothing was run.
- EXIT_STOPPED (3): `dbicp train` only: stopped at its --max-minutes budget after writing
  the checkpoint; the same command with --resume continues.
- EXIT_INTERRUPTED (130): stopped by Ctrl-C (128 + SIGINT); outputs written so far are
  valid. EXIT_TERMINATED (143): the same after SIGTERM (`sigterm_as_interrupt`).
"""
from __future__ import annotations

import contextlib
import signal
import sys

from dbicp_ros.errors import ConfigError, InputError

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_STOPPED = 3
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 128 + signal.SIGTERM


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C's KeyboardInterrupt is: every command stops on it as on
    Ctrl-C (a replay writes the report of the scans so far)."""


_stop_signal: list[int] = []


@contextlib.contextmanager
def sigterm_as_interrupt():
    """While inside, SIGTERM raises Terminated in the main thread (cli.main runs every
    command so); the previous handler is restored after."""
    def handler(signum, frame):
        _stop_signal.append(signum)
        raise Terminated(f"signal {signum}")

    _stop_signal.clear()
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def interrupted_code() -> int:
    """The exit code of a command that stopped early on a signal: 143 after SIGTERM, else 130."""
    return EXIT_TERMINATED if signal.SIGTERM in _stop_signal else EXIT_INTERRUPTED


def run_command(func, args, prog: str) -> int:
    """Call a command's `func(args)` and turn the typed errors into the exit codes above
    (ConfigError and ModelError 2, InputError and OSError 1, Ctrl-C 130, SIGTERM 143;
    anything else is a bug and propagates); `prog` prefixes the one-line message on stderr."""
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
    except KeyboardInterrupt as stop:
        terminated = isinstance(stop, Terminated)
        print(f"{prog}: {'terminated (SIGTERM)' if terminated else 'interrupted'}", file=sys.stderr)
        return EXIT_TERMINATED if terminated else EXIT_INTERRUPTED


def _report(prog: str, error: BaseException) -> None:
    message = " ".join(str(error).split()) or type(error).__name__
    print(f"{prog}: error: {message}", file=sys.stderr)

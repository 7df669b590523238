"""What several `dbicp` commands share at the command-line edge: the help formatter (each
default stated once), the common flags, torch's thread count."""
from __future__ import annotations

import argparse

from dbicp_ros.errors import ConfigError


class HelpFormatter(argparse.HelpFormatter):
    """argparse's help with " (default: X)" added where an option has a real default its
    text does not already state: not for a required option, a flag, or a None default (the
    text says what happens then)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if ("default" in text or action.required or not action.option_strings or action.nargs == 0
                or action.default in (None, argparse.SUPPRESS, [], "")):
            return text
        return f"{text} (default: %(default)s)"


def add_progress_argument(parser) -> None:
    """--no-progress, the same in every command that draws a progress bar."""
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def set_torch_threads(threads: int | None) -> None:
    """torch.set_num_threads(threads) for --threads N (None: torch's default); ConfigError
    below 1."""
    if threads is None:
        return
    if threads < 1:
        raise ConfigError(f"--threads must be >= 1, got {threads}")
    import torch

    torch.set_num_threads(int(threads))

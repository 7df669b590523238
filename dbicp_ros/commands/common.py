"""What several `dbicp` commands share at the command-line edge: torch's thread count and
writing a JSON result file."""
from __future__ import annotations

import json
import os
from pathlib import Path

from dbicp_ros.errors import ConfigError


def set_torch_threads(threads: int | None) -> None:
    """torch.set_num_threads(threads) for --threads N (None: torch's default); ConfigError
    below 1."""
    if threads is None:
        return
    if threads < 1:
        raise ConfigError(f"--threads must be >= 1, got {threads}")
    import torch

    torch.set_num_threads(int(threads))


def write_json(path: str | os.PathLike, value) -> Path:
    """Write `value` as indented JSON to `path` (parent folders created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value, indent=2) + "\n")
    return path

"""What several `dbicp` commands share at the command-line edge: torch's thread count."""
from __future__ import annotations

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

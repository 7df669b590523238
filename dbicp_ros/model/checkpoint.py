"""The training checkpoint file: one file holding everything a run needs to continue exactly.

A checkpoint (`RUN_DIR/last.pt`, `RUN_DIR/best.pt`) is a `torch.save`d dict of tensors and
plain Python values only, so it loads with `torch.load(weights_only=True)`: format and
format_version ("dbicp-training-checkpoint", 1), the network config and state, the optimizer
state, the position in the run (epoch, batch_in_epoch, global_step), every rank's generator
state and running loss, the best validation and the history, the run settings, the training
data references, ICP settings and initial-guess strategy, the parent model, the time spent
and the versions. `save_checkpoint` writes it atomically, `load_checkpoint` reads it
(ModelError otherwise). The field list is in docs/architecture.md.
"""
from __future__ import annotations

import os
from pathlib import Path

import torch

from dbicp_ros.errors import ModelError
from dbicp_ros.files import atomic_write, utc_now

FORMAT = "dbicp-training-checkpoint"
FORMAT_VERSION = 1
LAST_NAME = "last.pt"
BEST_NAME = "best.pt"


def save_checkpoint(state: dict, path: str | os.PathLike) -> Path:
    """Write `state` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, **state, "saved_utc": utc_now()}
    atomic_write(path, lambda temporary: torch.save(payload, temporary))
    return path


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a checkpoint; ModelError naming the file and the problem (missing, unreadable,
    not a checkpoint of this format)."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for a file that is not a checkpoint
        lines = [line.strip() for line in str(error).splitlines() if line.strip()]
        detail = next((line for line in lines if "error" in line.lower()), lines[0] if lines else "")
        raise ModelError(f"{path} is not a readable dbicp training checkpoint "
                         f"({type(error).__name__}: {detail})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ModelError(f"{path} is not a dbicp training checkpoint")
    if state.get("format_version") != FORMAT_VERSION:
        raise ModelError(f"{path}: checkpoint format_version {state.get('format_version')!r} is not "
                         f"the supported {FORMAT_VERSION}")
    return state

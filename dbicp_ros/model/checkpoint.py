"""Training checkpoints: one file holding everything a run needs to continue exactly.

A checkpoint (`RUN_DIR/last.pt`, `RUN_DIR/best.pt`) is a `torch.save`d dict of tensors and
plain Python values only, so it loads with `torch.load(weights_only=True)`:

    format, format_version     "dbicp-training-checkpoint", 1
    network_config             NetworkConfig.to_dict() of the network
    model_state                CovarianceNet.state_dict()
    optimizer_state            the AdamW state_dict
    epoch                      the epoch in progress (0-based); batch_in_epoch batches of it
    batch_in_epoch             are done (0 and epoch = E: E epochs completed)
    global_step                optimizer steps done since the run began
    world_size                 training processes of the run
    rank_states                per rank: torch (and CUDA) generator state, the running sum
                               and count of the epoch's training loss
    best                       {"metric", "value", "epoch"} of the best validation so far
    history                    one record per completed epoch (train and validation metrics)
    settings                   the run settings that must not change on --resume
    training_data              data set references (training.data.dataset_reference)
    icp_config, initial_guess_strategy   of the training data
    parent_model               what --init-from loaded (fine-tuning), or None
    elapsed_seconds            wall time spent training, summed over sessions
    sessions                   number of sessions (--resume runs) so far
    package_version, torch_version, saved_utc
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

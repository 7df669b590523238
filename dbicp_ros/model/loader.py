"""The one way a stored network is read, and the form it then runs in.

`load_network(path)` reads an exported model (`NAME.pt` with `NAME.json` beside it,
verified by `model_file.load_model`) or a training checkpoint (`model.checkpoint`) and
returns a `LoadedNetwork`; every failure is a ModelError naming the file. The callers
(the learned covariance, evaluation, fine-tuning, calibration, `dbicp info`) choose what
to do with it. `select_runtime` turns an exported model into the form the node runs
(the file's module, its compiled form or its AOTInductor artefact).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Tuple

import torch
from torch import nn

from dbicp_ros.errors import ModelError
from dbicp_ros.files import file_sha256
from dbicp_ros.model.aot import load_or_reason
from dbicp_ros.model.checkpoint import load_checkpoint
from dbicp_ros.model.model_file import DEFAULT_MANIFEST_NAME, load_model, metadata_path_for
from dbicp_ros.model.network import network_from_weights
from dbicp_ros.model.runtime import compile_for_inference

# What runs an exported network: the node's parameter `model_runtime`, `dbicp replay` and
# `dbicp evaluate --model-runtime`.
MODEL_RUNTIMES = ("auto", "aot", "compiled", "file")


@dataclass
class LoadedNetwork:
    """A network and what is known about where it came from.

    model:          CovarianceNet (eager) or the TorchScript module of an exported model;
                    either has forward(reading, reference, T_hat, num_samples, seed).
    kind:           "checkpoint" or "exported".
    path, sha256:   the file read and its sha256.
    network_config: NetworkConfig.to_dict().
    icp_config:     ICP settings (dict) of the training data, None when unknown.
    training_data:  the training data references recorded with it, None when unknown.
    parent_model:   its own parent (it was fine-tuned), None otherwise.
    metrics:        validation metrics recorded with it, None when unknown.
    metadata:       an exported model's metadata (NAME.json), None for a checkpoint.
    runtime:        the form `model` is in: "file" (as stored) unless a caller replaced it
                    with a form the node runs (`select_runtime`).
    """

    model: nn.Module
    kind: str
    path: Path
    sha256: str
    network_config: dict
    icp_config: dict | None
    training_data: dict | None
    parent_model: dict | None
    metrics: dict | None
    metadata: dict | None = None
    runtime: str = "file"

    def describe(self) -> dict:
        """The JSON-able record of this network as a parent model (fine-tuning) or as the
        model of an evaluation."""
        return {"kind": self.kind, "path": str(self.path), "sha256": self.sha256,  # as given: no machine paths
                "config_name": self.network_config.get("name"),
                "training_data": summarise_training_data(self.training_data),
                "parent_model": self.parent_model}


def is_exported_model(path: str | os.PathLike) -> bool:
    """True when `path` has the metadata file of an exported model beside it."""
    return metadata_path_for(path).is_file()


def load_network(path: str | os.PathLike, *, eager: bool = False, manifest_path=None,
                 require_manifest: bool = False, exported_only: bool = False) -> LoadedNetwork:
    """The network stored at `path`: an exported model when its metadata lies beside it,
    otherwise a training checkpoint.

    eager:            rebuild an exported model as a trainable CovarianceNet with its
                      weights (fine-tuning, calibration) instead of its TorchScript module.
    manifest_path:    the models manifest to verify an exported model against (None: the
                      `manifest.json` beside the model when present).
    require_manifest: refuse an exported model without a manifest beside it (the node's
                      rule: a shipped or exported model's sha256 is always verified).
    exported_only:    refuse a training checkpoint.
    Raises ModelError for a missing, unverifiable or unreadable file."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"model file not found: {path}")
    if not is_exported_model(path):
        if exported_only:
            raise ModelError(f"{path} is not an exported model: {metadata_path_for(path).name} is missing "
                             "beside it (export a training checkpoint with `dbicp export`)")
        return _load_checkpoint_network(path)
    if manifest_path is None and require_manifest and not (path.parent / DEFAULT_MANIFEST_NAME).is_file():
        raise ModelError(f"model {path} has no {DEFAULT_MANIFEST_NAME} beside it, so its sha256 "
                         "cannot be verified; export it with `dbicp export` (which writes the manifest)")
    module, metadata = _read_exported(path, manifest_path)
    if eager:
        module = network_from_weights(metadata["network_config"], module.state_dict(), only_known_keys=True)
    notes = metadata.get("notes") if isinstance(metadata.get("notes"), dict) else {}
    training = notes.get("training") if isinstance(notes.get("training"), dict) else {}
    return LoadedNetwork(model=module, kind="exported", path=path, sha256=metadata["model_sha256"],
                         network_config=metadata["network_config"], icp_config=metadata.get("icp_config"),
                         training_data=metadata.get("training_data_manifest"),
                         parent_model=training.get("parent_model"), metrics=metadata.get("metrics"),
                         metadata=metadata)


def select_runtime(file_module: torch.jit.ScriptModule, metadata: dict, model_path, model_runtime: str,
                   mc_samples: int) -> Tuple[nn.Module, str]:
    """(the module that runs, a `runtime` text saying which and why) for the node's
    `model_runtime` choice: "file" the file's module as it is; "compiled" its compiled form
    (`runtime.compile_for_inference`; the file's own module, said so, when that form does
    not reproduce it); "aot" the AOTInductor artefact of this model and N (model.aot,
    looked up beside `model_path` and in the cache) or ModelError; "auto" the artefact when
    one is usable, else the compiled form, saying why. `file_module` and `metadata` are an
    exported LoadedNetwork's `model` and `metadata`."""
    if model_runtime not in MODEL_RUNTIMES:
        raise ModelError(f"model_runtime must be one of {MODEL_RUNTIMES}, got {model_runtime!r}")
    if model_runtime == "file":
        return file_module, "file"
    try:
        compiled = compile_for_inference(file_module, metadata)
    except ModelError as error:
        if model_runtime == "aot":
            raise ModelError(f"model {model_path}: model_runtime aot needs the compiled form, which does not "
                             f"reproduce the file: {error}") from None
        return file_module, f"file (its compiled form was not used: {error})"
    if model_runtime == "compiled":
        return compiled, "compiled"
    ahead, reason = load_or_reason(compiled, metadata, mc_samples, model_path)
    if ahead is not None:
        return ahead, "aot"
    if model_runtime == "aot":
        raise ModelError(f"model {model_path}: model_runtime aot: {reason}")
    return compiled, f"compiled (AOTInductor artefact not used: {reason})"


def summarise_training_data(training_data: dict | None) -> dict | None:
    """Data set names or paths and manifest sha256s only (a parent's full shard list stays
    in its own metadata)."""
    if not isinstance(training_data, dict):
        return None
    if "splits" in training_data:  # already the compact reference of an exported model
        return training_data

    def brief(ref):
        return {"path": ref.get("path"), "manifest_sha256": ref.get("manifest_sha256"),
                "num_registrations": ref.get("num_registrations")}

    return {"train": [brief(ref) for ref in training_data.get("train", [])],
            "val": brief(training_data["val"]) if training_data.get("val") else None}


def _read_exported(path: Path, manifest_path) -> tuple[torch.jit.ScriptModule, dict]:
    """model_file.load_model with its errors as ModelError."""
    try:
        return load_model(path, manifest_path)
    except (FileNotFoundError, ValueError) as error:  # ModelIntegrityError, format versions
        raise ModelError(f"model {path}: {error}") from None
    except (torch.jit.Error, RuntimeError, OSError) as error:
        raise ModelError(f"model {path} cannot be loaded: {_last_line(error)}") from None


def _load_checkpoint_network(path: Path) -> LoadedNetwork:
    state = load_checkpoint(path)
    model = network_from_weights(state["network_config"], state["model_state"])
    best_epoch = state["best"].get("epoch")
    metrics = next((record for record in state["history"] if record["epoch"] == best_epoch), None)
    return LoadedNetwork(model=model, kind="checkpoint", path=path, sha256=file_sha256(path),
                         network_config=state["network_config"], icp_config=state["icp_config"],
                         training_data=state["training_data"], parent_model=state["parent_model"],
                         metrics=metrics)


def _last_line(error: BaseException) -> str:
    """The message of a TorchScript error without its serialized-code traceback."""
    lines = [line.strip() for line in str(error).strip().splitlines() if line.strip()]
    return lines[-1] if lines else type(error).__name__

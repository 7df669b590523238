"""Load a trained network from either a training checkpoint or an exported model.

`--init-from` (fine-tuning) and `dbicp evaluate --model` accept both:

- a training checkpoint (`RUN_DIR/best.pt`, training.checkpoint): the network is rebuilt
  from its config and loaded with its weights;
- an exported model (`models/NAME.pt` with `NAME.json` beside it, dbicp_ros.model.export):
  loaded and verified through the model package (`load_model`, `load_eager_model`), which
  checks the sha256 in the metadata and the models manifest.

A file with metadata beside it is treated as an exported model, anything else as a
checkpoint.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch

from dbicp_ros.errors import ModelError
from dbicp_ros.files import file_sha256
from dbicp_ros.model import load_eager_model, load_model, network_from_weights
from dbicp_ros.model.export import metadata_path_for
from dbicp_ros.training.checkpoint import load_checkpoint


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
    runtime:        the form `model` is in: "file" (as stored) unless an evaluation replaced
                    it with a form the node runs (dbicp_ros.model.runtime.select_runtime).
    """

    model: torch.nn.Module
    kind: str
    path: Path
    sha256: str
    network_config: dict
    icp_config: dict | None
    training_data: dict | None
    parent_model: dict | None
    metrics: dict | None
    runtime: str = "file"

    def describe(self) -> dict:
        """The JSON-able record of this network as a parent model (fine-tuning) or as the
        model of an evaluation."""
        return {"kind": self.kind, "path": str(self.path), "sha256": self.sha256,  # as given: no machine paths
                "config_name": self.network_config.get("name"),
                "training_data": _summarise_data(self.training_data),
                "parent_model": self.parent_model}


def is_exported_model(path: str | os.PathLike) -> bool:
    """True when `path` has the metadata file of an exported model beside it."""
    return metadata_path_for(path).is_file()


def load_network(path: str | os.PathLike, eager: bool = True, manifest_path=None) -> LoadedNetwork:
    """The network stored at `path` (checkpoint or exported model, see the module doc).

    eager: for an exported model, rebuild a trainable CovarianceNet with its weights
    (fine-tuning) instead of returning the TorchScript module (evaluation). manifest_path:
    the models manifest to verify an exported model against (None: the model package's
    default, manifest.json beside the model when present)."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"model or checkpoint not found: {path}")
    if is_exported_model(path):
        if eager:
            model, metadata = load_eager_model(path, manifest_path)
        else:
            model, metadata = load_model(path, manifest_path)
        notes = metadata.get("notes") if isinstance(metadata.get("notes"), dict) else {}
        training = notes.get("training") if isinstance(notes.get("training"), dict) else {}
        return LoadedNetwork(model=model, kind="exported", path=path, sha256=metadata["model_sha256"],
                             network_config=metadata["network_config"],
                             icp_config=metadata.get("icp_config"),
                             training_data=metadata.get("training_data_manifest"),
                             parent_model=training.get("parent_model"), metrics=metadata.get("metrics"))
    state = load_checkpoint(path)
    model = network_from_weights(state["network_config"], state["model_state"])
    best_epoch = state["best"].get("epoch")
    metrics = next((record for record in state["history"] if record["epoch"] == best_epoch), None)
    return LoadedNetwork(model=model, kind="checkpoint", path=path, sha256=file_sha256(path),
                         network_config=state["network_config"], icp_config=state["icp_config"],
                         training_data=state["training_data"], parent_model=state["parent_model"],
                         metrics=metrics)


def _summarise_data(training_data: dict | None) -> dict | None:
    """Data set paths and manifest sha256s only (a parent's full shard list stays in its
    own metadata)."""
    if not isinstance(training_data, dict):
        return None

    def brief(ref):
        return {"path": ref.get("path"), "manifest_sha256": ref.get("manifest_sha256"),
                "num_registrations": ref.get("num_registrations")}

    return {"train": [brief(ref) for ref in training_data.get("train", [])],
            "val": brief(training_data["val"]) if training_data.get("val") else None}

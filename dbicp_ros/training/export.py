"""A training checkpoint to an exported TorchScript model (what `dbicp export` runs):
`export_checkpoint` writes NAME.pt, NAME.json (metadata) and the models manifest entry
through dbicp_ros.model.model_file, optionally after `fit_calibration`.

`fit_calibration` fits the post-hoc calibration of dbicp_ros.covariance.calibration on a
data set's MC-dropout predictions (validation data, never the test set), for the covariance
about T_hat and for the mean-corrected residual, and bakes both into the network's config.
The metadata references the training data compactly (`compact_training_data`: a sha256 of
the full references, the recipe that rebuilds them, each split's data sets by name,
manifest sha256 and size). ModelError for a checkpoint that cannot be read or is
calibrated already, or calibration data of other ICP settings; ConfigError for a bad
option; InputError for calibration data that cannot be read.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from dbicp_ros.dataset import load_dataset
from dbicp_ros.errors import ConfigError, InputError, ModelError
from dbicp_ros.covariance.calibration import apply_std_scale, fit_block_std_scale
from dbicp_ros.evaluation.metrics import evaluate
from dbicp_ros.model import NetworkConfig, aligning_transform, export_model, network_from_weights
from dbicp_ros.model.model_file import DEFAULT_MANIFEST_NAME
from dbicp_ros.model.checkpoint import load_checkpoint
from dbicp_ros.training.data import dataset_reference, evenly_spaced, icp_mismatch, pair_fields
from dbicp_ros.training.predict import mc_predictions


def default_manifest_path(out: str | os.PathLike) -> Path:
    """The models manifest beside the model file `out` (manifest.json)."""
    return Path(out).parent / DEFAULT_MANIFEST_NAME


def training_notes(state: dict, checkpoint: Path) -> dict:
    """notes.training of the metadata: time, progress, hyper-parameters, parent model."""
    best = state["best"]
    notes = {
        "checkpoint": str(checkpoint.resolve()),
        "checkpoint_epoch": state["epoch"],
        "best_epoch": best.get("epoch"),
        "selection_metric": best.get("metric"),
        "selection_value": best.get("value"),
        "global_step": state["global_step"],
        "training_seconds": state["elapsed_seconds"],
        "sessions": state["sessions"],
        "world_size": state["world_size"],
        "settings": state["settings"],
        "parent_model": _parent_reference(state["parent_model"]),
        "package_version": state["package_version"],
        "torch_version": state["torch_version"],
    }
    last = checkpoint.parent / "last.pt"
    if last.is_file() and last.resolve() != checkpoint.resolve():
        final = load_checkpoint(last)
        notes["run_total"] = {"epochs": final["epoch"], "global_step": final["global_step"],
                              "training_seconds": final["elapsed_seconds"]}
    return notes


def _parent_reference(parent: dict | None) -> dict | None:
    """The parent model as notes.training names it: its description without the split
    list of its training data (the sha256 and recipe stay; the parent's own metadata lists
    the splits), so that a chain of fine-tunings keeps the metadata small."""
    if not parent:
        return parent
    reference = dict(parent)
    data = reference.get("training_data")
    if isinstance(data, dict):
        reference["training_data"] = {k: v for k, v in data.items() if k != "splits"}
    return reference


def compact_training_data(training_data: dict | None, recipe: str | None = None) -> dict | None:
    """The training-data reference an exported model carries: the sha256 of the full
    references (`data.dataset_reference` per split, as the training checkpoint keeps them;
    JSON with sorted keys and no spaces), the recipe that rebuilds them, and per split each
    data set's folder name, manifest sha256 and size. None stays None."""
    if training_data is None:
        return None
    canonical = json.dumps(training_data, sort_keys=True, separators=(",", ":"), default=str)
    splits = {}
    for split, refs in training_data.items():
        refs = refs if isinstance(refs, list) else [refs] if refs else []
        splits[split] = [{"name": Path(str(ref.get("path", ""))).name or None,
                          "manifest_sha256": ref.get("manifest_sha256"),
                          "num_registrations": ref.get("num_registrations")} for ref in refs]
    return {"sha256": hashlib.sha256(canonical.encode()).hexdigest(), "recipe": recipe, "splits": splits}


def fit_calibration(model, data_dir, icp_config: dict | None, mc_samples: int = 20,
                    max_pairs: int | None = None, seed: int = 0) -> dict:
    """Fit both calibrations of `model` (a CovarianceNet, uncalibrated) on the data set in
    `data_dir`, or on the registrations of several data sets together (a list of folders:
    e.g. consecutive and key-frame pairs, whose builds differ): {"std_scale",
    "std_scale_mean_corrected" (6 floats each), "data" (folder, manifest sha256, pairs used;
    for several folders their "paths" and the pairs used in all, with "data_sets" listing
    each folder as "data" does one), "mc_samples",
    "metrics_before", "metrics_after" (each with rows "model" and "model-mean-corrected",
    dbicp_ros.evaluation.metrics.evaluate)}. `max_pairs` evenly spaced pairs of the
    registrations of all the folders together. ModelError when a data set was built with
    other ICP settings than `icp_config`, ConfigError for a bad option, InputError for a data
    set that cannot be read."""
    if isinstance(mc_samples, bool) or int(mc_samples) != mc_samples or mc_samples < 1:
        raise ConfigError(f"calibration MC samples must be >= 1, got {mc_samples}")
    if max_pairs is not None and max_pairs < 1:
        raise ConfigError(f"calibration max pairs must be >= 1, got {max_pairs}")
    folders = [data_dir] if isinstance(data_dir, (str, os.PathLike)) else list(data_dir)
    if not folders:
        raise ConfigError("--calibrate-on needs at least one data set folder")
    fields = pair_fields(model.config.input_alignment)
    parts, references = [], []
    for folder in folders:
        if not Path(folder).is_dir():
            raise InputError(f"--calibrate-on {folder}: no such data set folder")
        dataset = load_dataset(folder)
        if icp_config is not None:
            differing = icp_mismatch(icp_config, dataset.icp_config.to_dict())
            if differing:
                raise ModelError(f"--calibrate-on {folder} was built with other ICP settings than the "
                                 f"model's training data (differing: {', '.join(differing)})")
        arrays = dataset.arrays(list(fields))
        parts.append({"reading_points": arrays["reading_points"], "reference_points": arrays["reference_points"],
                      "aligning": aligning_transform(model.config, arrays), "xi": arrays["xi"]})
        references.append((dataset_reference(dataset), len(arrays["xi"])))
    joined = {name: np.concatenate([part[name] for part in parts]) for name in parts[0]}
    rows = evenly_spaced(len(joined["xi"]), max_pairs)
    prediction = mc_predictions(model, joined["reading_points"][rows], joined["reference_points"][rows],
                                joined["aligning"][rows], int(mc_samples), seed=seed)
    xi = joined["xi"][rows]
    cov = prediction["cov_aleatoric"] + prediction["cov_epistemic"]
    mean = prediction["mean_xi"]
    scale = fit_block_std_scale(xi, cov)
    scale_mean_corrected = fit_block_std_scale(xi, cov, mean)
    used = np.bincount(np.searchsorted(np.cumsum([count for _, count in references]), rows, side="right"),
                       minlength=len(references))
    data_sets = [{"path": reference["path"], "manifest_sha256": reference["manifest_sha256"],
                  "num_pairs": int(n)} for (reference, _), n in zip(references, used)]
    result = {
        "method": "maximum-likelihood variance scaling, one factor for translation and one for "
                  "rotation (dbicp_ros.covariance.calibration)",
        "std_scale": scale.tolist(),
        "std_scale_mean_corrected": scale_mean_corrected.tolist(),
        "data": data_sets[0] if len(data_sets) == 1 else {"paths": [d["path"] for d in data_sets],
                                                          "num_pairs": int(len(rows))},
        "mc_samples": int(mc_samples),
        "metrics_before": {"model": evaluate(xi, cov), "model-mean-corrected": evaluate(xi, cov, mean=mean)},
        "metrics_after": {"model": evaluate(xi, apply_std_scale(cov, scale)),
                          "model-mean-corrected": evaluate(xi, apply_std_scale(cov, scale_mean_corrected),
                                                           mean=mean)},
    }
    if len(data_sets) > 1:
        result["data_sets"] = data_sets
    return result


def export_checkpoint(checkpoint, out, manifest_path=None, note: str | None = None,
                      calibrate_on=None, calibration_mc_samples: int = 20,
                      calibration_max_pairs: int | None = None, dropout_start: str | None = None,
                      recipe: str | None = None) -> dict:
    """Export the network of `checkpoint` to `out` (.pt) via dbicp_ros.model.export_model,
    calibrated on `calibrate_on` when given (see the module docstring), recording both
    sha256 in the manifest at `manifest_path` (None: no manifest entry); returns a summary
    (paths, sha256, calibration factors).

    dropout_start: a stage of dbicp_ros.model.network.STAGES from which the exported
    network's MC dropout acts (None: where it acted in training). The weights are the
    checkpoint's; a later start makes the N passes cheaper (the stages before it run once,
    without dropout: their expected activations, since dropout scales the kept units by
    1 / (1 - p) in training), and changes the predicted covariance, so calibrate the export
    and measure it again. Recorded in notes.training.dropout_start_moved.

    recipe: the recipe that rebuilds the training data and the model, recorded in the
    metadata's compact training-data reference (`compact_training_data`)."""
    checkpoint = Path(checkpoint)
    state = load_checkpoint(checkpoint)
    config = NetworkConfig.from_dict(state["network_config"])
    moved = None
    if dropout_start is not None and dropout_start != config.dropout_start:
        try:
            moved = {"trained": config.dropout_start, "exported": dropout_start}
            config = config.replace(dropout_start=dropout_start)
        except ValueError as error:
            raise ConfigError(f"--dropout-start: {error}") from None
    if config.calibration_std_scale != (1.0,) * 6 or config.calibration_std_scale_mean_corrected != (1.0,) * 6:
        raise ModelError(f"{checkpoint}: its network carries a calibration already; export the "
                         "uncalibrated training checkpoint")
    model = network_from_weights(config, state["model_state"])
    calibration = None
    if calibrate_on is not None:
        calibration = fit_calibration(model, calibrate_on, state["icp_config"], calibration_mc_samples,
                                      calibration_max_pairs)
        model = network_from_weights(config.replace(
            calibration_std_scale=tuple(calibration["std_scale"]),
            calibration_std_scale_mean_corrected=tuple(calibration["std_scale_mean_corrected"])),
            model.state_dict())
    best_epoch = state["best"].get("epoch")
    record = next((r for r in state["history"] if r["epoch"] == best_epoch), None)
    if record is None and state["history"]:
        record = state["history"][-1]
    metrics = None
    if record is not None:
        metrics = {key: record.get(key) for key in ("epoch", "val", "val_aleatoric", "val_mean_corrected",
                                                      "val_covariance_parts", "val_num_pairs",
                                                      "val_mc_samples", "train_nll")}
    if calibration is not None:
        metrics = {**(metrics or {}), "calibration": calibration}
    notes = {"training": training_notes(state, checkpoint)}
    if moved is not None:
        notes["training"]["dropout_start_moved"] = moved
    if note:
        notes["text"] = note
    exported = export_model(model, out, icp_config=state["icp_config"],
                            initial_guess_strategy=state["initial_guess_strategy"],
                            training_manifest=compact_training_data(state["training_data"], recipe), metrics=metrics,
                            manifest_path=manifest_path, notes=notes)
    return {"model": str(exported.model_path), "metadata": str(exported.metadata_path),
            "sha256": exported.sha256, "manifest": str(manifest_path) if manifest_path else None,
            "config": exported.metadata["config_name"],
            "num_parameters": exported.metadata["num_parameters"],
            "val_nll": (metrics or {}).get("val", {}).get("nll") if metrics else None,
            "calibration_std_scale": None if calibration is None else calibration["std_scale"],
            "calibration_std_scale_mean_corrected":
                None if calibration is None else calibration["std_scale_mean_corrected"]}

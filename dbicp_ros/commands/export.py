"""`dbicp export`: a training checkpoint to a TorchScript model with its metadata and its
sha256 in the models manifest (dbicp_ros.model.export does the export).

    dbicp export --checkpoint runs/realtime/best.pt --out models/realtime.pt \
        --calibrate-on data/val
    # writes models/realtime.pt, models/realtime.json and updates models/manifest.json

--calibrate-on DIR fits the post-hoc covariance calibration (dbicp_ros/evaluation/
calibration.py: one standard-deviation factor for translation, one for rotation, maximum
likelihood) on that data set's MC-dropout predictions, for the covariance about T_hat and
for the mean-corrected residual, and bakes both into the exported network's config
(calibration_std_scale, calibration_std_scale_mean_corrected); the metadata records the
factors, the data set and its metrics before and after. Use validation data, never the
test set the model card reports.

The metadata records, besides what the model package writes (network config, input and
output scaling, dropout): the ICP settings and the initial-guess strategy of the training
data, the training and validation data sets (paths, manifest sha256, every shard's sha256),
the validation metrics of the checkpoint's epoch, and under notes.training the training
time, epochs, steps, hyper-parameters and the parent model of a fine-tuning.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "export", help="export a training checkpoint as a TorchScript model with metadata",
        description="Script the network of a training checkpoint, write NAME.pt and NAME.json "
                    "(metadata) and record both sha256 in the models manifest.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--checkpoint", required=True, metavar="PT",
                        help="training checkpoint (RUN_DIR/best.pt or RUN_DIR/last.pt)")
    parser.add_argument("--out", required=True, metavar="NAME.pt", help="model file to write")
    parser.add_argument("--manifest", default=None, metavar="JSON",
                        help="models manifest to update (None: manifest.json beside --out)")
    parser.add_argument("--no-manifest", action="store_true", help="do not write a manifest entry")
    parser.add_argument("--note", default=None, help="free text stored in the metadata notes")
    parser.add_argument("--calibrate-on", default=None, metavar="DIR",
                        help="ICP-error data set (validation, not test) to fit the covariance "
                             "calibration on (None: export uncalibrated)")
    parser.add_argument("--calibration-mc-samples", type=int, default=20, metavar="N",
                        help="MC-dropout samples per pair for the calibration fit")
    parser.add_argument("--calibration-max-pairs", type=int, default=None, metavar="N",
                        help="fit on N evenly spaced pairs (None: all)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        if args.threads is not None:
            if args.threads < 1:
                raise ValueError(f"--threads must be >= 1, got {args.threads}")
            import torch

            torch.set_num_threads(args.threads)
        summary = export_checkpoint(args.checkpoint, args.out,
                                    None if args.no_manifest else (args.manifest or _default_manifest(args.out)),
                                    note=args.note, calibrate_on=args.calibrate_on,
                                    calibration_mc_samples=args.calibration_mc_samples,
                                    calibration_max_pairs=args.calibration_max_pairs)
    except (ValueError, FileNotFoundError) as error:
        print(f"dbicp export: error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


def _default_manifest(out: str) -> Path:
    from dbicp_ros.model.export import DEFAULT_MANIFEST_NAME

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
        "parent_model": state["parent_model"],
        "package_version": state["package_version"],
        "torch_version": state["torch_version"],
    }
    last = checkpoint.parent / "last.pt"
    if last.is_file() and last.resolve() != checkpoint.resolve():
        from dbicp_ros.training.checkpoint import load_checkpoint

        final = load_checkpoint(last)
        notes["run_total"] = {"epochs": final["epoch"], "global_step": final["global_step"],
                              "training_seconds": final["elapsed_seconds"]}
    return notes


def fit_calibration(model, data_dir, icp_config: dict | None, mc_samples: int = 20,
                    max_pairs: int | None = None, seed: int = 0) -> dict:
    """Fit both calibrations of `model` (a CovarianceNet, uncalibrated) on the data set in
    `data_dir`: {"std_scale", "std_scale_mean_corrected" (6 floats each), "data" (folder,
    manifest sha256, pairs used), "mc_samples", "metrics_before", "metrics_after" (each with
    rows "model" and "model-mean-corrected", dbicp_ros.evaluation.metrics.evaluate)}.
    ValueError when the data set was built with other ICP settings than `icp_config`."""
    from dbicp_ros.dataset import load_dataset
    from dbicp_ros.evaluation.calibration import apply_std_scale, fit_block_std_scale
    from dbicp_ros.evaluation.metrics import evaluate
    from dbicp_ros.training.data import dataset_reference, evenly_spaced, icp_mismatch
    from dbicp_ros.training.predict import mc_predictions

    if int(mc_samples) != mc_samples or mc_samples < 1:
        raise ValueError(f"calibration MC samples must be >= 1, got {mc_samples}")
    if not Path(data_dir).exists():
        raise FileNotFoundError(f"--calibrate-on {data_dir}: no such data set folder")
    dataset = load_dataset(data_dir)
    if icp_config is not None:
        differing = icp_mismatch(icp_config, dataset.icp_config.to_dict())
        if differing:
            raise ValueError(f"--calibrate-on {data_dir} was built with other ICP settings than the "
                             f"model's training data (differing: {', '.join(differing)})")
    arrays = dataset.arrays(["xi", "T_hat", "reading_points", "reference_points"])
    rows = evenly_spaced(len(arrays["xi"]), max_pairs)
    prediction = mc_predictions(model, arrays["reading_points"][rows], arrays["reference_points"][rows],
                                arrays["T_hat"][rows], int(mc_samples), seed=seed)
    xi = arrays["xi"][rows]
    cov = prediction["cov_aleatoric"] + prediction["cov_epistemic"]
    mean = prediction["mean_xi"]
    scale = fit_block_std_scale(xi, cov)
    scale_mean_corrected = fit_block_std_scale(xi, cov, mean)
    reference = dataset_reference(dataset)
    return {
        "method": "maximum-likelihood variance scaling, one factor for translation and one for "
                  "rotation (dbicp_ros.evaluation.calibration)",
        "std_scale": scale.tolist(),
        "std_scale_mean_corrected": scale_mean_corrected.tolist(),
        "data": {"path": reference["path"], "manifest_sha256": reference["manifest_sha256"],
                 "num_pairs": int(len(rows))},
        "mc_samples": int(mc_samples),
        "metrics_before": {"model": evaluate(xi, cov), "model-mean-corrected": evaluate(xi, cov, mean=mean)},
        "metrics_after": {"model": evaluate(xi, apply_std_scale(cov, scale)),
                          "model-mean-corrected": evaluate(xi, apply_std_scale(cov, scale_mean_corrected),
                                                           mean=mean)},
    }


def export_checkpoint(checkpoint, out, manifest_path=None, note: str | None = None,
                      calibrate_on=None, calibration_mc_samples: int = 20,
                      calibration_max_pairs: int | None = None) -> dict:
    """Export the network of `checkpoint` to `out` (.pt) via dbicp_ros.model.export_model,
    calibrated on `calibrate_on` when given (see the module docstring); returns a summary
    (paths, sha256, calibration factors)."""
    from dbicp_ros.model import NetworkConfig, export_model, network_from_weights
    from dbicp_ros.training.checkpoint import load_checkpoint

    checkpoint = Path(checkpoint)
    state = load_checkpoint(checkpoint)
    config = NetworkConfig.from_dict(state["network_config"])
    if config.calibration_std_scale != (1.0,) * 6 or config.calibration_std_scale_mean_corrected != (1.0,) * 6:
        raise ValueError(f"{checkpoint}: its network carries a calibration already; export the "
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
    if note:
        notes["text"] = note
    exported = export_model(model, out, icp_config=state["icp_config"],
                            initial_guess_strategy=state["initial_guess_strategy"],
                            training_manifest=state["training_data"], metrics=metrics,
                            manifest_path=manifest_path, notes=notes)
    return {"model": str(exported.model_path), "metadata": str(exported.metadata_path),
            "sha256": exported.sha256, "manifest": str(manifest_path) if manifest_path else None,
            "config": exported.metadata["config_name"],
            "num_parameters": exported.metadata["num_parameters"],
            "val_nll": (metrics or {}).get("val", {}).get("nll") if metrics else None,
            "calibration_std_scale": None if calibration is None else calibration["std_scale"],
            "calibration_std_scale_mean_corrected":
                None if calibration is None else calibration["std_scale_mean_corrected"]}

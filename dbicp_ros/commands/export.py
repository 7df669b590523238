"""`dbicp export`: a training checkpoint to a TorchScript model with its metadata and its
sha256 in the models manifest (dbicp_ros.model.export does the export).

    dbicp export --checkpoint runs/realtime/best.pt --out models/realtime.pt
    # writes models/realtime.pt, models/realtime.json and updates models/manifest.json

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
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        summary = export_checkpoint(args.checkpoint, args.out,
                                    None if args.no_manifest else (args.manifest or _default_manifest(args.out)),
                                    note=args.note)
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


def export_checkpoint(checkpoint, out, manifest_path=None, note: str | None = None) -> dict:
    """Export the network of `checkpoint` to `out` (.pt) via dbicp_ros.model.export_model;
    returns a summary (paths, sha256)."""
    from dbicp_ros.model import build_model, export_model
    from dbicp_ros.training.checkpoint import load_checkpoint

    checkpoint = Path(checkpoint)
    state = load_checkpoint(checkpoint)
    model = build_model(state["network_config"])
    model.load_state_dict(state["model_state"])
    best_epoch = state["best"].get("epoch")
    record = next((r for r in state["history"] if r["epoch"] == best_epoch), None)
    if record is None and state["history"]:
        record = state["history"][-1]
    metrics = None
    if record is not None:
        metrics = {key: record.get(key) for key in ("epoch", "val", "val_aleatoric", "val_mean_corrected",
                                                      "val_covariance_parts", "val_num_pairs",
                                                      "val_mc_samples", "train_nll")}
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
            "val_nll": (metrics or {}).get("val", {}).get("nll") if metrics else None}

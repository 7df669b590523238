"""Calibration of a model's covariances by the size of each pair's motion: the registrations
of a data set split into bins of ICP's translation step |t(T_hat)| (m), and the single-pair
metrics (`dbicp_ros.evaluation.metrics.evaluate`: D_M, coverage, NLL) of each bin. Shows
whether a model's covariance grows with the motion as the errors do (issue 10: nuScenes'
2 Hz key frames step 1-4.8 m, a 10 Hz car 0-2.5 m). Prints JSON.

The model runs as its file (TorchScript, N MC-dropout passes, pair i seeded with i), reading
each pair through the transform its metadata names (T_hat or T_init), like `dbicp evaluate`
with --model-runtime file; the combined covariance (aleatoric + epistemic) is scored.

    .venv/bin/python scripts/calibration_by_motion.py MODEL DATA_DIR [--edges 0.5 1 2 4] [--mc-samples 20]
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from dbicp_ros.dataset import load_dataset
from dbicp_ros.evaluation.metrics import evaluate
from dbicp_ros.model import load_model
from dbicp_ros.model.network import INPUT_ALIGNMENTS, aligning_transform, input_alignment
from dbicp_ros.training.predict import mc_predictions


def motion_bins(steps: np.ndarray, edges: list[float]) -> list[tuple[str, np.ndarray]]:
    """(label, row indices) of each bin [edge_k, edge_k+1) of `steps` (m), the first from 0
    and the last open; empty bins left out."""
    bounds = [0.0] + sorted(edges) + [np.inf]
    bins = []
    for low, high in zip(bounds[:-1], bounds[1:]):
        rows = np.flatnonzero((steps >= low) & (steps < high))
        if rows.size:
            bins.append((f"{low:g}-{high:g} m", rows))
    return bins


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="exported model (models/NAME.pt, metadata beside it)")
    parser.add_argument("data", help="a `dbicp dataset` folder")
    parser.add_argument("--edges", type=float, nargs="+", default=[0.5, 1.0, 2.0, 4.0], metavar="M",
                        help="bin edges of the translation step |t(T_hat)|, metres")
    parser.add_argument("--mc-samples", type=int, default=20, help="MC-dropout passes N")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    module, metadata = load_model(args.model)
    alignment = INPUT_ALIGNMENTS[input_alignment(metadata["network_config"])]
    fields = ["reading_points", "reference_points", "xi", "T_hat"] + (["T_init"] if alignment == "T_init" else [])
    arrays = load_dataset(args.data).arrays(fields)
    prediction = mc_predictions(module, arrays["reading_points"], arrays["reference_points"],
                                aligning_transform(metadata["network_config"], arrays), args.mc_samples)
    cov = prediction["cov_aleatoric"] + prediction["cov_epistemic"]
    steps = np.linalg.norm(arrays["T_hat"][:, :3, 3], axis=1)
    rows = {"all": evaluate(arrays["xi"], cov)}
    for label, index in motion_bins(steps, args.edges):
        rows[label] = evaluate(arrays["xi"][index], cov[index])
        rows[label]["median_step_m"] = float(np.median(steps[index]))
        rows[label]["median_error_t_m"] = float(np.median(np.linalg.norm(arrays["xi"][index, :3], axis=1)))
        rows[label]["median_predicted_std_t_m"] = float(np.median(
            np.sqrt(np.trace(cov[index, :3, :3], axis1=1, axis2=2))))
    print(json.dumps({"model": args.model, "model_sha256": metadata["model_sha256"], "data": args.data,
                      "mc_samples": args.mc_samples, "alignment": alignment, "bins": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

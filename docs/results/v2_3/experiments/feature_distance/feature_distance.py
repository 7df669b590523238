"""How far held-out and real registrations lie from the training data in the network's own
features: the check behind model v2.3's epistemic ratio (issue 10; models/README.md).

The epistemic part of the shipped models (MC dropout from the regression layer) is smaller
on sensors the network never saw than in distribution. This script asks whether any
uncertainty read from the network could do better: it runs the network of `--model` with
dropout off (p = 0, every unit at its expected value: the mean network of MC dropout),
records per registration two vectors of the head,

- `pooled`: the max-pooled point features (64 channels for config `fast`), the input of the
  head's first fully connected layer;
- `last_hidden`: the input of the output layer (32 channels),

fits one Gaussian (mean, covariance + 1e-4 I) to each over the `--train` registrations and
reports, per `--set`, the squared Mahalanobis distance of its registrations (mean,
median), the share beyond the 95th and 99th percentile of the first set, and for each
`--compare A:B` the ratio of the mean distances and the AUROC of the distance as a detector
of A against B (Mann-Whitney U / (n_A n_B); 0.5 is chance). Spearman's rank correlation of
the distance with the registration's translation error (m) and with the normalised error
squared of the mean network's covariance (one pass, uncalibrated, xi about T_hat) says
whether a large distance marks the registrations whose covariance is too small.

Usage (WORK: the data sets of docs/results/v2_3/README.md, 30-neighbour chain):
  PYTHONPATH=. .venv/bin/python docs/results/v2_3/experiments/feature_distance/feature_distance.py \
    --model models/v2_3.pt --train WORK/v2old/train/* WORK/v2old/train2/* WORK/layouts/train/* \
    --set val=WORK/v2old/val test=WORK/v3/test ... --compare heldout:test ... --json OUT.json
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from scipy.stats import mannwhitneyu, spearmanr

from dbicp_ros.dataset import load_dataset
from dbicp_ros.evaluation.metrics import mahalanobis_squared
from dbicp_ros.model.network import INPUT_ALIGNMENTS, input_alignment, network_from_weights
from dbicp_ros.training.weights import load_network

VECTORS = ("pooled", "last_hidden")
BATCH = 16


def mean_network(model_path: str):
    """The network of `model_path` rebuilt with dropout p = 0, and the data set field its
    pair is aligned by (T_hat or T_init)."""
    trained = load_network(model_path, eager=True).model
    config = trained.config.replace(dropout_p=0.0)
    network = network_from_weights(config, trained.state_dict()).eval()
    return network, INPUT_ALIGNMENTS[input_alignment(config)]


def head_vectors(network, aligned_by: str, data_dir: str) -> dict[str, np.ndarray]:
    """Per registration of `data_dir`: the head's `pooled` and `last_hidden` vectors, the
    error xi (6,) and the mean network's covariance (6, 6) in metres and radians."""
    captured: dict[str, list[np.ndarray]] = {name: [] for name in VECTORS}
    hooks = [network.head.fc[0].linear.register_forward_hook(
                 lambda module, inputs, output: captured["pooled"].append(inputs[0].numpy().copy())),
             network.head.out.register_forward_hook(
                 lambda module, inputs, output: captured["last_hidden"].append(inputs[0].numpy().copy()))]
    arrays = load_dataset(data_dir).arrays(["xi", "reading_points", "reference_points", aligned_by])
    covariances = []
    try:
        with torch.no_grad():
            for start in range(0, len(arrays["xi"]), BATCH):
                rows = slice(start, start + BATCH)
                scaled = network.predict_scaled(
                    torch.from_numpy(arrays["reading_points"][rows]).float(),
                    torch.from_numpy(arrays["reference_points"][rows]).float(),
                    torch.from_numpy(arrays[aligned_by][rows]).float())
                covariances.append(network.to_physical(*scaled)[1].numpy())
    finally:
        for hook in hooks:
            hook.remove()
    vectors = {name: np.concatenate(parts).astype(np.float64) for name, parts in captured.items()}
    return {**vectors, "xi": arrays["xi"], "cov": np.concatenate(covariances)}


class GaussianFit:
    """One Gaussian over training vectors (N, C); `distance` gives squared Mahalanobis."""

    def __init__(self, vectors: np.ndarray):
        self.mean = vectors.mean(axis=0)
        self.precision = np.linalg.inv(np.cov(vectors.T) + 1e-4 * np.eye(vectors.shape[1]))

    def distance(self, vectors: np.ndarray) -> np.ndarray:
        offset = vectors - self.mean
        return np.einsum("ni,ij,nj->n", offset, self.precision, offset)


def auroc(positives: np.ndarray, negatives: np.ndarray) -> float:
    """Probability that a registration of `positives` lies farther than one of `negatives`."""
    return float(mannwhitneyu(positives, negatives).statistic / (len(positives) * len(negatives)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--train", nargs="+", required=True, help="training data set folders")
    parser.add_argument("--set", nargs="+", required=True, metavar="NAME=DIR",
                        help="evaluation sets; the first one's percentiles are the thresholds")
    parser.add_argument("--compare", nargs="*", default=[], metavar="A:B")
    parser.add_argument("--json", required=True)
    args = parser.parse_args()
    torch.set_num_threads(2)
    network, aligned_by = mean_network(args.model)
    training = [head_vectors(network, aligned_by, folder) for folder in args.train]
    fits = {name: GaussianFit(np.concatenate([part[name] for part in training])) for name in VECTORS}
    sets = dict(item.split("=", 1) for item in args.set)
    distances, rows = {}, {}
    for set_name, folder in sets.items():
        data = head_vectors(network, aligned_by, folder)
        nees = mahalanobis_squared(data["xi"], data["cov"])
        translation_error = np.linalg.norm(data["xi"][:, :3], axis=1)
        distances[set_name] = {name: fits[name].distance(data[name]) for name in VECTORS}
        rows[set_name] = {"num_registrations": int(len(data["xi"]))}
        for name in VECTORS:
            d = distances[set_name][name]
            rows[set_name][name] = {
                "mean": float(d.mean()), "median": float(np.median(d)),
                "spearman_translation_error": float(spearmanr(d, translation_error)[0]),
                "spearman_nees_mean_network": float(spearmanr(d, nees)[0])}
    first = next(iter(sets))
    for set_name in sets:
        for name in VECTORS:
            thresholds = np.quantile(distances[first][name], [0.95, 0.99])
            d = distances[set_name][name]
            rows[set_name][name]["share_beyond_q95_of_" + first] = float(np.mean(d > thresholds[0]))
            rows[set_name][name]["share_beyond_q99_of_" + first] = float(np.mean(d > thresholds[1]))
    comparisons = {}
    for item in args.compare:
        a, b = item.split(":")
        comparisons[item] = {name: {"mean_ratio": rows[a][name]["mean"] / rows[b][name]["mean"],
                                    "auroc": auroc(distances[a][name], distances[b][name])}
                             for name in VECTORS}
    result = {"model": args.model, "train": args.train,
              "num_train_registrations": int(sum(len(part["xi"]) for part in training)),
              "sets": rows, "comparisons": comparisons}
    Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    for item, by_vector in comparisons.items():
        print(item, " ".join(f"{name}: ratio {v['mean_ratio']:.2f} AUROC {v['auroc']:.3f}"
                             for name, v in by_vector.items()))


if __name__ == "__main__":
    main()

"""Fitting the failure model of the published covariance (covariance.outcome) on replays of
simulated drives: each pair's ICP statistics (per_pair.csv) and whether it failed (its
error above the threshold), pooled over replay folders; the fitted weights as the node's
`outcome.*` parameters, with how well they separate the failed pairs (AUROC). The failure
covariance's factors (`outcome.prior_spread_factor`, translation and rotation) are fitted by
maximum likelihood on the failed pairs' errors and the prior's spread at each of them
(pairs.npz `prior_spread`, written by replays with the outcome model on)."""
from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from dbicp_ros.covariance.outcome import FEATURE_NAMES, OutcomeFeatures, fit_failure_model, fit_spread_factors
from dbicp_ros.errors import InputError
from dbicp_ros.evaluation.replay_metrics import FAILURE_THRESHOLD, failed_pairs
from dbicp_ros.replay.outputs import COMPONENTS


def replay_features(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """(features (N, 3) as OutcomeFeatures.vector, xi (N, 6)) of the pairs of one replay
    folder registered in the odometry's chain. InputError for a folder that is not a replay
    with ground truth and the chain's statistics."""
    folder = Path(folder)
    try:
        meta = json.loads((folder / "metrics.json").read_text())["meta"]
        rows = list(csv.DictReader((folder / "per_pair.csv").open()))
    except (OSError, KeyError, ValueError) as error:
        raise InputError(f"{folder}: not a replay folder with metrics.json and per_pair.csv ({error})") from None
    if not rows or not rows[0].get("fitness_ratio") or not rows[0].get("xi_x"):
        raise InputError(f"{folder}: per_pair.csv has no ground truth or no chain statistics "
                         "(replay it with --init constant-velocity and ground truth)")
    max_distance = float(meta["parameters"]["icp.max_correspondence_distance"])
    features = np.stack([OutcomeFeatures(float(r["fitness_ratio"]), float(r["rmse_ratio"]),
                                         float(r["disagreement_m"]) / max_distance).vector() for r in rows])
    xi = np.array([[float(r[f"xi_{c}"]) for c in COMPONENTS] for r in rows])
    return features, xi


def replay_spreads(folder: Path) -> tuple[np.ndarray, np.ndarray, tuple[float, ...]] | None:
    """(xi (N, 6), the prior's spread at each pair (variances, N x 6), the replay's
    outcome.failure_floor_std) of one replay folder's pairs.npz, None when it holds no
    spreads (a replay with the outcome model off, or from before they were written)."""
    if not (Path(folder) / "pairs.npz").is_file():
        return None
    try:
        with np.load(Path(folder) / "pairs.npz") as arrays:
            if "prior_spread" not in arrays.files:
                return None
            xi, spreads = np.asarray(arrays["xi"], float), np.asarray(arrays["prior_spread"], float)
        meta = json.loads((Path(folder) / "metrics.json").read_text())["meta"]
        floor = tuple(float(v) for v in meta["parameters"]["outcome.failure_floor_std"])
    except (OSError, KeyError, ValueError) as error:
        raise InputError(f"{folder}: cannot read the prior's spreads from pairs.npz ({error})") from None
    if spreads.shape != xi.shape or not np.all(np.isfinite(spreads)):
        raise InputError(f"{folder}: pairs.npz prior_spread has shape {spreads.shape}, expected {xi.shape} "
                         "(finite variances per pair; replay it again)")
    return xi, spreads, floor


def fit_failure_spread(folders: Sequence[Path], threshold: tuple[float, float]) -> dict:
    """The failure covariance's factors (k_t, k_r) fitted on the failed pairs of `folders`
    that hold the prior's spreads: {"outcome.prior_spread_factor": [k_t, k_r] or None,
    "pairs": how many failed pairs the fit read, "reason" when it could not fit}."""
    errors, spreads, floors = [], [], set()
    for folder in folders:
        found = replay_spreads(folder)
        if found is None:
            continue
        xi, spread, floor = found
        failed = failed_pairs(xi, threshold)
        errors.append(xi[failed])
        spreads.append(spread[failed])
        floors.add(floor)
    if len(floors) > 1:
        raise InputError(f"the replays used different outcome.failure_floor_std ({sorted(floors)}): "
                         "the factors are fitted against one floor")
    count = int(sum(len(e) for e in errors))
    if count < 2:
        return {"outcome.prior_spread_factor": None, "pairs": count,
                "reason": "fewer than two failed pairs with the prior's spread (replay with outcome.enabled)"}
    k_t, k_r = fit_spread_factors(np.concatenate(errors), np.concatenate(spreads), floors.pop())
    return {"outcome.prior_spread_factor": [round(k_t, 4), round(k_r, 4)], "pairs": count}


def auroc(scores: np.ndarray, positive: np.ndarray) -> float | None:
    """Area under the ROC curve of `scores` for the `positive` labels (ties count half),
    None without both classes."""
    scores, positive = np.asarray(scores, float), np.asarray(positive, bool)
    if positive.all() or not positive.any():
        return None
    pos, neg = scores[positive], scores[~positive]
    greater = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(greater / (len(pos) * len(neg)))


def fit_outcome(folders: Sequence[Path], threshold: tuple[float, float] = FAILURE_THRESHOLD,
                l2: float = 1e-2) -> dict:
    """The failure model fitted on the pooled pairs of `folders`: {"parameters":
    {"outcome.bias", "outcome.weights", and "outcome.prior_spread_factor" where the replays
    hold the prior's spreads}, "failure_spread_fit" (fit_failure_spread), "features",
    "pairs", "failed", "auroc", per folder its pairs, failures and AUROC}. InputError when
    the pooled pairs hold no failure or no good pair."""
    per_folder, pooled_x, pooled_y = [], [], []
    for folder in folders:
        x, xi = replay_features(folder)
        y = failed_pairs(xi, threshold)
        per_folder.append((str(folder), x, y))
        pooled_x.append(x)
        pooled_y.append(y)
    x, y = np.concatenate(pooled_x), np.concatenate(pooled_y)
    try:
        bias, weights = fit_failure_model(x, y, l2=l2)
    except ValueError:
        raise InputError(f"the {len(y)} pairs hold {int(y.sum())} failures: fitting needs failed and good "
                         "pairs (simulate harder drives)") from None

    def score(features):
        return bias + features @ weights

    spread_fit = fit_failure_spread(folders, threshold)
    parameters = {"outcome.bias": round(bias, 4), "outcome.weights": [round(float(w), 4) for w in weights]}
    if spread_fit["outcome.prior_spread_factor"] is not None:
        parameters["outcome.prior_spread_factor"] = spread_fit["outcome.prior_spread_factor"]
    return {"parameters": parameters, "failure_spread_fit": spread_fit,
            "features": list(FEATURE_NAMES), "pairs": int(len(y)), "failed": int(y.sum()),
            "threshold_m": threshold[0], "threshold_deg": threshold[1], "auroc": auroc(score(x), y),
            "folders": [{"folder": f, "pairs": int(len(fy)), "failed": int(fy.sum()), "auroc": auroc(score(fx), fy)}
                        for f, fx, fy in per_folder]}

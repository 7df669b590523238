"""Monte-Carlo dropout predictions of a network over many registrations (validation during
training and `dbicp evaluate`).

Each pair goes through the network's own MC-dropout prediction, its `forward(reading,
reference, T_hat, num_samples, seed)` (CovarianceNet or an exported TorchScript module;
`dbicp_ros.model.inference.mc_dropout_predict` is the numpy front end of the same call),
with the tensors on the network's device. Pair i (in the order given) uses the seed
`seed + i`, so a prediction repeats exactly whatever else ran before; torch's global
generator is saved and restored around the whole loop, so validating does not change
the training's random stream.
"""
from __future__ import annotations

import numpy as np
import torch

from dbicp_ros.covariance.estimate import epistemic_shares
from dbicp_ros.training.progress import progress_bar


def network_device(model: torch.nn.Module) -> torch.device:
    """The device of the network's first parameter (CPU when it has none)."""
    for parameter in model.parameters():
        return parameter.device
    return torch.device("cpu")


def mc_predictions(model: torch.nn.Module, reading_points: np.ndarray, reference_points: np.ndarray,
                   T_hat: np.ndarray, num_samples: int, seed: int = 0, pair_ids=None,
                   progress: bool = False, description: str = "predict") -> dict[str, np.ndarray]:
    """MC-dropout prediction of every pair: reading_points (n, M, 3) and reference_points
    (n, K, 3) (sensor frames, metres), T_hat (n, 4, 4). Pair i is predicted with the seed
    `seed + pair_ids[i]` (pair_ids default 0..n-1; a validation split over processes passes
    each pair's global position, so the result does not depend on the split).

    Returns float64 arrays: mean_xi (n, 6), cov_aleatoric (n, 6, 6), cov_epistemic
    (n, 6, 6) of xi (metres, radians, [rho; phi]; calibrated as the network's forward
    returns them); the combined covariance is their sum. mean_corrected_rescale (6,): the
    network's factors r for the covariance of xi - mean_xi (cov * r r^T)."""
    if isinstance(num_samples, bool) or int(num_samples) != num_samples or num_samples < 1:
        raise ValueError(f"num_samples must be an integer >= 1, got {num_samples!r}")
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    count = len(T_hat)
    if len(reading_points) != count or len(reference_points) != count:
        raise ValueError(f"{len(reading_points)} reading clouds, {len(reference_points)} reference "
                         f"clouds and {count} T_hat: the counts must agree")
    pair_ids = np.arange(count) if pair_ids is None else np.asarray(pair_ids, dtype=np.int64)
    if pair_ids.shape != (count,):
        raise ValueError(f"pair_ids must have one entry per pair ({count}), got shape {pair_ids.shape}")
    device = network_device(model)
    mean_xi = np.empty((count, 6))
    cov_aleatoric = np.empty((count, 6, 6))
    cov_epistemic = np.empty((count, 6, 6))
    was_training = bool(model.training)
    devices = [device.index or 0] if device.type == "cuda" else []
    bar = progress_bar(count, progress, description, unit="pair")
    with torch.random.fork_rng(devices=devices), torch.no_grad():
        model.eval()
        try:
            for i in range(count):
                reading = torch.as_tensor(reading_points[i], dtype=torch.float32, device=device)
                reference = torch.as_tensor(reference_points[i], dtype=torch.float32, device=device)
                transform = torch.as_tensor(T_hat[i], dtype=torch.float64, device=device)
                mean, aleatoric, epistemic = model(reading, reference, transform, int(num_samples),
                                                   int(seed) + int(pair_ids[i]))
                mean_xi[i] = mean.double().cpu().numpy()
                cov_aleatoric[i] = aleatoric.double().cpu().numpy()
                cov_epistemic[i] = epistemic.double().cpu().numpy()
                bar.update(1)
        finally:
            model.train(was_training)
            bar.close()
    return {"mean_xi": mean_xi, "cov_aleatoric": cov_aleatoric, "cov_epistemic": cov_epistemic,
            "mean_corrected_rescale": model.mean_corrected_rescale().double().cpu().numpy()}


def covariance_parts_summary(prediction: dict[str, np.ndarray], rows: np.ndarray | None = None) -> dict:
    """Mean traces of the aleatoric and epistemic covariances (translation block in m^2,
    rotation block in rad^2) and the epistemic share of the combined trace, over `rows`
    (default: all pairs)."""
    select = slice(None) if rows is None else rows
    shares = epistemic_shares(prediction["cov_aleatoric"][select], prediction["cov_epistemic"][select])
    out = {}
    for column, (part, block) in enumerate((("t", slice(0, 3)), ("r", slice(3, 6)))):
        aleatoric = np.trace(prediction["cov_aleatoric"][select][:, block, block], axis1=1, axis2=2)
        epistemic = np.trace(prediction["cov_epistemic"][select][:, block, block], axis1=1, axis2=2)
        out[f"trace_aleatoric_{part}"] = float(np.mean(aleatoric))
        out[f"trace_epistemic_{part}"] = float(np.mean(epistemic))
        out[f"epistemic_share_{part}"] = float(np.mean(shares[:, column]))
    return out

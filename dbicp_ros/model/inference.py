"""Monte-Carlo dropout inference: N stochastic passes combined into the paper's covariance.

With dropout kept on, N passes give means mu_n and covariances Sigma_n of `xi` (metres and
radians, [rho; phi], right perturbation of T_hat in the reading frame); the total
covariance is the epistemic spread of the means (1/N) plus the mean aleatoric covariance
(docs/architecture.md). `combine_mc_samples` is the one implementation of this formula;
the network's TorchScript `forward` calls it too.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from dbicp_ros import se3


def combine_mc_samples(mu: Tensor, cov: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """(mean_xi (6,), cov_aleatoric (6, 6), cov_epistemic (6, 6)) from the N sampled means
    mu (N, 6) and covariances cov (N, 6, 6); see the module docstring."""
    if mu.dim() != 2 or mu.shape[1] != 6 or mu.shape[0] < 1:
        raise ValueError("mu must be (N, 6) with N >= 1, got " + str(mu.shape))
    if cov.dim() != 3 or cov.shape[0] != mu.shape[0] or cov.shape[1] != 6 or cov.shape[2] != 6:
        raise ValueError("cov must be (N, 6, 6) matching mu, got " + str(cov.shape))
    mean_xi = mu.mean(dim=0)
    deviation = mu - mean_xi
    cov_epistemic = deviation.t() @ deviation / float(mu.shape[0])
    cov_aleatoric = cov.mean(dim=0)
    return mean_xi, cov_aleatoric, cov_epistemic


@dataclass(frozen=True)
class MCDropoutPrediction:
    """The network's prediction for one registered pair (float64 numpy, metres and radians,
    covariances of xi in [rho; phi] order).

    mean_xi (6,), cov_aleatoric (6, 6), cov_epistemic (6, 6), cov_total (6, 6) = sum of both,
    num_samples N."""

    mean_xi: np.ndarray
    cov_aleatoric: np.ndarray
    cov_epistemic: np.ndarray
    cov_total: np.ndarray
    num_samples: int


def mc_dropout_predict(model, reading_points, reference_points, T_hat, num_samples: int = 20,
                       seed: Optional[int] = None) -> MCDropoutPrediction:
    """Run N Monte-Carlo dropout passes of `model` on one registered pair.

    Args:
        model: a `CovarianceNet` or the TorchScript module `model_file.load_model` returns
            (anything with its `forward(reading, reference, T_hat, num_samples, seed)`).
            It runs in eval mode (BatchNorm running statistics; dropout stays on anyway);
            its train/eval flag is restored afterwards.
        reading_points: (N, 3) the reading cloud (scan i+1) in its sensor frame, metres, as
            `RegistrationResult.reading_points`.
        reference_points: (M, 3) the reference cloud (scan i), its sensor frame, metres.
        T_hat: (4, 4) the ICP estimate mapping reading points into the reference frame.
        num_samples: N >= 1 stochastic passes (N = 1 gives a zero epistemic part).
        seed: when given, torch's global generator is seeded with it first, so the same
            seed repeats the same dropout masks.

    Returns:
        MCDropoutPrediction with the paper's combined covariance.

    Raises:
        ValueError on malformed clouds, T_hat or num_samples.
    """
    reading = _as_cloud(reading_points, "reading_points")
    reference = _as_cloud(reference_points, "reference_points")
    transform = _as_transform(T_hat)
    if isinstance(num_samples, bool) or not isinstance(num_samples, (int, np.integer)) or num_samples < 1:
        raise ValueError(f"num_samples must be an integer >= 1, got {num_samples!r}")
    if seed is not None and (not isinstance(seed, (int, np.integer)) or seed < 0):
        raise ValueError(f"seed must be a non-negative integer or None, got {seed!r}")
    was_training = bool(model.training)
    if was_training:  # (switching walks every submodule, so only when needed)
        model.eval()
    try:
        with torch.no_grad():
            mean_xi, cov_aleatoric, cov_epistemic = model(
                torch.from_numpy(reading), torch.from_numpy(reference), torch.from_numpy(transform),
                int(num_samples), -1 if seed is None else int(seed))
    finally:
        if was_training:
            model.train(True)
    mean_np = mean_xi.double().numpy()
    aleatoric_np = cov_aleatoric.double().numpy()
    epistemic_np = cov_epistemic.double().numpy()
    return MCDropoutPrediction(mean_xi=mean_np, cov_aleatoric=aleatoric_np,
                               cov_epistemic=epistemic_np, cov_total=aleatoric_np + epistemic_np,
                               num_samples=int(num_samples))


def _as_cloud(points, name: str) -> np.ndarray:
    if isinstance(points, torch.Tensor):
        points = points.detach().cpu().numpy()
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {array.shape}")
    if not np.issubdtype(array.dtype, np.floating):
        raise ValueError(f"{name} must be floating point, got dtype {array.dtype}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains non-finite coordinates")
    return np.ascontiguousarray(array, dtype=np.float32)


def _as_transform(T_hat) -> np.ndarray:
    if isinstance(T_hat, torch.Tensor):
        T_hat = T_hat.detach().cpu().numpy()
    if np.shape(T_hat) != (4, 4):
        raise ValueError(f"T_hat must have shape (4, 4), got {np.shape(T_hat)}")
    return np.ascontiguousarray(se3.check_transform(T_hat, "T_hat"))

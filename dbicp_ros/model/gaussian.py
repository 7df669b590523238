"""The LDL parameterisation of a 6x6 covariance and the Gaussian negative log-likelihood.

A covariance of `xi` (6,) is written `Sigma = L D L^T` with `L` unit lower-triangular and
`D = diag(exp(log_d))`, which is symmetric positive definite for any real parameters (Liu et
al. 2018, as in the paper). The 15 strictly-lower entries of `L` are stored in the row-major
order of `torch.tril_indices(6, 6, offset=-1)`: (1,0), (2,0), (2,1), (3,0), ... (5,4).

Everything here is batched over leading dimensions and differentiable; units are whatever
the caller's `xi` uses (the network works in scaled units, see `network.py`).
"""
from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

DIM = 6
NUM_LOWER = DIM * (DIM - 1) // 2  # 15
NUM_GAUSSIAN_PARAMS = DIM + NUM_LOWER + DIM  # 27: mean, strictly-lower L, log-diagonal D


def soft_clamp(x: Tensor, low: float, high: float) -> Tensor:
    """Smoothly bound `x` to the open interval (low, high).

    Identity (to within softplus curvature) well inside the interval, saturating
    smoothly at both ends, so the gradient is never exactly zero (a hard clamp would
    freeze a unit that leaves the range)."""
    if not high > low:
        raise ValueError("soft_clamp needs high > low, got low=" + str(low) + ", high=" + str(high))
    above_low = low + torch.nn.functional.softplus(x - low)
    return high - torch.nn.functional.softplus(high - above_low)


def unit_lower_triangular(l_lower: Tensor) -> Tensor:
    """Unit lower-triangular L (..., 6, 6) from its 15 strictly-lower entries (..., 15)."""
    # Literal 6 and 15 (DIM, NUM_LOWER) throughout: TorchScript cannot read module globals.
    if l_lower.dim() == 0 or l_lower.shape[-1] != 15:
        raise ValueError("l_lower must end in 15 entries, got shape " + str(l_lower.shape))
    rows, cols = _lower_indices(l_lower.device)
    lead = list(l_lower.shape[:-1])
    L = torch.zeros(lead + [36], dtype=l_lower.dtype, device=l_lower.device)
    L = L.index_copy(-1, rows * 6 + cols, l_lower)
    eye = torch.eye(6, dtype=l_lower.dtype, device=l_lower.device)
    return L.reshape(lead + [6, 6]) + eye


def ldl_to_covariance(l_lower: Tensor, log_d: Tensor) -> Tensor:
    """Sigma = L diag(exp(log_d)) L^T, shape (..., 6, 6), symmetric positive definite."""
    if log_d.dim() == 0 or log_d.shape[-1] != 6:
        raise ValueError("log_d must end in 6 entries, got shape " + str(log_d.shape))
    L = unit_lower_triangular(l_lower)
    cov = (L * torch.exp(log_d).unsqueeze(-2)) @ L.transpose(-1, -2)
    return 0.5 * (cov + cov.transpose(-1, -2))


def covariance_to_ldl(cov: Tensor) -> Tuple[Tensor, Tensor]:
    """Inverse of `ldl_to_covariance`: (l_lower (..., 15), log_d (..., 6)).

    From the Cholesky factor C = L diag(sqrt(d)): d = diag(C)^2, L = C / diag(C) column-wise.
    Raises ValueError when `cov` is not symmetric positive definite."""
    if cov.dim() < 2 or cov.shape[-1] != 6 or cov.shape[-2] != 6:
        raise ValueError("cov must end in (6, 6), got shape " + str(cov.shape))
    chol, info = torch.linalg.cholesky_ex(0.5 * (cov + cov.transpose(-1, -2)))
    if bool((info != 0).any()):
        raise ValueError("covariance_to_ldl: covariance is not symmetric positive definite")
    diag = torch.diagonal(chol, dim1=-2, dim2=-1)
    L = chol / diag.unsqueeze(-2)
    rows, cols = _lower_indices(cov.device)
    lead = list(cov.shape[:-2])
    l_lower = L.reshape(lead + [36]).index_select(-1, rows * 6 + cols)
    return l_lower, 2.0 * torch.log(diag)


def gaussian_nll_ldl(x: Tensor, mean: Tensor, l_lower: Tensor, log_d: Tensor) -> Tensor:
    """Negative log-likelihood of `x` under N(mean, L D L^T), per sample (...,), nats.

    0.5 (x-mean)^T Sigma^-1 (x-mean) + 0.5 log det Sigma + 3 log(2 pi), with
    Sigma^-1 = L^-T D^-1 L^-1 applied by one unit-triangular solve (no explicit inverse)
    and log det Sigma = sum(log_d) (det L = 1)."""
    if x.dim() == 0 or mean.dim() == 0 or x.shape[-1] != 6 or mean.shape[-1] != 6:
        raise ValueError("x and mean must end in 6 entries, got " + str(x.shape) + " and " + str(mean.shape))
    L = unit_lower_triangular(l_lower)
    residual = (x - mean).unsqueeze(-1)
    z = torch.linalg.solve_triangular(L, residual, upper=False, unitriangular=True).squeeze(-1)
    mahalanobis_sq = (z * z * torch.exp(-log_d)).sum(-1)
    return 0.5 * mahalanobis_sq + 0.5 * log_d.sum(-1) + 3.0 * 1.8378770664093453  # log(2 pi)


def _lower_indices(device: torch.device) -> Tuple[Tensor, Tensor]:
    idx = torch.tril_indices(6, 6, offset=-1, device=device)
    return idx[0], idx[1]

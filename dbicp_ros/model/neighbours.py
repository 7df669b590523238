"""Sampling and neighbour search for the point network, in plain torch ops.

Clouds are batched `(B, N, 3)` float tensors in metres; indices are int64 positions into
the searched cloud along dimension 1. Nothing here is learned or random, so the network
computes the indices once per pair and reuses them for every Monte-Carlo dropout sample.
Sampling keeps a fixed-seed random subset per level (coarse levels are subsets of finer
ones); `ball_query` gives the `nsample` nearest points within `radius`, `nearest_centre`
the cheaper partition grouping. Details: docs/architecture.md.
"""
from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor


def fixed_permutation(max_points: int, seed: int) -> Tensor:
    """A random permutation of 0..max_points-1 (int64), the same for the same seed."""
    if max_points < 1:
        raise ValueError(f"max_points must be positive, got {max_points}")
    generator = torch.Generator().manual_seed(int(seed))
    return torch.randperm(max_points, generator=generator)


def sample_order(permutation: Tensor, n: int) -> Tensor:
    """Visiting order (n,) int64 of a cloud of n points: the entries of `permutation`
    below n, in the permutation's order (a fixed pseudo-random ordering of 0..n-1)."""
    if n > permutation.shape[0]:
        raise ValueError("cloud has " + str(n) + " points, more than the sampler's max_points "
                         + str(permutation.shape[0]))
    return permutation[permutation < n]


def transform_points(points: Tensor, T: Tensor) -> Tensor:
    """Apply the homogeneous transforms T (B, 4, 4) to points (B, N, 3): R p + t."""
    R = T[:, :3, :3]
    t = T[:, :3, 3]
    return points @ R.transpose(1, 2) + t.unsqueeze(1)


def inverse_transform_points(points: Tensor, T: Tensor) -> Tensor:
    """Apply T^-1 for rigid T (B, 4, 4) to points (B, N, 3): R^T (p - t)."""
    R = T[:, :3, :3]
    t = T[:, :3, 3]
    return (points - t.unsqueeze(1)) @ R


def knn(centres: Tensor, points: Tensor, k: int) -> Tuple[Tensor, Tensor]:
    """The k nearest points of each centre: (indices (B, S, k'), distances (B, S, k') in
    metres), nearest first, k' = min(k, N)."""
    distances = torch.cdist(centres, points)
    k_eff = min(k, points.shape[1])
    values, indices = distances.topk(k_eff, dim=-1, largest=False, sorted=True)
    return indices, values


def ball_query(centres: Tensor, points: Tensor, radius: float, nsample: int) -> Tensor:
    """Indices (B, S, K) of up to `nsample` nearest points within `radius` metres of each
    centre, K = min(nsample, N); empty slots repeat the nearest point."""
    indices, distances = knn(centres, points, nsample)
    outside = distances > radius
    return torch.where(outside, indices[:, :, :1].expand_as(indices), indices)


def nearest_centre(points: Tensor, centres: Tensor) -> Tensor:
    """Index (B, N) of the nearest centre of every point: a partition of the points into
    the Voronoi cells of the centres."""
    return torch.cdist(points, centres).min(dim=-1)[1]


def inverse_distance_weights(centres: Tensor, points: Tensor, k: int) -> Tuple[Tensor, Tensor]:
    """The k nearest points of each centre and their normalised inverse-distance weights,
    (indices (B, S, k'), weights (B, S, k')), for feature interpolation (FlowNet3D's
    feature propagation uses k = 3)."""
    indices, distances = knn(centres, points, k)
    inv = 1.0 / (distances + 1e-8)
    return indices, inv / inv.sum(-1, keepdim=True)


def gather(features: Tensor, indices: Tensor) -> Tensor:
    """Rows of features (B, N, C) at indices (B, ...) -> (B, ..., C)."""
    batch, num_points, channels = features.shape[0], features.shape[1], features.shape[2]
    offsets = torch.arange(batch, device=indices.device).view([batch] + [1] * (indices.dim() - 1))
    flat = (indices + offsets * num_points).reshape(-1)
    rows = features.reshape(batch * num_points, channels).index_select(0, flat)
    return rows.view(list(indices.shape) + [channels])

"""Scan preprocessing for ICP: range crop, seeded random sampling, normals at the samples.

All in the sensor frame of the scan, metres. The normals of the samples come from their
nearest neighbours in the FULL cropped cloud (paper: "normals ... using the 10 nearest
points before subsampling"), but are computed only at the samples: the result is the one
of estimating normals everywhere and then sampling, for a small part of the work. The
neighbour search is exact, with pykdtree on float32 coordinates, the fastest exact search
of those compared (see docs/benchmarks.md and docs/architecture.md).
"""
from __future__ import annotations

import numpy as np
from pykdtree.kdtree import KDTree

# A sample's normal is dropped when its neighbourhood is (nearly) collinear or a single point:
# the middle eigenvalue of its covariance is below this fraction of the largest (a
# neighbourhood 1000 times longer than wide). The closed-form eigenvalues are accurate to
# about 1e-8 of the largest near repeated eigenvalues, well below this.
DEGENERATE_NEIGHBOURHOOD = 1e-6
# Leaf size of the full-cloud k-d tree (points): 32 minimised build + 10-NN query time.
KDTREE_LEAFSIZE = 32


def crop_indices(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    """Indices (K,) of the points whose distance to the sensor origin lies in
    [min_range, max_range] (metres), in their original order.

    points: (N, 3) float64, sensor frame."""
    range2 = np.square(points) @ np.ones(3)
    return np.flatnonzero((range2 >= min_range * min_range) & (range2 <= max_range * max_range))


def sample_indices(count: int, num_samples: int, rng: np.random.Generator) -> np.ndarray:
    """`num_samples` distinct indices of range(count), drawn uniformly without replacement
    and sorted; all of range(count) when count <= num_samples (no draw is made then)."""
    if count <= num_samples:
        return np.arange(count)
    return np.sort(rng.choice(count, size=num_samples, replace=False))


class NeighbourTree:
    """The exact nearest-neighbour search over one cloud (N, 3) [m]: a pykdtree k-d tree on
    its float32 coordinates (KDTREE_LEAFSIZE-point leaves). Building it is the expensive part
    of the normals; it does not depend on the sampling, so it can be built ahead (the replay
    builds the next scan's while the current one registers). Attributes: points32 (N, 3)
    float32, tree."""

    def __init__(self, cloud: np.ndarray):
        self.points32 = np.ascontiguousarray(cloud, dtype=np.float32)
        self.tree = KDTree(self.points32, leafsize=KDTREE_LEAFSIZE)

    def __len__(self) -> int:
        return len(self.points32)


def neighbourhoods(cloud: np.ndarray, query_indices: np.ndarray, k: int,
                   max_radius: float = np.inf, tree: NeighbourTree | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest points of `cloud` (N, 3) to each `cloud[query_indices]`, the point
    itself included (it comes first, at distance 0). `tree`: the NeighbourTree of this
    cloud if already built (built here otherwise; the result is the same).

    Returns (indices (M, k) into cloud, valid (M, k) bool): a neighbour farther than
    `max_radius` (metres) is invalid and its index is set to the query itself."""
    if tree is None:
        tree = NeighbourTree(cloud)
    elif len(tree) != len(cloud):
        raise ValueError(f"the neighbour tree holds {len(tree)} points, the cloud {len(cloud)}")
    upper = None if not np.isfinite(max_radius) else float(max_radius)
    distances, indices = tree.tree.query(tree.points32[query_indices], k=k, distance_upper_bound=upper)
    indices = indices.astype(np.int64, copy=False)
    valid = np.isfinite(distances) & (indices < len(cloud))
    if not valid.all():
        indices = np.where(valid, indices, query_indices[:, None])
    return indices, valid


def normals_from_neighbourhoods(neighbours: np.ndarray, valid: np.ndarray | None = None
                                ) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals of point neighbourhoods: the eigenvector of the smallest eigenvalue of
    each neighbourhood's covariance (closed-form 3x3 symmetric eigen-solution).

    neighbours: (M, k, 3) points [m]; valid: optional (M, k) mask of the points to use.
    Returns (normals (M, 3), ok (M,) bool); ok is False where fewer than 3 points are valid
    or the neighbourhood is degenerate (collinear or a single point), and those normals are
    zero. The sign of a normal is arbitrary here (see `orient_towards_origin`)."""
    if valid is None:
        count = np.full(len(neighbours), neighbours.shape[1], dtype=float)
        mean = neighbours.mean(axis=1, keepdims=True)
        centred = neighbours - mean
    else:
        weight = valid.astype(float)[:, :, None]
        count = weight.sum(axis=1)[:, 0]
        mean = (neighbours * weight).sum(axis=1, keepdims=True) / np.maximum(count, 1.0)[:, None, None]
        centred = (neighbours - mean) * weight
    cov = np.matmul(centred.transpose(0, 2, 1), centred) / np.maximum(count, 1.0)[:, None, None]
    normals, ok = smallest_eigenvectors(cov)
    if valid is not None:
        ok &= count >= 3
    normals[~ok] = 0.0
    return normals, ok


def smallest_eigenvectors(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit eigenvectors of the smallest eigenvalue of symmetric 3x3 matrices (M, 3, 3).

    Eigenvalues by the trigonometric solution of the characteristic cubic; the eigenvector
    is the largest cross product of two rows of (C - lambda_min I). Returns (vectors (M, 3),
    ok (M,)), ok False for degenerate matrices (see DEGENERATE_NEIGHBOURHOOD)."""
    a00, a11, a22 = cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2]
    a01, a02, a12 = cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = (b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0
    p = np.sqrt(p2)
    safe_p = np.where(p > 0.0, p, 1.0)
    # det(B) / 2 with B = (C - q I) / p.
    det_b = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02)
             + a02 * (a01 * a12 - b11 * a02)) / (safe_p ** 3)
    angle = np.arccos(np.clip(0.5 * det_b, -1.0, 1.0)) / 3.0
    lambda_max = q + 2.0 * p * np.cos(angle)
    lambda_min = q + 2.0 * p * np.cos(angle + 2.0 * np.pi / 3.0)
    lambda_mid = 3.0 * q - lambda_max - lambda_min
    shifted = cov - lambda_min[:, None, None] * np.eye(3)
    r0, r1, r2 = shifted[:, 0], shifted[:, 1], shifted[:, 2]
    crosses = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)], axis=1)
    norms2 = np.einsum("mij,mij->mi", crosses, crosses)
    best = np.argmax(norms2, axis=1)
    rows = np.arange(len(cov))
    vectors = crosses[rows, best]
    best_norm = np.sqrt(norms2[rows, best])
    ok = (p > 0.0) & (lambda_mid > DEGENERATE_NEIGHBOURHOOD * lambda_max) & (best_norm > 0.0)
    vectors = vectors / np.where(ok, best_norm, 1.0)[:, None]
    return vectors, ok


def orient_towards_origin(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Normals (M, 3) flipped where needed so that each faces the sensor origin
    (n . p <= 0): a deterministic sign; point-to-plane ICP does not depend on it."""
    flip = np.einsum("ij,ij->i", points, normals) > 0.0
    return np.where(flip[:, None], -normals, normals)

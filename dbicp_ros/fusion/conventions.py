"""Between the project's registration tangent and GTSAM's Pose3 tangent.

Ours (docs/architecture.md): xi = log(T_hat^-1 T)^vee ordered [rho; phi] (translation, then
rotation; metres, radians), a perturbation on the right, T = T_hat exp(xi^).

GTSAM's Pose3: the same exponential map and the same right perturbation
(`Pose3.retract(d) = T * Expmap(d)`, `localCoordinates(T) = Logmap(T_hat^-1 T)`), but its
tangent is ordered [omega; v] (rotation, then translation). A BetweenFactorPose3 between
X_ref and X_read with measurement T_hat has the error Logmap(T_hat^-1 X_ref^-1 X_read), our
xi reordered; its noise model therefore takes P cov P^T, with P the permutation that swaps
the two 3-blocks. The same P maps GTSAM's marginal covariances (about the estimate, right
perturbation) back to [rho; phi]. P is its own inverse.
"""
from __future__ import annotations

import numpy as np

# index permutation [rho; phi] <-> [omega; v]; applying it twice is the identity
SWAP_BLOCKS = np.array([3, 4, 5, 0, 1, 2])


def to_gtsam_tangent(xi) -> np.ndarray:
    """[rho; phi] (..., 6) -> GTSAM's [omega; v] (..., 6)."""
    return np.asarray(xi, dtype=float)[..., SWAP_BLOCKS]


def from_gtsam_tangent(d) -> np.ndarray:
    """GTSAM's [omega; v] (..., 6) -> [rho; phi] (..., 6)."""
    return np.asarray(d, dtype=float)[..., SWAP_BLOCKS]


def to_gtsam_covariance(cov) -> np.ndarray:
    """Covariance of [rho; phi] (..., 6, 6) -> covariance of GTSAM's [omega; v] (..., 6, 6)."""
    cov = np.asarray(cov, dtype=float)
    return cov[..., SWAP_BLOCKS, :][..., :, SWAP_BLOCKS]


def from_gtsam_covariance(cov) -> np.ndarray:
    """Covariance of GTSAM's [omega; v] (..., 6, 6) -> covariance of [rho; phi] (..., 6, 6)."""
    return to_gtsam_covariance(cov)


def pose3(T):
    """gtsam.Pose3 of a 4x4 pose."""
    import gtsam

    return gtsam.Pose3(np.asarray(T, dtype=float))


def gtsam_version() -> str:
    """The installed GTSAM's version (its PyPI distribution)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("gtsam")
    except PackageNotFoundError:  # a build from source without distribution metadata
        return "unknown"

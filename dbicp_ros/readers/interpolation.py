"""Interpolation of stamped poses to other stamps.

Between two ground-truth poses the translation is interpolated linearly and the rotation by
slerp (constant angular velocity about a fixed axis). This is exact for a motion with
constant linear and constant angular velocity expressed in the fixed frame, and within
O(dt^2) of a constant body twist.
"""
from __future__ import annotations

import logging

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from dbicp_ros.errors import InputError

LOGGER = logging.getLogger(__name__)

STAMP_TOLERANCE_S = 1e-6
"""A query this close (seconds) outside the ground-truth time range snaps to its end."""


def sorted_stamped_poses(stamps: np.ndarray, poses: np.ndarray, source: str
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Stamped poses sorted by stamp, exact duplicate stamps removed (the first is kept).

    Raises ValueError for mismatched shapes, non-finite values, or duplicate stamps with
    different poses."""
    stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or poses.shape[0] != stamps.size:
        raise InputError(f"{source}: expected (M,) stamps and (M,4,4) poses, got "
                         f"{stamps.shape} and {poses.shape}")
    if stamps.size == 0:
        raise InputError(f"{source}: no ground-truth poses")
    if not (np.all(np.isfinite(stamps)) and np.all(np.isfinite(poses))):
        raise InputError(f"{source}: ground truth contains non-finite stamps or poses")
    order = np.argsort(stamps, kind="stable")
    stamps, poses = stamps[order], poses[order]
    duplicate = np.concatenate([[False], np.diff(stamps) == 0.0])
    if np.any(duplicate):
        idx = np.flatnonzero(duplicate)
        if not np.allclose(poses[idx], poses[idx - 1], atol=1e-9):
            raise InputError(f"{source}: {idx.size} ground-truth stamps repeat with different "
                             f"poses (first at t = {stamps[idx[0]]:.9f} s)")
        LOGGER.warning("%s: dropped %d repeated ground-truth stamps", source, idx.size)
        stamps, poses = stamps[~duplicate], poses[~duplicate]
    return stamps, poses


def interpolate_poses(stamps_gt: np.ndarray, poses_gt: np.ndarray, stamps: np.ndarray,
                      tolerance: float = STAMP_TOLERANCE_S) -> tuple[np.ndarray, np.ndarray]:
    """Poses at `stamps` from poses at `stamps_gt` (strictly increasing, seconds).

    Returns (poses (K,4,4) float64, inside (K,) bool). Queries outside
    [stamps_gt[0] - tolerance, stamps_gt[-1] + tolerance] are not extrapolated: their pose is
    NaN and inside is False. The frames are those of `poses_gt` (T_world_body)."""
    stamps_gt = np.asarray(stamps_gt, dtype=np.float64).reshape(-1)
    poses_gt = np.asarray(poses_gt, dtype=np.float64)
    stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
    if poses_gt.shape != (stamps_gt.size, 4, 4) or stamps_gt.size == 0:
        raise InputError(f"interpolate_poses: expected (M,) stamps and (M,4,4) poses, got "
                         f"{stamps_gt.shape} and {poses_gt.shape}")
    if np.any(np.diff(stamps_gt) <= 0.0):
        raise InputError("interpolate_poses: ground-truth stamps must be strictly increasing")
    # Work relative to the first stamp so that epoch-sized stamps keep their resolution.
    t0 = stamps_gt[0]
    t_gt = stamps_gt - t0
    t = stamps - t0
    inside = (t >= -tolerance) & (t <= t_gt[-1] + tolerance)
    out = np.full((stamps.size, 4, 4), np.nan)
    if not np.any(inside):
        return out, inside
    t_in = np.clip(t[inside], 0.0, t_gt[-1])
    result = np.zeros((t_in.size, 4, 4))
    result[:, 3, 3] = 1.0
    if t_gt.size == 1:
        result[:] = poses_gt[0]
    else:
        upper = np.clip(np.searchsorted(t_gt, t_in, side="right"), 1, t_gt.size - 1)
        lower = upper - 1
        alpha = (t_in - t_gt[lower]) / (t_gt[upper] - t_gt[lower])
        p_lower, p_upper = poses_gt[lower, :3, 3], poses_gt[upper, :3, 3]
        result[:, :3, 3] = p_lower + alpha[:, None] * (p_upper - p_lower)
        slerp = Slerp(t_gt, Rotation.from_matrix(poses_gt[:, :3, :3]))
        result[:, :3, :3] = slerp(t_in).as_matrix()
    out[inside] = result
    return out, inside

"""Ground truth for a ScanSequence: per-scan poses, stamped poses interpolated to the scan
stamps, and the pose files (TUM, KITTI) loadable alongside any source.

Frames: ground-truth poses are T_world_gt (the pose of some body "gt" in a fixed frame).
When that body is not the LiDAR (e.g. a base_link trajectory), pass the fixed extrinsic
T_gtframe_lidar (4x4, maps LiDAR points into the gt body frame); the sequence then holds
T_world_lidar = T_world_gt @ T_gtframe_lidar.

Scans outside the ground-truth time range are not extrapolated: with out_of_range="drop"
(the default) they are removed from the sequence and a warning is logged; with "error" a
ValueError names them.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from dbicp_ros import se3
from dbicp_ros.errors import ConfigError, InputError
from dbicp_ros.readers.interpolation import interpolate_poses, sorted_stamped_poses
from dbicp_ros.readers.pose_files import read_kitti_poses, read_tum_poses
from dbicp_ros.readers.scan import ScanSequence

LOGGER = logging.getLogger(__name__)

OUT_OF_RANGE_POLICIES = ("drop", "error")
GT_FORMATS = ("tum", "kitti")


def check_transform(T, name: str) -> np.ndarray:
    """T as one (4,4) float64 rigid transform (se3.check_transform); ValueError naming
    `name` otherwise."""
    if np.shape(T) != (4, 4):
        raise ValueError(f"{name} must be a 4x4 homogeneous transform, got shape {np.shape(T)}")
    return se3.check_transform(T, name)


def _check_policy(out_of_range: str) -> None:
    if out_of_range not in OUT_OF_RANGE_POLICIES:
        raise ConfigError(f"out_of_range must be one of {OUT_OF_RANGE_POLICIES}, "
                         f"got {out_of_range!r}")


def _to_lidar(poses: np.ndarray, T_gtframe_lidar) -> np.ndarray:
    if T_gtframe_lidar is None:
        return poses
    return poses @ check_transform(T_gtframe_lidar, "T_gtframe_lidar")


def attach_stamped_poses(seq: ScanSequence, stamps_gt: np.ndarray, poses_gt: np.ndarray,
                         source: str, T_gtframe_lidar=None, out_of_range: str = "drop") -> None:
    """Interpolate stamped poses T_world_gt (stamps in seconds, same clock as the scans) to
    the scan stamps and set seq.gt_poses = T_world_lidar; scans outside the ground-truth
    time range are dropped (logged) or raise ValueError, per `out_of_range`."""
    _check_policy(out_of_range)
    stamps_gt, poses_gt = sorted_stamped_poses(stamps_gt, poses_gt, source)
    poses, inside = interpolate_poses(stamps_gt, poses_gt, seq.stamps)
    if not np.all(inside):
        outside = np.flatnonzero(~inside)
        detail = (f"{outside.size} of {len(seq)} scans "
                  f"(first at t = {seq.stamps[outside[0]]:.6f} s) "
                  f"lie outside the ground-truth time range [{stamps_gt[0]:.6f}, "
                  f"{stamps_gt[-1]:.6f}] s of {source}")
        if out_of_range == "error" or outside.size == len(seq):
            raise InputError(f"{seq.name}: {detail}; ground truth is not extrapolated"
                             + ("" if out_of_range == "error" else " and no scan is left"))
        LOGGER.warning("%s: dropping %s", seq.name, detail)
    seq._keep_subset(inside)
    seq._set_gt_poses(_to_lidar(poses[inside], T_gtframe_lidar), source)


def attach_per_scan_poses(seq: ScanSequence, poses_gt: np.ndarray, source: str,
                          T_gtframe_lidar=None) -> None:
    """Set seq.gt_poses from one pose T_world_gt per *source* frame (KITTI pose files)."""
    poses_gt = np.asarray(poses_gt, dtype=np.float64)
    n_source = seq._stamps_all.size
    if poses_gt.ndim != 3 or poses_gt.shape[0] != n_source:
        raise InputError(f"{seq.name}: {source} holds {poses_gt.shape[0]} poses for {n_source} "
                         "scans (expected one pose per scan)")
    seq._set_gt_poses(_to_lidar(poses_gt[seq.source_indices], T_gtframe_lidar), source)


def detect_pose_format(gt_file) -> str:
    """'tum' (8 numbers per line) or 'kitti' (12 numbers per line), from the first data line."""
    with open(gt_file) as stream:
        for line in stream:
            line = line.strip()
            if line and not line.startswith("#"):
                n = len(line.replace(",", " ").split())
                if n == 8:
                    return "tum"
                if n == 12:
                    return "kitti"
                raise InputError(f"{gt_file}: cannot tell the pose format from a line of {n} "
                                 "values (TUM has 8, KITTI 12); pass gt_format")
    raise InputError(f"pose file {gt_file} holds no poses")


def attach_pose_file(seq: ScanSequence, gt_file, gt_format: str | None = None,
                     T_gtframe_lidar=None, out_of_range: str = "drop") -> None:
    """Load a TUM or KITTI pose file as the ground truth of `seq` (replacing any it had).

    tum:   stamped poses, interpolated to the scan stamps (same clock required).
    kitti: one pose per source frame of `seq`, in order; no stamps.
    gt_format None detects the format from the number of values per line."""
    gt_file = Path(gt_file)
    if not gt_file.is_file():
        raise InputError(f"gt_file {gt_file} does not exist")
    if gt_format is None:
        gt_format = detect_pose_format(gt_file)
    if gt_format not in GT_FORMATS:
        raise ConfigError(f"gt_format must be one of {GT_FORMATS}, got {gt_format!r}")
    if gt_format == "tum":
        stamps, poses = read_tum_poses(gt_file)
        attach_stamped_poses(seq, stamps, poses, str(gt_file), T_gtframe_lidar, out_of_range)
    else:
        attach_per_scan_poses(seq, read_kitti_poses(gt_file), str(gt_file), T_gtframe_lidar)

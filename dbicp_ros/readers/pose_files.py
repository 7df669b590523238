"""Pose files: KITTI (12 numbers per line) and TUM (stamp tx ty tz qx qy qz qw per line).

KITTI: each line is the row-major 3x4 [R|t] of a pose T_world_body, one line per scan, no
stamps; files carry 6-7 significant digits, so each rotation is re-orthonormalised as it is
read (se3.orthonormalised: the nearest rotation, entries moved by about the rounding).
TUM: `timestamp tx ty tz qx qy qz qw` (seconds, metres, Hamilton unit quaternion,
scalar last), lines starting with '#' and blank lines are ignored; quaternions within
QUATERNION_NORM_TOLERANCE of unit norm are normalised (se3.pose_from_quaternion). Both give 4x4 float64
poses T_world_body; which body (camera, base_link, LiDAR) is the caller's business.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dbicp_ros import se3
from dbicp_ros.errors import InputError

QUATERNION_NORM_TOLERANCE = 1e-3


def pose_from_12(values, where: str) -> np.ndarray:
    """4x4 pose from 12 numbers (row-major 3x4 [R|t]), its rotation re-orthonormalised
    (se3.orthonormalised); `where` names the source in errors."""
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if values.size != 12:
        raise ValueError(f"{where}: expected 12 numbers (row-major 3x4 pose), got {values.size}")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{where}: pose contains non-finite numbers")
    T = np.eye(4)
    T[:3, :4] = values.reshape(3, 4)
    return se3.orthonormalised(T, where)


def pose_from_quaternion(translation, quaternion_xyzw, where: str) -> np.ndarray:
    """4x4 pose from a translation and an (x, y, z, w) quaternion of a file (TUM, bag
    messages): se3.pose_from_quaternion with this module's QUATERNION_NORM_TOLERANCE (a zero
    or garbage quaternion is a broken file, not a rotation)."""
    return se3.pose_from_quaternion(translation, quaternion_xyzw, where, QUATERNION_NORM_TOLERANCE)


def _numeric_lines(path: Path):
    """(line number, list of floats) of every non-blank, non-comment line."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"pose file {path} does not exist")
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            yield lineno, [float(x) for x in line.replace(",", " ").split()]
        except ValueError:
            raise InputError(f"{path}:{lineno}: not a line of numbers: {line[:80]!r}") from None


def read_kitti_poses(path) -> np.ndarray:
    """(M,4,4) float64 poses from a KITTI pose file (12 numbers per line)."""
    poses = [pose_from_12(values, f"{path}:{lineno}") for lineno, values in _numeric_lines(path)]
    if not poses:
        raise InputError(f"pose file {path} holds no poses")
    return np.stack(poses)


def read_tum_poses(path) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (M,) float64 seconds, poses (M,4,4) float64) from a TUM trajectory file."""
    stamps, poses = [], []
    for lineno, values in _numeric_lines(path):
        where = f"{path}:{lineno}"
        if len(values) != 8:
            raise InputError(f"{where}: expected 8 numbers (timestamp tx ty tz qx qy qz qw), "
                             f"got {len(values)}")
        stamps.append(values[0])
        poses.append(pose_from_quaternion(values[1:4], values[4:8], where))
    if not poses:
        raise InputError(f"pose file {path} holds no poses")
    return np.asarray(stamps, dtype=np.float64), np.stack(poses)


def write_kitti_poses(path, poses: np.ndarray) -> None:
    """Write (M,4,4) poses as a KITTI pose file (12 numbers per line, full precision)."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"write_kitti_poses: expected (M,4,4) poses, got {poses.shape}")
    lines = [" ".join(repr(float(v)) for v in T[:3, :4].reshape(-1)) for T in poses]
    Path(path).write_text("\n".join(lines) + "\n")


def write_tum_poses(path, stamps: np.ndarray, poses: np.ndarray) -> None:
    """Write stamps (M,) seconds and (M,4,4) poses as a TUM trajectory file."""
    stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or poses.shape[0] != stamps.size:
        raise ValueError(f"write_tum_poses: expected (M,) stamps and (M,4,4) poses, got "
                         f"{stamps.shape} and {poses.shape}")
    lines = []
    for stamp, T in zip(stamps, poses):
        q = se3.rotation_to_quaternion(T[:3, :3])
        values = [float(stamp), *map(float, T[:3, 3]), *map(float, q)]
        lines.append(" ".join(repr(v) for v in values))
    Path(path).write_text("\n".join(lines) + "\n")

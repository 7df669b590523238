"""Folder of PCD clouds with optional per-scan pose files (the shared nuScenes layout).

Layout: clouds/N.pcd (one scan per file in the LiDAR frame, any PCD field set with x, y,
z, DATA ascii or binary, N = 0, 1, 2, ... sorted numerically), poses/N.txt (12 numbers,
row-major 3x4 T_world_lidar of scan N) and an optional times.txt (seconds). A folder that
holds *.pcd files directly is read the same way.

The nuScenes data carries no stamps: without times.txt the stamps are nominal,
index / rate_hz with rate_hz = 2.0 (the nuScenes keyframe rate), so they only order the
scans and feed TUM interpolation approximately; do not use them for velocities.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dbicp_ros.errors import ConfigError, InputError
from dbicp_ros.readers.frame_folders import read_stamps, sorted_frames
from dbicp_ros.readers.ground_truth import attach_per_scan_poses
from dbicp_ros.readers.pcd import read_pcd
from dbicp_ros.readers.pose_files import pose_from_12
from dbicp_ros.readers.scan import ScanSequence

NUSCENES_KEYFRAME_RATE_HZ = 2.0


def cloud_folder(path: Path) -> Path | None:
    """The folder holding the .pcd files of a PCD-folder layout, or None."""
    path = Path(path)
    for candidate in (path / "clouds", path):
        if candidate.is_dir() and any(p.suffix == ".pcd" for p in candidate.iterdir()):
            return candidate
    return None


def _read_pose_txt(path: Path) -> np.ndarray:
    try:
        values = [float(v) for v in path.read_text().split()]
    except ValueError:
        raise InputError(f"{path}: not a file of 12 numbers") from None
    return pose_from_12(values, str(path))


class PcdFolderSequence(ScanSequence):
    """Scans from a folder of PCD files, ground truth from poses/N.txt when present.

    path:     the layout root (holding clouds/ and poses/) or a folder of .pcd files.
    rate_hz:  scan rate used for nominal stamps (index / rate_hz) when there is no times.txt.
    frame_id: name given to the LiDAR frame.
    Scan.extra holds every other scalar PCD field (e.g. "intensity") as float64; fields
    whose name starts with "_" (PCL padding) are skipped."""

    def __init__(self, path, rate_hz: float = NUSCENES_KEYFRAME_RATE_HZ,
                 frame_id: str = "lidar") -> None:
        path = Path(path)
        clouds = cloud_folder(path)
        if clouds is None:
            raise InputError(f"{path} holds no .pcd files (neither directly nor in clouds/)")
        if not (np.isfinite(rate_hz) and rate_hz > 0):
            raise ConfigError(f"rate_hz must be a positive number, got {rate_hz}")
        self.root = path
        self.scan_files = sorted_frames(clouds, ".pcd")
        n = len(self.scan_files)
        times_file = path / "times.txt"
        if times_file.is_file():
            stamps = np.asarray(read_stamps(times_file, n))
        else:
            stamps = np.arange(n) / float(rate_hz)
        super().__init__(stamps, frame_id, str(path))

        poses_dir = path / "poses"
        if poses_dir.is_dir():
            pose_files = [poses_dir / f"{p.stem}.txt" for p in self.scan_files]
            missing = [p.name for p in pose_files if not p.is_file()]
            if missing:
                raise InputError(f"{poses_dir} lacks pose files for {len(missing)} scans "
                                 f"(e.g. {missing[0]})")
            poses = np.stack([_read_pose_txt(p) for p in pose_files])
            attach_per_scan_poses(self, poses, str(poses_dir))

    def _read_frame(self, k: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        cloud = read_pcd(self.scan_files[k])
        xyz = cloud.xyz()
        finite = np.all(np.isfinite(xyz), axis=1)
        extra = {name: values[finite].astype(np.float64) for name, values in cloud.fields.items()
                 if name not in ("x", "y", "z") and not name.startswith("_") and values.ndim == 1}
        return xyz[finite], extra

"""KITTI odometry reader.

Layout (one sequence XX): sequences/XX/velodyne/NNNNNN.bin (float32 x, y, z, intensity,
LiDAR frame), sequences/XX/calib.txt ("Tr:", T_cam0_velo, 3x4), sequences/XX/times.txt
(seconds from the sequence start), and poses/XX.txt or sequences/XX/poses.txt
(T_world_cam0_i, 3x4 row-major, world = cam0 of scan 0).

Ground truth is converted to the LiDAR frame, T_lidar_i = Tr^-1 T_cam_i Tr: the pose of the
LiDAR of scan i in the frame of the LiDAR of scan 0. Sequences without a pose file (11-21)
have gt_poses None. Without times.txt the stamps are index x 0.1 s (the 10 Hz Velodyne
rate), with a logged warning.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from dbicp_ros import se3
from dbicp_ros.errors import InputError
from dbicp_ros.readers.frame_folders import read_stamps, sorted_frames
from dbicp_ros.readers.ground_truth import attach_per_scan_poses
from dbicp_ros.readers.pose_files import pose_from_12, read_kitti_poses
from dbicp_ros.readers.scan import ScanSequence

LOGGER = logging.getLogger(__name__)

KITTI_SCAN_PERIOD_S = 0.1
_TR_KEYS = ("Tr", "Tr_velo_to_cam")


def read_calib_tr(calib_file: Path) -> np.ndarray:
    """T_cam0_velo (4,4) from the "Tr:" line of a KITTI odometry calib.txt."""
    calib_file = Path(calib_file)
    if not calib_file.is_file():
        raise InputError(f"{calib_file} does not exist (needed for Tr, LiDAR -> cam0)")
    for lineno, line in enumerate(calib_file.read_text().splitlines(), start=1):
        key, sep, values = line.partition(":")
        if sep and key.strip() in _TR_KEYS:
            try:
                numbers = [float(v) for v in values.split()]
            except ValueError:
                raise InputError(f"{calib_file}:{lineno}: Tr is not 12 numbers") from None
            return pose_from_12(numbers, f"{calib_file}:{lineno} (Tr)")
    raise InputError(f"{calib_file} has no 'Tr:' line (LiDAR -> cam0 extrinsic)")


def is_kitti_sequence(path: Path) -> bool:
    return (Path(path) / "velodyne").is_dir()


class KittiSequence(ScanSequence):
    """A KITTI odometry sequence, read lazily one .bin per scan.

    path:     the sequence folder (sequences/XX), or the dataset root together with
              `sequence` (int or "XX").
    frame_id: name given to the LiDAR frame.
    Scan.extra holds "intensity" (N,) float64 (reflectance in [0, 1])."""

    def __init__(self, path, sequence: int | str | None = None, frame_id: str = "velodyne") -> None:
        path = Path(path)
        if sequence is not None:
            name = f"{int(sequence):02d}" if str(sequence).isdigit() else str(sequence)
            seq_dir = path / "sequences" / name
        else:
            seq_dir = path
        if not is_kitti_sequence(seq_dir):
            hint = (" (a dataset root needs sequence=...)" if (path / "sequences").is_dir()
                    and sequence is None else "")
            raise InputError(f"{seq_dir} is not a KITTI sequence folder: no velodyne/ "
                             f"subfolder{hint}")
        self.sequence_dir = seq_dir
        self.scan_files = sorted_frames(seq_dir / "velodyne", ".bin")
        n = len(self.scan_files)
        times_file = seq_dir / "times.txt"
        if times_file.is_file():
            stamps = np.asarray(read_stamps(times_file, n))
        else:
            LOGGER.warning("%s: no times.txt, using stamps index x %.1f s", seq_dir,
                           KITTI_SCAN_PERIOD_S)
            stamps = np.arange(n) * KITTI_SCAN_PERIOD_S
        super().__init__(stamps, frame_id, str(seq_dir))

        self.T_cam0_velo: np.ndarray | None = None
        calib_file = seq_dir / "calib.txt"
        if calib_file.is_file():
            self.T_cam0_velo = read_calib_tr(calib_file)
        pose_file = self._find_pose_file(seq_dir)
        if pose_file is not None:
            if self.T_cam0_velo is None:
                raise InputError(f"{seq_dir}: poses in {pose_file} are camera poses, but there "
                                 "is no calib.txt with Tr to convert them to the LiDAR frame")
            Tr = self.T_cam0_velo
            T_cam = read_kitti_poses(pose_file)
            T_lidar = se3.inverse(Tr) @ T_cam @ Tr
            attach_per_scan_poses(self, T_lidar, str(pose_file))

    @staticmethod
    def _find_pose_file(seq_dir: Path) -> Path | None:
        candidates = [seq_dir / "poses.txt",
                      seq_dir.parent.parent / "poses" / f"{seq_dir.name}.txt"]
        return next((p for p in candidates if p.is_file()), None)

    def _read_frame(self, k: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        path = self.scan_files[k]
        size = path.stat().st_size
        if size % 16:
            raise InputError(f"{path}: size {size} bytes is not a whole number of 16-byte "
                             "points (float32 x, y, z, intensity): truncated file?")
        raw = np.fromfile(path, dtype="<f4")
        raw = raw.reshape(-1, 4).astype(np.float64)
        finite = np.all(np.isfinite(raw[:, :3]), axis=1)
        return raw[finite, :3], {"intensity": raw[finite, 3]}

"""The one interface of every data source: a sequence of LiDAR scans with optional poses.

Every reader (KITTI, PCD folder, rosbag2 / ROS 1 bag) is a `ScanSequence`: `len(seq)`,
`seq[i]` (a Scan: points (N,3) float64 in the sensor frame, stamp in seconds, extra
per-point arrays), `seq.stamps`, `seq.gt_poses` ((len,4,4) T_world_lidar_i or None) and
`seq.frame_id`. `relative_motion(seq, i, j) = inv(T_i) @ T_j` maps points of scan j into
the frame of scan i (for j = i + 1, the `T` of the project's convention). Scans are read
lazily, one per `seq[i]`; a sequence may drop source frames, so `Scan.index` is the
position in the sequence and `Scan.source_index` the frame number in the source.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from dbicp_ros import se3
from dbicp_ros.errors import InputError

LOGGER = logging.getLogger(__name__)


@dataclass
class Scan:
    """One LiDAR scan.

    points:       (N,3) float64, metres, in the sensor frame of the scan; non-finite points
                  are removed by every reader.
    stamp:        acquisition time in seconds (source-specific clock, see the reader).
    index:        position of the scan in its sequence (seq[index] is this scan).
    extra:        per-point arrays aligned with `points`, e.g. {"intensity": (N,) float64}.
    source_index: frame number in the source (file order or message order); equals `index`
                  unless the sequence dropped frames.
    """

    points: np.ndarray
    stamp: float
    index: int
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    source_index: int | None = None

    def __post_init__(self) -> None:
        if self.source_index is None:
            self.source_index = self.index


class ScanSequence:
    """Base class of every reader: indexing, stamps, ground truth and dropped frames.

    A subclass calls `__init__(stamps_all, frame_id, name)` with the stamps of all its source
    frames and implements `_read_frame(k) -> (points (N,3) float64, extra dict)` for source
    frame k. Ground truth is set with `_set_gt_poses` (one pose per current scan) or
    `ground_truth.attach_stamped_poses` (interpolated to the stamps).
    """

    def __init__(self, stamps_all: np.ndarray, frame_id: str, name: str) -> None:
        stamps_all = np.asarray(stamps_all, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(stamps_all)):
            raise InputError(f"{name}: scan stamps contain non-finite values")
        self.name = name
        self.frame_id = frame_id
        self._stamps_all = stamps_all
        self._keep = np.arange(stamps_all.size)
        self.gt_poses: np.ndarray | None = None

    # -- interface -------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self._keep.size)

    def __getitem__(self, i: int) -> Scan:
        if not isinstance(i, (int, np.integer)):
            raise TypeError(f"{self.name}: scan index must be an integer, got {type(i).__name__}")
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"{self.name}: scan index {i} out of range for {n} scans")
        i = int(i) % n
        k = int(self._keep[i])
        points, extra = self._read_frame(k)
        return Scan(points=points, stamp=float(self._stamps_all[k]), index=i, extra=extra,
                    source_index=k)

    def __iter__(self) -> Iterator[Scan]:
        for i in range(len(self)):
            yield self[i]

    @property
    def stamps(self) -> np.ndarray:
        """(len,) float64 stamps of the scans, seconds."""
        return self._stamps_all[self._keep]

    @property
    def source_indices(self) -> np.ndarray:
        """(len,) int source frame number of each scan."""
        return self._keep.copy()

    def close(self) -> None:
        """Release open files (readers that keep none do nothing)."""

    def __enter__(self) -> "ScanSequence":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __repr__(self) -> str:
        gt = "with" if self.gt_poses is not None else "without"
        return f"{type(self).__name__}({self.name!r}, {len(self)} scans, {gt} ground truth)"

    # -- for subclasses and ground_truth ------------------------------------------------------
    def _read_frame(self, k: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        raise NotImplementedError

    def _set_gt_poses(self, poses: np.ndarray, source: str) -> None:
        """Set T_world_lidar for the current scans, (len,4,4)."""
        poses = np.asarray(poses, dtype=np.float64)
        if poses.shape != (len(self), 4, 4):
            raise InputError(
                f"{self.name}: {source} holds {poses.shape[0] if poses.ndim == 3 else '?'} "
                f"poses for {len(self)} scans (expected one pose per scan)")
        if not np.all(np.isfinite(poses)):
            raise InputError(f"{self.name}: {source} contains non-finite poses")
        self.gt_poses = poses

    def _keep_subset(self, mask: np.ndarray) -> None:
        """Keep only the current scans where mask is True (ground truth is subset too)."""
        mask = np.asarray(mask, dtype=bool)
        self._keep = self._keep[mask]
        if self.gt_poses is not None:
            self.gt_poses = self.gt_poses[mask]


def relative_motion(seq: ScanSequence, i: int, j: int) -> np.ndarray:
    """inv(T_i) @ T_j (4,4): maps points of scan j into the frame of scan i.

    For j = i + 1 this is the ground-truth `T` of the registration of scan i+1 (reading) to
    scan i (reference). Raises ValueError when the sequence has no ground truth."""
    if seq.gt_poses is None:
        raise InputError(f"{seq.name}: relative_motion needs ground-truth poses, the sequence "
                         "has none")
    n = len(seq)
    for k in (i, j):
        if not -n <= k < n:
            raise IndexError(f"{seq.name}: scan index {k} out of range for {n} scans")
    return se3.inverse(seq.gt_poses[i]) @ seq.gt_poses[j]

"""open_sequence: one entry point that detects the layout of a path and opens its reader."""
from __future__ import annotations

import inspect
from pathlib import Path

from dbicp_ros.errors import ConfigError, InputError
from dbicp_ros.readers.ground_truth import attach_pose_file
from dbicp_ros.readers.kitti import KittiSequence, is_kitti_sequence
from dbicp_ros.readers.pcd_folder import PcdFolderSequence, cloud_folder
from dbicp_ros.readers.rosbag import RosbagSequence, is_bag
from dbicp_ros.readers.scan import ScanSequence

READERS: dict[str, type[ScanSequence]] = {
    "kitti": KittiSequence,
    "pcd": PcdFolderSequence,
    "rosbag": RosbagSequence,
}


def detect_layout(path, sequence=None) -> str:
    """"rosbag" (rosbag2 folder, .mcap, .db3, ROS 1 .bag), "kitti" (a folder with velodyne/,
    or a root with sequences/ and `sequence`) or "pcd" (clouds/*.pcd or *.pcd)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path} does not exist")
    if is_bag(path):
        return "rosbag"
    if path.is_dir() and (sequence is not None or is_kitti_sequence(path)
                          or (path / "sequences").is_dir()):
        return "kitti"
    if path.is_dir() and cloud_folder(path) is not None:
        return "pcd"
    raise InputError(f"{path}: unknown layout; expected a KITTI sequence folder (velodyne/), "
                     "a KITTI root with sequences/ (pass sequence=...), a folder of PCD files "
                     "(clouds/*.pcd or *.pcd), a rosbag2 folder (metadata.yaml), a .mcap or "
                     ".db3 file, or a ROS 1 .bag file")


def open_sequence(path, *, gt_file=None, gt_format: str | None = None, T_gtframe_lidar=None,
                  out_of_range: str = "drop", **options) -> ScanSequence:
    """Open the scans at `path` with the reader of its layout (see detect_layout).

    options go to the reader: KITTI `sequence`, `frame_id`; PCD folder `rate_hz`,
    `frame_id`; bags `cloud_topic`, `gt_topic`, `stamp_source`, `frame_id`.
    gt_file / gt_format ("tum" | "kitti" | None to detect): a pose file that becomes the
    ground truth (replacing the source's own); TUM poses are interpolated to the scan
    stamps, KITTI poses are one per scan.
    T_gtframe_lidar (4x4): LiDAR -> ground-truth body extrinsic, for gt_file or gt_topic.
    out_of_range: "drop" (logged) or "error", for scans outside the ground-truth times."""
    layout = detect_layout(path, options.get("sequence"))
    reader = READERS[layout]
    accepted = [name for name in inspect.signature(reader.__init__).parameters
                if name not in ("self", "path", "T_gtframe_lidar", "out_of_range")]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ConfigError(f"{path}: option(s) {unknown} do not apply to the {layout} layout; "
                         f"it accepts {accepted}")
    from_topic = layout == "rosbag" and options.get("gt_topic") is not None
    if from_topic and gt_file is not None:
        raise ConfigError(f"{path}: give either gt_topic or gt_file, not both")
    if T_gtframe_lidar is not None and gt_file is None and not from_topic:
        raise ConfigError("T_gtframe_lidar converts ground truth from gt_file or gt_topic; "
                         "neither was given")
    if layout == "rosbag":
        options = dict(options, T_gtframe_lidar=T_gtframe_lidar, out_of_range=out_of_range)
    seq = reader(path, **options)
    if gt_file is not None:
        attach_pose_file(seq, gt_file, gt_format, T_gtframe_lidar, out_of_range)
    return seq

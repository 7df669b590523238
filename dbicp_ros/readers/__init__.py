"""Dataset readers with one interface (see scan.py): KITTI odometry, folders of PCD clouds
(the shared nuScenes layout), rosbag2 / ROS 1 bags, and TUM / KITTI pose files alongside
any of them. `open_sequence(path, **options)` detects the layout."""
from dbicp_ros.readers.factory import detect_layout, open_sequence
from dbicp_ros.readers.ground_truth import attach_pose_file, attach_stamped_poses
from dbicp_ros.readers.interpolation import interpolate_poses
from dbicp_ros.readers.kitti import KittiSequence
from dbicp_ros.readers.pcd import PcdCloud, read_pcd
from dbicp_ros.readers.pcd_folder import PcdFolderSequence
from dbicp_ros.readers.pose_files import (read_kitti_poses, read_tum_poses, write_kitti_poses,
                                           write_tum_poses)
from dbicp_ros.readers.rosbag import RosbagSequence
from dbicp_ros.readers.scan import Scan, ScanSequence, relative_motion

__all__ = [
    "KittiSequence", "PcdCloud", "PcdFolderSequence", "RosbagSequence", "Scan", "ScanSequence",
    "attach_pose_file", "attach_stamped_poses", "detect_layout", "interpolate_poses",
    "open_sequence", "read_kitti_poses", "read_pcd", "read_tum_poses", "relative_motion",
    "write_kitti_poses", "write_tum_poses",
]

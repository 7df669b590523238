"""Launch dbicp_ros's covariance_node with the package's parameter file.

    ros2 launch dbicp_ros covariance_node.launch.py points_topic:=/velodyne_points

Arguments:
    params_file: parameter file (default: share/dbicp_ros/config/covariance_node.yaml).
    points_topic: the PointCloud2 topic remapped onto the node's `points` input.
    fastdds_profile: Fast DDS XML profile for the node's process (default: the shipped
        config/fastdds_shm.xml with a 32 MB shared-memory segment, needed for large scans).
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    config_dir = os.path.join(get_package_share_directory("dbicp_ros"), "config")
    params_file = LaunchConfiguration("params_file")
    points_topic = LaunchConfiguration("points_topic")
    fastdds_profile = LaunchConfiguration("fastdds_profile")
    return LaunchDescription([
        DeclareLaunchArgument(
            "params_file", default_value=os.path.join(config_dir, "covariance_node.yaml"),
            description="covariance_node parameter file"),
        DeclareLaunchArgument(
            "points_topic", default_value="points",
            description="PointCloud2 topic to register (remapped onto `points`)"),
        DeclareLaunchArgument(
            "fastdds_profile", default_value=os.path.join(config_dir, "fastdds_shm.xml"),
            description="Fast DDS profile XML (32 MB shared-memory segment for large scans)"),
        Node(
            package="dbicp_ros",
            executable="covariance_node",
            name="covariance_node",
            output="screen",
            emulate_tty=True,
            parameters=[params_file],
            remappings=[("points", points_topic)],
            additional_env={
                "FASTRTPS_DEFAULT_PROFILES_FILE": fastdds_profile,
                "FASTDDS_DEFAULT_PROFILES_FILE": fastdds_profile,
            },
        ),
    ])

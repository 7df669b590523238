"""Launch dbicp_ros's covariance_node with the package's parameter file, and optionally a
player of a recording beside it.

    ros2 launch dbicp_ros covariance_node.launch.py points_topic:=/velodyne_points
    ros2 launch dbicp_ros covariance_node.launch.py bag:=/data/my_robot.mcap bag_rate:=0.5

Arguments:
    params_file: parameter file (default: share/dbicp_ros/config/covariance_node.yaml).
    points_topic: the PointCloud2 topic remapped onto the node's `points` input.
    fastdds_profile: Fast DDS XML profile for the node's and the player's processes (default:
        the shipped config/fastdds_shm.xml with a 32 MB shared-memory segment, for large scans).
    bag: a recording (rosbag2 folder, .mcap / .db3 / ROS 1 .bag, KITTI or PCD folder) that
        `dbicp play` publishes on points_topic once the node subscribes (default: none).
    bag_rate: the player's speed factor (1: as recorded).
    bag_loop: true to play the recording again and again.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    config_dir = os.path.join(get_package_share_directory("dbicp_ros"), "config")
    params_file = LaunchConfiguration("params_file")
    points_topic = LaunchConfiguration("points_topic")
    fastdds_profile = LaunchConfiguration("fastdds_profile")
    bag, bag_rate, bag_loop = LaunchConfiguration("bag"), LaunchConfiguration("bag_rate"), LaunchConfiguration("bag_loop")
    profile_env = {"FASTRTPS_DEFAULT_PROFILES_FILE": fastdds_profile, "FASTDDS_DEFAULT_PROFILES_FILE": fastdds_profile}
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
        DeclareLaunchArgument(
            "bag", default_value="",
            description="recording for `dbicp play` to publish on points_topic (empty: no player)"),
        DeclareLaunchArgument("bag_rate", default_value="1.0", description="the player's speed factor"),
        DeclareLaunchArgument("bag_loop", default_value="false", description="play the recording in a loop"),
        Node(
            package="dbicp_ros",
            executable="covariance_node",
            name="covariance_node",
            output="screen",
            emulate_tty=True,
            parameters=[params_file],
            remappings=[("points", points_topic)],
            additional_env=profile_env,
        ),
        Node(
            package="dbicp_ros",
            executable="dbicp",
            name="dbicp_play",
            output="screen",
            arguments=["play", bag, "--topic", points_topic, "--rate", bag_rate, "--no-progress",
                       PythonExpression(["'--loop' if '", bag_loop, "'.lower() == 'true' else '--no-loop'"])],
            additional_env=profile_env,
            condition=IfCondition(PythonExpression(["'", bag, "' != ''"])),
        ),
    ])

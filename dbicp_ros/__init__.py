"""dbicp_ros: LiDAR odometry with honest ICP covariances (Deep Bayesian ICP, ROS 2 Jazzy)."""

__version__ = "0.1.0"

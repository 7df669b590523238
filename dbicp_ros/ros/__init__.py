"""The ROS 2 edge of dbicp_ros: the rclpy node and the numpy <-> message conversions.

Everything here imports rclpy or ROS message types; the core (dbicp_ros.settings,
odometry, registration, covariance, se3) imports nothing from here.

- `dbicp_ros.ros.node`: the `covariance_node` executable (declares its parameters from
  dbicp_ros.settings, converts, calls dbicp_ros.odometry.LidarOdometry, publishes).
- `dbicp_ros.ros.conversions`: stamps, poses, twists and covariances to and from
  geometry_msgs / nav_msgs, with the covariance conventions of those messages.
"""

# robot_localization ekf_node fusing the LiDAR odometry of dbicp_ros's covariance_node.
# Start it with: ros2 run robot_localization ekf_node --ros-args --params-file ekf_example.yaml
# (robot_localization is not a dependency of dbicp_ros; this is an example for a robot).
#
# Why the twist and not the pose: covariance_node's pose is the compounded chain of every
# registration since the first scan, so its covariance grows without bound, and its errors
# are strongly correlated from one message to the next. Fusing it as an absolute measurement
# would treat each message as independent evidence about the absolute pose, which it is not.
# Each registration, in contrast, is one independent measurement of the motion between two
# scans: its twist (body frame, covariance Sigma / dt^2 in the child frame) is what an EKF
# should fuse. Two equivalent choices:
#   A) fuse vx..vyaw from odom0 (below): the twist of the last registration, child frame.
#   B) fuse x..yaw with odom0_differential: true: robot_localization differentiates
#      consecutive poses into a velocity and uses the covariance of the difference.
# This file uses A; B is shown commented out. Fuse an IMU (imu0) for orientation and angular
# rate, and wheel odometry (odom1) as another twist source, if the robot has them.
ekf_filter_node:
  ros__parameters:
    # Rate (Hz) at which the filter publishes; scans come at 10-20 Hz, the filter predicts
    # in between.
    frequency: 30.0
    # Seconds without any measurement after which the filter predicts without correcting.
    sensor_timeout: 0.2
    # Planar robot: ignore z, roll, pitch and their rates (set false for a 3D platform).
    two_d_mode: true
    publish_tf: true
    publish_acceleration: false

    # REP 105 frames. world_frame = odom_frame: this filter produces the continuous
    # odom -> base_link transform. covariance_node must not publish that transform itself
    # (it publishes no tf at all), and its base_frame parameter must equal base_link_frame.
    map_frame: map
    odom_frame: odom
    base_link_frame: base_link
    world_frame: odom

    # The LiDAR odometry topic: ~/odom of the node named covariance_node.
    odom0: /covariance_node/odom
    # Order: x, y, z, roll, pitch, yaw, vx, vy, vz, vroll, vpitch, vyaw, ax, ay, az.
    # A) the twist: linear and angular velocity in base_link (two_d_mode ignores vz,
    # vroll, vpitch; they are listed so the same file works in 3D with two_d_mode: false).
    odom0_config: [false, false, false,
                   false, false, false,
                   true,  true,  true,
                   true,  true,  true,
                   false, false, false]
    odom0_differential: false
    odom0_relative: false
    # B) the pose, differentiated by the filter (use instead of A, not with it):
    # odom0_config: [true,  true,  true,
    #                true,  true,  true,
    #                false, false, false,
    #                false, false, false,
    #                false, false, false]
    # odom0_differential: true
    odom0_queue_size: 10
    # Mahalanobis gate (a distance, not squared) on the twist: rejects a registration that
    # disagrees with the filter's prediction far beyond its stated covariance (e.g. an ICP
    # failure in a degenerate corridor). Remove the line to accept everything.
    odom0_twist_rejection_threshold: 5.0

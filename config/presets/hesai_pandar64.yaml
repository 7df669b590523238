# covariance_node preset: Hesai Pandar64 (64 beams, about 115k points at 10 Hz) through
# HesaiLidar_ROS_2.0. What it changes and why: README.md here.
#   covariance_node --ros-args --params-file config/presets/hesai_pandar64.yaml -r points:=/lidar_points
# The icp.* settings stay the shipped model's, so covariance_source auto keeps the model.
covariance_node:
  ros__parameters:
    deskew:
      mode: field
      time_field: timestamp     # float64
      time_unit: s
      time_reference: absolute  # times on the stamp's clock, whatever the header stamp marks
    icp:
      sensor_noise_std: 0.02    # [m] Pandar64 range accuracy (+-2 cm)

# covariance_node preset: a 16-beam spinning LiDAR (Velodyne VLP-16 / Puck, about 30k points
# per scan at 10 Hz) through velodyne_pointcloud. What it changes and why: README.md here.
#   covariance_node --ros-args --params-file config/presets/velodyne_vlp16.yaml -r points:=/velodyne_points
# The icp.* settings stay the shipped model's, so covariance_source auto keeps the model.
covariance_node:
  ros__parameters:
    deskew:
      mode: field               # velodyne_pointcloud gives every point its time
      time_field: time          # float32
      time_unit: s
      time_reference: stamp     # offsets from header.stamp
    icp:
      sensor_noise_std: 0.03    # [m] VLP-16 range accuracy (+-3 cm): the censi covariance's point noise

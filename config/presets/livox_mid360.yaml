# covariance_node preset: Livox Mid-360 (non-repetitive pattern, 360 x 59 degrees, about 20k
# points per 10 Hz frame, often handheld or on small robots) through livox_ros_driver2 as
# PointCloud2. What it changes and why: README.md here.
#   covariance_node --ros-args --params-file config/presets/livox_mid360.yaml -r points:=/livox/lidar
# The icp.* settings stay the shipped model's, so covariance_source auto keeps the model.
covariance_node:
  ros__parameters:
    deskew:
      mode: field
      time_field: offset_time   # uint32
      time_unit: ns
      time_reference: stamp
    icp:
      sensor_noise_std: 0.02    # [m] Mid-360 range precision (2 cm at 10 m)
    limits:
      max_speed: 10.0           # [m/s] handheld and small robots: a faster registration diverged

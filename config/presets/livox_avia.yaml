# covariance_node preset: Livox Avia (non-repetitive pattern, 70 x 77 degrees forward, about
# 24k points per 10 Hz frame) through livox_ros_driver2 as PointCloud2. What it changes and
# why: README.md here.
#   covariance_node --ros-args --params-file config/presets/livox_avia.yaml -r points:=/livox/lidar
# The icp.* settings stay the shipped model's, so covariance_source auto keeps the model.
covariance_node:
  ros__parameters:
    deskew:
      mode: field               # never azimuth: a Livox pattern's azimuths say nothing of the time
      time_field: offset_time   # uint32
      time_unit: ns
      time_reference: stamp     # from the frame's time base, the header stamp
    icp:
      sensor_noise_std: 0.02    # [m] Avia range precision (2 cm)
    limits:
      max_angular_speed: 2.0    # [rad/s] a forward-looking field of view registers fast turns poorly:
                                # faster than this is dropped as diverged rather than published

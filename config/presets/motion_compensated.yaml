# covariance_node preset: sweeps that arrive motion-compensated (the key frames of a
# LiDAR-inertial front end such as FAST-LIO2, or a driver that deskews with its IMU). What it
# changes and why: README.md here.
#   covariance_node --ros-args --params-file config/presets/motion_compensated.yaml
# Key frames 0.5 s apart: give config/presets/keyframes_2hz.yaml after it as well.
# The icp.* settings stay the shipped model's, so covariance_source auto keeps the model.
covariance_node:
  ros__parameters:
    deskew:
      mode: upstream            # not deskewed here, and the model's calibration for deskewed sweeps

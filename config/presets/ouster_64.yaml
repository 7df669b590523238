# covariance_node preset: Ouster OS0/OS1/OS2-64 (64 x 1024 or 2048 points at 10 Hz) through
# ouster-ros. What it changes and why: README.md here.
#   covariance_node --ros-args --params-file config/presets/ouster_64.yaml -r points:=/ouster/points
# The icp.* settings stay the shipped model's, so covariance_source auto keeps the model.
covariance_node:
  ros__parameters:
    deskew:
      mode: field               # ouster-ros stamps every point
      time_field: t             # uint32
      time_unit: ns
      time_reference: stamp     # from the scan's start, the header stamp
    icp:
      sensor_noise_std: 0.03    # [m] OS1 range precision (1-3 cm): the censi covariance's point noise

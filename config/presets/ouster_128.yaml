# covariance_node preset: Ouster OS0/OS1/OS2-128 (128 x 1024 or 2048 points at 10 Hz, 2-4 MB
# per scan) through ouster-ros. What it changes and why: README.md here.
#   covariance_node --ros-args --params-file config/presets/ouster_128.yaml -r points:=/ouster/points
# The icp.* settings stay the shipped model's, so covariance_source auto keeps the model.
# Scans this large need the Fast DDS profile config/fastdds_shm.xml in the driver's process.
covariance_node:
  ros__parameters:
    points_qos:
      depth: 2                  # [messages] the newest scan wins anyway; 2 of 4 MB hold less memory
    deskew:
      mode: field
      time_field: t             # uint32
      time_unit: ns
      time_reference: stamp
    icp:
      sensor_noise_std: 0.03    # [m] the censi covariance's point noise

# covariance_node preset: a 2 Hz key-frame source (the key frames of a data set such as
# nuScenes' LIDAR_TOP, or a driver or mapping front end that forwards one scan in five).
# What it changes and why: README.md here.
#   covariance_node --ros-args --params-file config/presets/keyframes_2hz.yaml
# The icp.* settings stay the shipped model's, so covariance_source auto keeps the model.
covariance_node:
  ros__parameters:
    limits:
      max_gap_s: 1.2            # [s] 0.5 s between key frames is the normal step, not a gap;
                                # one key frame lost (1.0 s) still registers
    input_window_s: 30.0        # [s] enough key frames in the window for a steady input rate

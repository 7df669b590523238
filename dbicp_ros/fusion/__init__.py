"""Fusion of the odometry with position fixes in a GTSAM pose graph (`dbicp fuse`).

The graph has one Pose3 per scan the replay registered (T_first_sensor: the pose of the
LiDAR in the frame of the first scan's LiDAR), a BetweenFactorPose3 per published pair
with one covariance method's covariance, GPSFactors of position fixes simulated from the
ground truth (with outages) and a prior that anchors the first pose at its ground truth.
It is solved in batch (Levenberg-Marquardt, `Marginals`) and incrementally (iSAM2, the
estimate a robot has online), and scored against the ground truth.

Modules, one job each:

- `conventions`: our registration tangent [rho; phi] <-> GTSAM's Pose3 tangent [omega; v];
- `inputs`: the replay folder's pairs.npz as a `FusionInput` (ConfigError when unusable);
- `fixes`: outage parsing and the simulated fixes (the same draws for every method);
- `graph`: the factor graph of one method, batch and iSAM2 solves;
- `scoring`: ATE, ATE inside the outages, NEES per dof and cover95 of a solution;
- `report`: fusion.json, fixes.csv, report.md and the plot;
- `run`: `run_fusion(folder, options)` and `write_fusion_outputs(result, out)`.

GTSAM (PyPI `gtsam`) is imported by `conventions` and `graph` only.
"""

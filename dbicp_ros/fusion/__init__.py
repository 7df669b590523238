"""Fusion of the odometry with position fixes in a GTSAM pose graph (`dbicp fuse`).

One Pose3 per registered scan (T_first_sensor), a BetweenFactorPose3 per published pair
with one covariance method's covariance, GPSFactors of position fixes simulated from the
ground truth (with outages) and a prior anchoring the first pose; solved in batch
(Levenberg-Marquardt, Marginals) and incrementally (iSAM2), scored against the ground
truth. Modules: conventions ([rho; phi] <-> GTSAM's [omega; v]), inputs, fixes, graph,
scoring, report, run. Only conventions and graph import gtsam. Details: docs/fusion.md.
"""

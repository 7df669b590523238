"""`dbicp replay` and `dbicp calibrate` as a library: replay a recording through the node's
own pipeline (dbicp_ros/pipeline.py), score every covariance method against the ground
truth and write the report (run.py, outputs.py, odometry_bag.py, fleet.py); fit the
calibration of a model on a recording and write the calibrated copy (calibrate.py)."""

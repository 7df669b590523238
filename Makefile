# Convenience aliases for the two README commands, and the fast lane.
.PHONY: setup test test-fast lint demo
setup:
	bash scripts/setup.sh
test:
	bash scripts/test.sh
# The unit tests without DDS, colcon or a shipped model (test/unit, not slow, not shipped_model).
test-fast:
	bash scripts/test.sh test/unit -m "not slow and not shipped_model" -q
lint:
	.venv/bin/python -m ruff check dbicp_ros

# The demo (docs/replay.md, docs/fusion.md): simulate a short street drive into an mcap bag
# (no download), replay it through the node's pipeline with the shipped model and the
# analytic covariances, write the report (metrics.json, plots, report.md) to
# $(DEMO_OUT)/report, then fuse the replay with simulated position fixes and one outage (the
# middle half of the drive) in a GTSAM pose graph per covariance method: $(DEMO_OUT)/fusion.
DEMO_OUT ?= demo_out
DEMO_SCANS ?= 100
DBICP ?= .venv/bin/dbicp
.PHONY: demo
demo:
	rm -rf "$(DEMO_OUT)/sim"
	$(DBICP) sim --world street --scans $(DEMO_SCANS) --seed 7 --format rosbag2 --storage mcap --out "$(DEMO_OUT)/sim"
	$(DBICP) replay "$(DEMO_OUT)/sim/rosbag2" --out "$(DEMO_OUT)/report"
	$(DBICP) fuse "$(DEMO_OUT)/report" --out "$(DEMO_OUT)/fusion" --outage 0.25,0.75

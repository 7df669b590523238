#!/usr/bin/env bash
# Run the whole dbicp_ros test suite in the virtual environment made by scripts/setup.sh.
# Every DDS participant stays on this machine; each ROS test picks its own ROS_DOMAIN_ID.
# Two pytest-xdist workers (DBICP_TEST_WORKERS, 0 for a single process): the tests over
# DDS and colcon run one at a time on one of them, each unit module on one worker
# (test/conftest.py gives the groups).
# Extra arguments go to pytest (e.g. bash scripts/test.sh -k se3).
set -euo pipefail
cd "$(dirname "$0")/.."
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export PYTHONUNBUFFERED=1
exec .venv/bin/python -m pytest -ra -n "${DBICP_TEST_WORKERS:-2}" --dist loadgroup "$@"

"""Shared fixtures: an isolated ROS 2 environment for each test that talks DDS, and the
simulated street and drive the simulator tests share (one per test module).

Layout: test/unit/<subpackage>/ mirrors dbicp_ros/ (no DDS, no colcon), test/integration/
holds the tests over real DDS and colcon, test/fixtures/ the helper modules and data the
tests share (importable by name: this file puts the folder on sys.path). Every test under
integration/ is marked `integration`; `make test-fast` runs the unit tests that are neither
`slow` nor `shipped_model`."""
from __future__ import annotations

import itertools
import os
import sys
from pathlib import Path

import pytest

TEST_ROOT = Path(__file__).resolve().parent
REPO_ROOT = TEST_ROOT.parent
FIXTURES_DIR = TEST_ROOT / "fixtures"
sys.path.insert(0, str(FIXTURES_DIR))
SHARED_DIR = REPO_ROOT.parent / "shared"
NUSCENES_DIR = SHARED_DIR / "data" / "nuscenes_lidartop_39"
FASTDDS_PROFILE = REPO_ROOT / "config" / "fastdds_shm.xml"

# Domain ids 1..100 spread by process id so that two suites on one machine do not meet;
# each call of the fixture takes the next one.
_domain_ids = itertools.count((os.getpid() % 50) * 2 + 101)


@pytest.fixture
def ros_env(monkeypatch) -> dict:
    """Environment for a DDS test: localhost discovery, a test-specific ROS_DOMAIN_ID and
    the shipped Fast DDS profile (32 MB shared-memory segment for large scans).

    The variables are set in this process (for rclpy.init in the test) and returned as a
    dict for subprocesses (nodes started as real executables)."""
    domain_id = str(next(_domain_ids) % 230)
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_DOMAIN_ID", domain_id)
    monkeypatch.setenv("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if FASTDDS_PROFILE.exists():
        monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", str(FASTDDS_PROFILE))
        monkeypatch.setenv("FASTDDS_DEFAULT_PROFILES_FILE", str(FASTDDS_PROFILE))
    return dict(os.environ)


@pytest.fixture
def nuscenes_dir() -> Path:
    """The shared real nuScenes sequence; the test is skipped where ../shared is absent."""
    if not NUSCENES_DIR.is_dir():
        pytest.skip("../shared/data/nuscenes_lidartop_39 is not present")
    return NUSCENES_DIR


@pytest.fixture
def one_torch_thread():
    """One torch thread for the test (the tensors of the tests are tiny: one thread is faster
    and immune to a busy second core); the previous count is restored afterwards, also when
    the test changed it. Modules opt in with pytest.mark.usefixtures("one_torch_thread")."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def street():
    """The simulated street world (seed 3, 300 m) of the simulator tests."""
    from dbicp_ros.sim import make_world

    return make_world("street", seed=3, length=300.0)


@pytest.fixture(scope="module")
def street_trajectory(street):
    """A 30-scan car drive along `street` at 8-12 m/s."""
    import numpy as np

    from dbicp_ros.sim import make_trajectory

    return make_trajectory(street, 30, np.random.default_rng(5), speed_range=(8.0, 12.0))


# Unit modules whose tests train, export, compile or replay networks and take seconds each:
# every test in them is `slow` (the fast lane, `make test-fast`, leaves them out).
SLOW_MODULES = frozenset({
    "unit/model/test_model.py", "unit/model/test_model_aot.py", "unit/model/test_model_runtime.py",
    "unit/covariance/test_learned_covariance.py", "unit/covariance/test_model_process.py",
    "unit/training/test_training.py", "unit/replay/test_replay.py", "unit/commands/test_evaluate_cli.py",
    "unit/dataset/test_dataset_builder.py", "unit/sim/test_sim.py", "unit/sim/test_sim_platforms_worlds.py",
})


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist reads the groups
def pytest_collection_modifyitems(config, items):
    """Mark every test under test/integration/ `integration`, and those of SLOW_MODULES `slow`.

    The groups of a parallel run (scripts/test.sh: pytest-xdist, --dist loadgroup): every
    integration test in one group, so that the tests over DDS run one at a time (they count
    the shared-memory segments of /dev/shm), and each unit module in a group of its own, so
    that its module fixtures are built once."""
    integration = TEST_ROOT / "integration"
    for item in items:
        path = Path(str(item.fspath))
        if integration in path.parents:
            item.add_marker(pytest.mark.integration)
            item.add_marker(pytest.mark.xdist_group("integration"))
            continue
        module = path.relative_to(TEST_ROOT).as_posix() if path.is_relative_to(TEST_ROOT) else str(path)
        item.add_marker(pytest.mark.xdist_group(module))
        if module in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)

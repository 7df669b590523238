"""dbicp_ros.native_threads: the OpenMP and BLAS pools of the odometry's threads limited as
configured, read back from the libraries themselves (threadpoolctl.threadpool_info inside
each thread): the normals worker of a real LidarOdometry, the replay's scan reader, a
processing thread; torch keeps its own count; 0 changes nothing; a negative count is
refused."""
from __future__ import annotations

import importlib
import threading

import numpy as np

import pytest
import torch
from threadpoolctl import threadpool_info

from dbicp_ros import cpu_affinity, native_threads
from dbicp_ros.covariance.estimators import make_covariance_estimator
from dbicp_ros.errors import ConfigError
from dbicp_ros.odometry import LidarOdometry
from dbicp_ros.pipeline import prefetched_scans
from dbicp_ros.readers.scan import Scan, ScanSequence
from dbicp_ros.registration import ICPConfig

importlib.import_module("pykdtree.kdtree")  # loads pykdtree's OpenMP runtime, which the normals use


@pytest.fixture(autouse=True)
def unlimited_afterwards():
    yield
    native_threads.configure(0)


@pytest.fixture
def default_above_one():
    """The OpenMP default of a new thread (every CPU); a limit of 1 shows only above 1."""
    default = in_new_thread(pykdtree_openmp_threads)
    if default == 1:
        pytest.skip("one CPU: the libraries' default is already one thread")
    return default


def pykdtree_openmp_threads() -> int:
    """The OpenMP thread count pykdtree's queries get in the calling thread."""
    counts = [info["num_threads"] for info in threadpool_info()
              if info["user_api"] == "openmp" and "pykdtree" in info["filepath"]]
    assert len(counts) == 1, "pykdtree's OpenMP runtime is not loaded"
    return counts[0]


def blas_threads() -> list[int]:
    return [info["num_threads"] for info in threadpool_info() if info["user_api"] == "blas"]


def in_new_thread(function):
    """function() run in a plain new thread, its result."""
    result = {}
    thread = threading.Thread(target=lambda: result.setdefault("value", function()))
    thread.start()
    thread.join()
    return result["value"]


def test_a_new_thread_starts_with_the_library_default(default_above_one):
    """Why every odometry thread limits itself: the limit is per thread in OpenMP."""
    default = default_above_one
    native_threads.configure(1)
    assert pykdtree_openmp_threads() == 1  # the calling thread
    assert in_new_thread(pykdtree_openmp_threads) == default


def test_the_normals_worker_of_the_odometry_is_limited(default_above_one):
    native_threads.configure(1)
    odometry = LidarOdometry(ICPConfig(num_samples=256, min_correspondences=10),
                             make_covariance_estimator("hessian"))
    rng = np.random.default_rng(0)
    plane = np.column_stack([rng.uniform(-10, 10, (2000, 2)), rng.normal(0.0, 0.01, 2000)])
    hill = np.column_stack([rng.uniform(-10, 10, (2000, 2)), np.zeros(2000)])
    hill[:, 2] = 0.05 * hill[:, 0] ** 2
    cloud = np.concatenate([plane, hill + [0.0, 0.0, 3.0]])
    try:
        assert odometry.process(cloud, 0.0) is None  # the reference: its normals deferred
        assert odometry._normals_worker is not None
        seen = odometry._normals_worker.submit(lambda: (pykdtree_openmp_threads(), blas_threads())).result()
        assert odometry.process(cloud, 0.1) is not None  # a registration against those normals
    finally:
        odometry.close()
    assert seen[0] == 1 and set(seen[1]) == {1}


def test_the_replay_reader_and_a_processing_thread_are_limited(default_above_one):
    native_threads.configure(1)

    class Sequence(ScanSequence):
        def _read_frame(self, k):
            return np.zeros((1, 3)), {"omp": np.array([float(pykdtree_openmp_threads())])}

    seq = Sequence(np.array([0.0, 0.1]), "lidar", "threads")
    assert [scan.extra["omp"][0] for _, scan, _ in prefetched_scans(seq, range(2))] == [1.0, 1.0]

    def processing():
        cpu_affinity.start_processing_thread()
        return pykdtree_openmp_threads()

    assert in_new_thread(processing) == 1
    assert isinstance(seq[0], Scan)


def test_torch_keeps_its_own_thread_count(default_above_one):
    before = torch.get_num_threads()
    native_threads.configure(1)
    torch.set_num_threads(2)  # what model_threads = 2 does, after the limit as in the node
    try:
        with cpu_affinity.worker_pool("test-torch") as pool:
            def torch_threads():
                torch.ones(64, 64).sum()  # torch sets its count in this thread at its first op
                return torch.get_num_threads(), pykdtree_openmp_threads()
            assert pool.submit(torch_threads).result() == (2, 1)
    finally:
        torch.set_num_threads(before)


def test_zero_leaves_the_libraries_alone(default_above_one):
    default = default_above_one
    native_threads.configure(0)
    with cpu_affinity.worker_pool("test-default") as pool:
        assert pool.submit(pykdtree_openmp_threads).result() == default
    assert native_threads.describe() == "library defaults"
    native_threads.configure(1)
    assert native_threads.describe() == "1 thread per OpenMP and BLAS pool"


def test_a_negative_count_is_refused():
    with pytest.raises(ConfigError, match="library_threads must be >= 0"):
        native_threads.configure(-1)

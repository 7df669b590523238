"""dbicp_ros.cpu_affinity: the processing thread and the worker pools pinned as configured,
read back from the kernel (os.sched_getaffinity of each thread), and refused CPUs."""
from __future__ import annotations

import os
import threading

import pytest

from dbicp_ros import cpu_affinity
from dbicp_ros.errors import ConfigError
from dbicp_ros.settings import settings_from_parameters

ALLOWED = sorted(os.sched_getaffinity(0))
FIRST, LAST = ALLOWED[0], ALLOWED[-1]


@pytest.fixture(autouse=True)
def unpinned_afterwards():
    yield
    cpu_affinity.configure(None, None)


def masks_seen_by_a_processing_thread() -> tuple[set[int], set[int]]:
    """(the mask of a new thread after start_processing_thread, the mask of a worker_pool
    thread started from it), as the node's processing thread starts its workers."""
    seen = {}

    def processing():
        cpu_affinity.start_processing_thread()
        seen["processing"] = os.sched_getaffinity(0)
        with cpu_affinity.worker_pool("test-worker") as pool:
            seen["worker"] = pool.submit(os.sched_getaffinity, 0).result()

    thread = threading.Thread(target=processing)
    thread.start()
    thread.join()
    return seen["processing"], seen["worker"]


def test_processing_thread_and_workers_are_pinned_apart():
    cpu_affinity.configure(FIRST, LAST)
    assert masks_seen_by_a_processing_thread() == ({FIRST}, {LAST})
    assert os.sched_getaffinity(0) == set(ALLOWED)  # the calling thread is left alone


def test_workers_of_a_pinned_processing_thread_get_the_whole_mask_back():
    cpu_affinity.configure(FIRST, None)
    assert masks_seen_by_a_processing_thread() == ({FIRST}, set(ALLOWED))


def test_nothing_is_pinned_unless_configured():
    cpu_affinity.configure(None, None)
    assert masks_seen_by_a_processing_thread() == (set(ALLOWED), set(ALLOWED))
    cpu_affinity.configure(None, LAST)
    assert masks_seen_by_a_processing_thread() == (set(ALLOWED), {LAST})


def test_a_cpu_this_process_may_not_use_is_refused():
    outside = max(ALLOWED) + 1
    with pytest.raises(ConfigError, match=rf"cpu_affinity.workers is CPU {outside}.*may run only on CPUs"):
        cpu_affinity.configure(FIRST, outside)
    with pytest.raises(ConfigError, match=r"cpu_affinity.processing"):
        cpu_affinity.configure(outside, None)


def test_parameters_default_to_not_pinned_and_reject_below_minus_one():
    settings = settings_from_parameters({})
    assert settings.cpu_affinity.processing_cpu is None and settings.cpu_affinity.worker_cpu is None
    pinned = settings_from_parameters({"cpu_affinity.processing": 0, "cpu_affinity.workers": 1})
    assert (pinned.cpu_affinity.processing_cpu, pinned.cpu_affinity.worker_cpu) == (0, 1)
    with pytest.raises(ConfigError, match="cpu_affinity.workers"):
        settings_from_parameters({"cpu_affinity.workers": -2})

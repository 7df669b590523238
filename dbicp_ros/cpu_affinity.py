"""Where the odometry's threads run: optional pinning of the processing thread and of its
worker threads to CPUs (Linux `sched_setaffinity`; CPU numbers as `os.sched_getaffinity`
lists them).

The odometry has one processing thread (the node's `dbicp_processing`: decoding, ICP, the
network) and single-thread workers started from it: a scan's deferred normals
(`LidarOdometry`) and the learned model's grouping of the reading beside ICP
(`model.runtime.InferenceNetwork`). Both pools are made by `worker_pool`. Unpinned, on the
2-core development machine, ICP's wall time exceeded its CPU time by 3.7 ms a scan in model
mode. Pinned apart, the excess was 0.24 ms (docs/benchmarks.md, fifth round). The threads
starting here also limit their native libraries' pools (dbicp_ros.native_threads).

`configure(processing_cpu, worker_cpu)` (the node, from its `cpu_affinity.*` parameters,
before its processing thread starts) records the choice; the processing thread calls
`start_processing_thread()` first; every pool made by `worker_pool` afterwards pins its thread
when it starts. None leaves a thread where the operating system puts it. A worker is never
left on a pinned processing thread's CPU only by inheritance: a thread inherits its
creator's mask, so with only the processing thread pinned, workers get the process's whole
mask back. Nothing is pinned unless `configure` was called (the replay, the tests, the data
set builder), and the process's own mask is never changed.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

from dbicp_ros import native_threads
from dbicp_ros.errors import ConfigError

_processing_cpus: frozenset[int] | None = None
_worker_cpus: frozenset[int] | None = None


def allowed_cpus() -> frozenset[int]:
    """The CPUs this process may run on."""
    return frozenset(os.sched_getaffinity(0))


def configure(processing_cpu: int | None, worker_cpu: int | None) -> None:
    """Pin the processing thread to `processing_cpu` and the workers to `worker_cpu` (None:
    not pinned). ConfigError for a CPU this process may not run on."""
    global _processing_cpus, _worker_cpus
    allowed = allowed_cpus()
    for cpu, name in ((processing_cpu, "cpu_affinity.processing"), (worker_cpu, "cpu_affinity.workers")):
        if cpu is not None and cpu not in allowed:
            raise ConfigError(f"parameter {name} is CPU {cpu}, but this process may run only on CPUs "
                              f"{sorted(allowed)} (os.sched_getaffinity); use one of them or -1")
    _processing_cpus = None if processing_cpu is None else frozenset({processing_cpu})
    if worker_cpu is not None:
        _worker_cpus = frozenset({worker_cpu})
    else:  # undo what a pinned processing thread would pass on to the threads it starts
        _worker_cpus = allowed if processing_cpu is not None else None


def start_processing_thread() -> None:
    """Called first by the processing thread: pin it as `configure` said (nothing if not)
    and limit its native libraries' pools (native_threads)."""
    _start_thread(_processing_cpus)


def worker_cpus() -> frozenset[int] | None:
    """The CPUs `configure` gave the workers (None: not pinned); the learned model's own
    process (dbicp_ros.covariance.model_process) runs there too."""
    return _worker_cpus


def worker_pool(thread_name_prefix: str) -> ThreadPoolExecutor:
    """A one-thread pool whose thread, when it starts, pins itself as `configure` said and
    limits its native libraries' pools (native_threads)."""
    return ThreadPoolExecutor(max_workers=1, thread_name_prefix=thread_name_prefix,
                              initializer=_start_thread, initargs=(_worker_cpus,))


def _start_thread(cpus: frozenset[int] | None) -> None:
    if cpus is not None:
        os.sched_setaffinity(0, cpus)
    native_threads.limit_this_thread()

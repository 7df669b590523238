"""Where the odometry's threads run: optional pinning of the processing thread and of its
worker threads to CPUs (Linux `sched_setaffinity`; CPU numbers as `os.sched_getaffinity`
lists them).

Pinned apart, the processing thread (decoding, ICP, the network) and its single-thread
workers (deferred normals, the model's grouping beside ICP) stop competing for one core.
`configure(processing_cpu, worker_cpu)` records the choice, the processing thread calls
`start_processing_thread()`, and every pool made by `worker_pool` pins its thread when it
starts. Nothing is pinned unless `configure` was called; the process's own mask is never
changed.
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

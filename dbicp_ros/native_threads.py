"""How many threads the native libraries' own pools start inside the odometry's threads:
OpenMP (pykdtree's neighbour queries of the normals) and BLAS (OpenBLAS under numpy and
scipy), set through threadpoolctl. torch's own count is `model_threads`
(torch.set_num_threads) and is left to it.

Why: after a parallel call an OpenMP team keeps spinning for a while, waiting for more
work, on the cores the other threads need (ICP, the model's grouping worker, DDS). On the
2-core development machine, with the model at N = 20, one thread per pool took 3-5 ms less
CPU and 2-4 ms less wall time a scan than the defaults in `benchmarks/bench_pipeline.py`
(docs/benchmarks.md, sixth round); the node's latency from outside did not change beyond
the noise. The queries are of 2,048 samples and gain little from a second thread.

How: `configure(threads)` (the node and the replay, from the `library_threads` parameter,
before they load the model or start a thread) records the count and limits the calling
thread. Every thread that does odometry work calls `limit_this_thread()` first: the pools of
`cpu_affinity.worker_pool` when they start, the node's processing thread. OpenMP's count is
a per-thread setting (a thread starts with the library's default, every CPU); BLAS's is the
process's. torch sets its own OpenMP count in each thread at its first operation there,
after this limit, so `model_threads` still decides torch's. Nothing is limited unless
`configure` was called with a count (0: the libraries' defaults).
"""
from __future__ import annotations

from threadpoolctl import ThreadpoolController

from dbicp_ros.errors import ConfigError

_threads: int | None = None


def configure(threads: int) -> None:
    """Limit the OpenMP and BLAS pools of every thread that calls `limit_this_thread` (and
    of the calling one, now) to `threads`; 0 leaves the libraries' defaults. ConfigError for
    a negative count."""
    global _threads
    if int(threads) < 0:
        raise ConfigError(f"parameter library_threads must be >= 0 (0: the libraries' defaults), got {threads}")
    _threads = int(threads) or None
    limit_this_thread()


def limit_this_thread() -> None:
    """Apply the configured limit in the calling thread; nothing when none is configured."""
    if _threads is not None:
        ThreadpoolController().select(user_api=["openmp", "blas"]).limit(limits=_threads)


def describe() -> str:
    """"1 thread per OpenMP and BLAS pool" or "library defaults" (start log, /diagnostics)."""
    if _threads is None:
        return "library defaults"
    return f"{_threads} thread{'s' if _threads > 1 else ''} per OpenMP and BLAS pool"

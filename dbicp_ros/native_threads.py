"""How many threads the native libraries' own pools start inside the odometry's threads:
OpenMP (pykdtree's neighbour queries of the normals) and BLAS (OpenBLAS under numpy and
scipy), set through threadpoolctl; torch's own count is `model_threads`.

One thread per pool keeps idle OpenMP teams from spinning on the cores that ICP, the model
and DDS need (see docs/benchmarks.md). `configure(threads)` (from `library_threads`)
records the count; every thread that does odometry work calls `limit_this_thread()`
first. Nothing is limited unless `configure` was called with a count (0: the defaults).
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

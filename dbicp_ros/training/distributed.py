"""Multi-process training with torch.distributed: process group set-up, spawning, and the
few collectives the trainer needs.

Two ways to start N processes, both running `trainer.train` with DistributedDataParallel:
`torchrun --nproc_per_node N -m dbicp_ros.commands.train ...` (or a cluster launcher that
sets RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR, MASTER_PORT; `context_from_env` reads them,
init_method "env://"), or `dbicp train --nproc N` (`spawn` starts N local processes on a
free localhost port). Backend "auto": NCCL when training on CUDA, gloo otherwise. Only rank
0 writes files; every rank computes the same validation metrics from predictions gathered
from all ranks.
"""
from __future__ import annotations

import os
import socket
import sys
from dataclasses import dataclass
from datetime import timedelta
from typing import Any, Callable

import torch
import torch.distributed as dist

from dbicp_ros.errors import ConfigError

BACKENDS = ("auto", "gloo", "nccl")
_TIMEOUT = timedelta(minutes=30)


@dataclass(frozen=True)
class DistContext:
    """This process's place in the run: rank, world size, local rank (its GPU index)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


SINGLE = DistContext()


def context_from_env() -> DistContext | None:
    """The context torchrun (or another launcher) describes in RANK / WORLD_SIZE /
    LOCAL_RANK, or None when the variables are absent."""
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return None
    try:
        rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
        local = int(os.environ.get("LOCAL_RANK", rank))
    except ValueError:
        raise ConfigError("RANK, WORLD_SIZE and LOCAL_RANK must be integers") from None
    if world < 1 or not 0 <= rank < world:
        raise ConfigError(f"invalid RANK={rank} / WORLD_SIZE={world}")
    return DistContext(rank=rank, world_size=world, local_rank=local)


def resolve_backend(backend: str, device: torch.device) -> str:
    if backend not in BACKENDS:
        raise ConfigError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        return "nccl" if device.type == "cuda" else "gloo"
    return backend


def init_process_group(context: DistContext, backend: str, init_method: str = "env://") -> None:
    """Join the process group (a no-op for a single process)."""
    if context.distributed and not dist.is_initialized():
        dist.init_process_group(backend=backend, init_method=init_method, rank=context.rank,
                                world_size=context.world_size, timeout=_TIMEOUT)


def shutdown() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def free_port() -> int:
    """A TCP port free on localhost now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def spawn(nproc: int, target: Callable[..., Any], args: tuple, backend: str) -> None:
    """Run `target(*args, context)` in `nproc` new local processes joined in one process
    group on localhost. Raises (after stopping the others) when any process fails."""
    if int(nproc) != nproc or nproc < 1:
        raise ConfigError(f"nproc must be a positive integer, got {nproc}")
    import torch.multiprocessing as mp

    port = free_port()
    mp.start_processes(_spawned_entry, args=(int(nproc), port, backend, target, args),
                       nprocs=int(nproc), join=True, start_method="spawn")


def _spawned_entry(rank: int, world_size: int, port: int, backend: str, target, args) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank))
    target(*args, DistContext(rank=rank, world_size=world_size, local_rank=rank), backend)
    # Done (run folder written, process group destroyed): leave without the interpreter's
    # teardown, which can race gloo's worker threads and abort the process ("terminate
    # called without an active exception", SIGABRT: seen once in a CI run of the two-process
    # test after a finished training). An exception above still reaches torch's spawn.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


# -- collectives (identity for a single process) --------------------------------------------

def _collective_device() -> torch.device:
    """NCCL reduces CUDA tensors only; gloo CPU tensors."""
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def all_sum(context: DistContext, values: list[float]) -> list[float]:
    """Element-wise sum of `values` over the ranks (float64)."""
    if not context.distributed:
        return [float(v) for v in values]
    tensor = torch.tensor(values, dtype=torch.float64, device=_collective_device())
    dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    return tensor.cpu().tolist()


def any_rank(context: DistContext, flags: list[bool]) -> list[bool]:
    """Element-wise OR of `flags` over the ranks, so every rank takes the same decision."""
    if not context.distributed:
        return [bool(f) for f in flags]
    tensor = torch.tensor([int(bool(f)) for f in flags], dtype=torch.int64, device=_collective_device())
    dist.all_reduce(tensor, op=dist.ReduceOp.MAX)
    return [bool(v) for v in tensor.cpu().tolist()]


def gather_objects(context: DistContext, value: Any) -> list:
    """[value of rank 0, value of rank 1, ...] on every rank (picklable values)."""
    if not context.distributed:
        return [value]
    gathered: list = [None] * context.world_size
    dist.all_gather_object(gathered, value)
    return gathered


def broadcast_buffers(context: DistContext, module: torch.nn.Module) -> None:
    """Copy rank 0's buffers (BatchNorm running statistics) to every rank. DDP broadcasts
    them before each forward, but the last training step leaves each rank with its own
    update; this makes validation and the saved state identical on all ranks."""
    if not context.distributed:
        return
    for buffer in module.buffers():
        dist.broadcast(buffer.data, src=0)


def barrier(context: DistContext) -> None:
    if context.distributed:
        dist.barrier()

"""Data-parallel training on torch.distributed: the process group, each rank's shard of a
batch, and the launcher behind ``unrest fit --nproc N``.

The global batch stays the one-process batch: every rank draws all of it from the step's
generator and keeps its contiguous block of rows (``shard``). A loss over a shard divides by
the whole batch's weight, not the shard's, so the ranks' losses add up to the one-process
loss and their gradients to its gradient (the trainer undoes DDP's averaging). Rank 0 alone
writes files; the others read the same checkpoints.

A process joins a group when its environment names one (``WORLD_SIZE`` > 1, as torchrun and
``launch`` set it): gloo on the CPU, NCCL on GPUs, each rank on its local GPU.
"""

from __future__ import annotations

import contextlib
import datetime
import os
import socket
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import torch
import torch.distributed as dist
from torch import nn

from unrest.config import ConfigError

T = TypeVar("T")

TIMEOUT = datetime.timedelta(hours=12)
"""How long a rank waits in a collective. The stages that are not data-parallel (the
uncertainty labelling, ...) run on rank 0 while the others wait at a barrier, for hours on a
large dataset; torch's default (10 to 30 minutes) would end the run there."""

_solo = False  # rank 0 runs a stage alone (``solo``): its trainings see a world of one


def rank() -> int:
    return dist.get_rank() if dist.is_initialized() else 0


def world() -> int:
    """The processes a training's batch is shared by: 1 outside a group and inside ``solo``."""
    return dist.get_world_size() if dist.is_initialized() and not _solo else 1


def is_main() -> bool:
    """Whether this process writes the run's files (rank 0, or the only process)."""
    return rank() == 0


def check_batch(batch_size: int, n: int | None = None) -> None:
    """Refuse a batch that does not split into equal shards over ``n`` processes (default:
    this training's world): unequal ones would not add up to the one-process step."""
    n = world() if n is None else n
    if batch_size % n:
        raise ConfigError(
            f"batch_size {batch_size} does not split over {n} processes; use a multiple of {n}"
        )


def shard(x: T, dim: int = 0) -> T:
    """This rank's contiguous block of ``x`` (an array or tensor) along ``dim``."""
    n = world()
    if n == 1:
        return x
    size = x.shape[dim]  # type: ignore[attr-defined]
    if size % n:
        raise ConfigError(f"{size} rows do not split over {n} processes")
    block = size // n
    index = (slice(None),) * dim + (slice(rank() * block, (rank() + 1) * block),)
    return x[index]  # type: ignore[index]


def total(value: torch.Tensor) -> torch.Tensor:
    """The sum of ``value`` over the ranks (a detached copy): the batch's loss from theirs."""
    value = value.detach().clone()
    if world() > 1:
        dist.all_reduce(value)
    return value


def barrier() -> None:
    if world() > 1:
        dist.barrier()


def from_main(value: T) -> T:
    """Rank 0's ``value`` on every rank (a decision only rank 0 may take, reading its files)."""
    if world() == 1:
        return value
    box = [value]
    dist.broadcast_object_list(box, src=0)
    return box[0]


@contextlib.contextmanager
def solo() -> Iterator[None]:
    """Rank 0 works alone for the block (the others wait at a barrier after it)."""
    global _solo
    previous, _solo = _solo, True
    try:
        yield
    finally:
        _solo = previous


def data_parallel(module: nn.Module, device: torch.device) -> nn.Module:
    """``module`` under DDP when there are several ranks, else itself. The models build only
    the parameters they read, so DDP does not look for unused ones (an extra pass over the
    graph every step); one left without a gradient fails the next step, naming it."""
    if world() == 1:
        return module
    ids = [device] if device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(module, device_ids=ids)


@contextlib.contextmanager
def process_group(device: torch.device) -> Iterator[torch.device]:
    """Join the group the environment names for the block, and yield this rank's device (its
    local GPU where ``device`` is a GPU); with no group named, ``device`` as given."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or dist.is_initialized():
        yield device
        return
    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo", timeout=TIMEOUT)
    try:
        yield device
    finally:
        dist.destroy_process_group()


def launch(nproc: int, fn: Callable[..., Any], *args: Any) -> None:
    """Run ``fn(*args)`` in ``nproc`` local processes forming one group (as torchrun would)."""
    import torch.multiprocessing as mp

    with socket.socket() as s:  # a free port for the group's rendezvous
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.start_processes(_worker, args=(nproc, port, fn, args), nprocs=nproc, start_method="spawn")


def _worker(local_rank: int, nproc: int, port: int, fn: Callable[..., Any], args: Any) -> None:
    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        RANK=str(local_rank),
        LOCAL_RANK=str(local_rank),
        WORLD_SIZE=str(nproc),
        LOCAL_WORLD_SIZE=str(nproc),
    )
    fn(*args)

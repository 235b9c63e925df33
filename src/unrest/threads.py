"""How many intra-op threads torch gets: from the size of the work and the cores this process
really has.

Why: torch's default is one thread per CPU of the machine, and its pool waits for its slowest
thread at every op. When another process holds a core, that thread runs only in the slices
the scheduler gives it, so every op stalls: a tiny training step took 0.26 s on 1 thread and
3.2 s on 2 beside other jobs (benchmarks/README.md), and ``make demo`` 8.6x its idle time.
Small models have little to gain even on idle cores: most of their ops (LayerNorms,
softmaxes, matmuls over 32-wide rows) last about as long as waking a second thread.

The rule, first match wins:

1. an explicit request (``unrest --threads N``; it holds for the rest of the process);
2. ``UNREST_THREADS=N``, then ``OMP_NUM_THREADS=N`` (``UNREST_THREADS=0`` defers to what follows;
   ``UNREST_THREADS=default`` or ``--threads -1`` leaves torch's own default, for comparisons);
   an explicit count is capped at the cores this process has: more only stalls every op, and
   a count in the millions makes torch start threads until the machine can fork no more;
3. 1 thread for small work (``training_work`` below ``SMALL_WORK``), or where this process
   has one core (affinity, cgroup CPU quota);
4. else the cores this process has that other processes leave idle, at least 1 and at most
   ``MAX_THREADS``: measured over ``SAMPLE_SECONDS`` from ``/proc/stat`` (the machine's busy
   CPU time less this process's own), else from the 1-minute load average less this process's
   own part. The sample comes first because the load average lags: a job that ended a minute
   ago still reads as most of a busy core (the thread benchmark's "after" demo chose 1 thread
   on an idle machine for that reason: benchmarks/README.md, "Thread policy").

This module imports only the standard library and torch, so any module may use it.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch

log = logging.getLogger(__name__)

SMALL_WORK = 5e7
"""Parameters x windows per optimiser step below which one thread is used. The tiny preset's
largest model, the two K = 5 return ensembles (2.8e5 parameters x batch 64 = 1.8e7), is small;
the paper's policy (8.2e5 x 256 = 2.1e8) and return ensembles (8.0e6 x 256) are not."""

MAX_THREADS = 8
"""Beyond this the paper-size models' matmuls (128 wide) gain little from more threads."""

TORCH_DEFAULT = -1
"""``requested`` value (``--threads -1``, ``UNREST_THREADS=default``): leave torch's default."""

SAMPLE_SECONDS = 0.25
"""How long the ``/proc/stat`` sample of the other processes' CPU use lasts: long enough to
average over a busy process's scheduling slices, short beside any training it sizes."""

PROC_STAT = Path("/proc/stat")
CGROUP_ROOT = Path("/sys/fs/cgroup")
PROC_CGROUP = Path("/proc/self/cgroup")
LOAD_TAU = 60.0  # seconds: the kernel's damping of the 1-minute load average

_TORCH_DEFAULT_THREADS = torch.get_num_threads()  # before anything here changes it


@dataclass(frozen=True)
class ThreadChoice:
    threads: int
    reason: str
    torch_default: bool = False  # leave torch's pools as torch set them

    def __str__(self) -> str:
        return f"threads: {self.threads} ({self.reason})"


@dataclass
class _State:
    """Per process: the standing request, the last choice logged, and this process's own part
    of the load average, tracked as the kernel damps it."""

    request: int = 0
    logged: ThreadChoice | None = None
    interop_tried: bool = False
    wall: float = 0.0
    cpu: float = 0.0
    own_load: float = 0.0


def _cpu_seconds() -> float:
    t = os.times()  # this process's threads and its reaped children (finished workers)
    return t.user + t.system + t.children_user + t.children_system


_state = _State(wall=time.monotonic(), cpu=_cpu_seconds())


def training_work(module: torch.nn.Module, batch_size: int) -> int:
    """A training step's size: parameters x windows per step, proportional to its matmul
    FLOPs per token (about 6x that per token of the window)."""
    return sum(p.numel() for p in module.parameters()) * batch_size


def _quota_in(directory: Path) -> float | None:
    """The CPU quota of one cgroup directory in cores (v2 ``cpu.max``, v1 ``cfs_quota_us``)."""
    try:
        v2 = directory / "cpu.max"
        if v2.is_file():
            quota, period = v2.read_text().split()[:2]
            return None if quota == "max" else int(quota) / int(period)
        v1 = directory / "cpu.cfs_quota_us"
        if v1.is_file():
            quota_us = int(v1.read_text())
            period_us = int((directory / "cpu.cfs_period_us").read_text())
            return None if quota_us <= 0 else quota_us / period_us
    except (OSError, ValueError, ZeroDivisionError):
        return None
    return None


def cgroup_cpu_limit(root: Path = CGROUP_ROOT, own: Path = PROC_CGROUP) -> float | None:
    """This process's CPU quota in cores: the tightest of the quotas of its cgroups (v2, and v1
    ``cpu`` controllers), from its own cgroup up to the mount's root (a container sees its own
    cgroup as that root); None where no quota is set."""
    bases: list[tuple[Path, str]] = [(root, "/")]
    try:
        for line in own.read_text().splitlines():
            _, controllers, path = line.split(":", 2)
            if controllers == "":
                bases.append((root, path))
            elif "cpu" in controllers.split(","):
                bases.append((root / controllers, path))
    except (OSError, ValueError):
        pass
    limits = []
    for base, path in bases:
        directory = base / path.strip("/")
        while True:
            limit = _quota_in(directory)
            if limit is not None:
                limits.append(limit)
            if directory == base or base not in directory.parents:
                break
            directory = directory.parent
    return min(limits) if limits else None


def _affinity() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def available_cores(root: Path = CGROUP_ROOT, own: Path = PROC_CGROUP) -> int:
    """The cores this process gets: its CPU affinity bounded by its cgroup quota (rounded
    down), at least 1. ``os.cpu_count()`` counts the machine's, which a container or a
    ``taskset`` may not give."""
    cores = _affinity()
    limit = cgroup_cpu_limit(root, own)
    if limit is not None:
        cores = min(cores, math.floor(limit))
    return max(1, cores)


def _others_load() -> float | None:
    """The 1-minute load average less this process's own part (its CPU use, damped as the
    kernel damps the load); None where the platform has no load average."""
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):
        return None
    wall, cpu = time.monotonic(), _cpu_seconds()
    elapsed = wall - _state.wall
    if elapsed > 0:
        decay = math.exp(-elapsed / LOAD_TAU)
        rate = (cpu - _state.cpu) / elapsed
        _state.own_load = _state.own_load * decay + rate * (1.0 - decay)
        _state.wall, _state.cpu = wall, cpu
    return max(0.0, load - _state.own_load)


def _machine_jiffies(stat: Path) -> tuple[int, int] | None:
    """(busy, total) CPU time of the whole machine since boot, in clock ticks, from the
    ``cpu`` line of ``/proc/stat`` (idle and iowait are not busy; guest time is already in
    user and nice, so it is left out)."""
    try:
        fields = stat.read_text().split("\n", 1)[0].split()
        if fields[0] != "cpu":
            return None
        ticks = [int(v) for v in fields[1:9]]  # user nice system idle iowait irq softirq steal
    except (OSError, ValueError, IndexError):
        return None
    total = sum(ticks)
    return total - ticks[3] - ticks[4], total


def _others_busy(seconds: float = SAMPLE_SECONDS, stat: Path = PROC_STAT) -> float | None:
    """How many of the machine's CPUs other processes kept busy over the next ``seconds``
    (this process sleeps meanwhile; its own threads' use is subtracted), or None where
    ``/proc/stat`` is not there."""
    before, own = _machine_jiffies(stat), _cpu_seconds()
    if before is None:
        return None
    time.sleep(seconds)
    after, own = _machine_jiffies(stat), _cpu_seconds() - own
    if after is None or after[1] <= before[1]:
        return None
    cpus = os.cpu_count() or 1
    busy = (after[0] - before[0]) / (after[1] - before[1]) * cpus  # busy CPUs, all processes
    return max(0.0, busy - own / seconds)


def idle_cores(load: float | None = None) -> float | None:
    """Of the CPUs this process may run on, how many other processes leave idle: their busy
    CPUs (``load``; when None, ``/proc/stat`` sampled now, else the 1-minute load average)
    spread over the machine's CPUs. None when neither can be read."""
    if load is None:
        load = _others_busy()
    if load is None:
        load = _others_load()
    if load is None:
        return None
    mine = _affinity()
    return mine - load * mine / (os.cpu_count() or mine)


def _parse_env(text: str) -> int:
    if text == "default":
        return TORCH_DEFAULT
    if not text.isdigit():
        raise ValueError(f"UNREST_THREADS={text!r}: expected a number of threads, 0 or 'default'")
    return int(text)


def _explicit(value: int, source: str, cores: int | None) -> ThreadChoice:
    if value == TORCH_DEFAULT:
        return ThreadChoice(_TORCH_DEFAULT_THREADS, f"torch's default, {source}", True)
    if value < TORCH_DEFAULT:
        raise ValueError(f"{source}: {value} threads; expected a count, 0 or {TORCH_DEFAULT}")
    cores = available_cores() if cores is None else cores
    if value > cores:
        return ThreadChoice(
            cores, f"{source} ({value}), capped at the {cores} cores this process has"
        )
    return ThreadChoice(value, source)


def choose_threads(
    work_size: float | None = None,
    *,
    requested: int = 0,
    environ: Mapping[str, str] | None = None,
    cores: int | None = None,
    idle: float | None = None,
) -> ThreadChoice:
    """The thread count for work of ``work_size`` (``training_work``; None: unknown), by the
    module's rule. ``requested`` > 0 is an explicit count, ``TORCH_DEFAULT`` torch's default,
    0 the rule. ``environ``, ``cores`` (``available_cores``) and ``idle`` (``idle_cores``) are
    read from the process where None."""
    if requested:
        return _explicit(requested, "requested", cores)
    env = os.environ if environ is None else environ
    text = env.get("UNREST_THREADS", "").strip()
    if text and (value := _parse_env(text)):
        return _explicit(value, f"UNREST_THREADS={text}", cores)
    omp = env.get("OMP_NUM_THREADS", "").split(",")[0].strip()
    if omp.isdigit() and int(omp) > 0:  # torch read it too; anything else torch ignores
        return _explicit(int(omp), f"OMP_NUM_THREADS={omp}", cores)
    cores = available_cores() if cores is None else cores
    where = f"{cores} core" + ("s" if cores > 1 else "")
    if work_size is not None and work_size < SMALL_WORK:
        return ThreadChoice(1, f"small model, {where}")
    if cores == 1:
        return ThreadChoice(1, where)
    idle = idle_cores() if idle is None else idle
    free = cores if idle is None else math.floor(idle + 0.5)
    threads = max(1, min(cores, free, MAX_THREADS))
    spare = "" if idle is None else f", {max(0.0, idle):.1f} idle"
    size = "" if work_size is None else "large model, "
    return ThreadChoice(threads, f"{size}{where}{spare}")


def apply_thread_policy(
    work_size: float | None = None, *, requested: int | None = None
) -> ThreadChoice:
    """Set torch's intra-op threads by ``choose_threads`` and return the choice; the
    inter-op pool too, if it has not started yet. A ``requested`` count (the CLI's
    ``--threads``; 0: the rule) stands for every later call in the process that passes none.
    The choice is logged at INFO when it changes."""
    request = _state.request if requested is None else requested
    choice = choose_threads(work_size, requested=request)
    _state.request = request
    if torch.get_num_threads() != choice.threads:
        torch.set_num_threads(choice.threads)
    if not _state.interop_tried and not choice.torch_default:
        _state.interop_tried = True
        # Refused once inter-op work has run or the count was set before: then it stays.
        with contextlib.suppress(RuntimeError):
            torch.set_num_interop_threads(choice.threads)
    level = logging.INFO if choice != _state.logged else logging.DEBUG
    log.log(level, "%s", choice)
    _state.logged = choice
    return choice


__all__ = [
    "MAX_THREADS",
    "SMALL_WORK",
    "TORCH_DEFAULT",
    "ThreadChoice",
    "apply_thread_policy",
    "available_cores",
    "cgroup_cpu_limit",
    "choose_threads",
    "idle_cores",
    "training_work",
]

"""Evaluation in worker processes that may crash or hang without losing finished episodes.

Each worker keeps the envs and policy of its current ``Setting`` and runs lockstep batches of
episodes of that setting (``run_group``), rebuilding only when it is handed another setting,
so that one pool serves a whole benchmark. A worker's ``n_envs`` envs share one batched policy
call per step; an env that holds fewer per process (the town) runs each in an env process the
worker starts and steps (``unrest.evaluation.env_processes``). The parent:

* hands each idle worker a batch of up to ``n_envs`` jobs (``next_batch``), preferring its
  current setting;
* restarts a worker whose process died (an exception it could not report, a segfault, a
  SUMO process killed under it) or that sent nothing for ``episode_timeout`` seconds;
* charges one attempt to every episode that worker had in flight, or to the one episode whose
  step raised or whose env process died (the worker reports it, and restarts its envs); an
  episode is retried once and then recorded as failed with the reason;
* raises, in this process, the error of a worker that cannot build its env or policy (an
  unknown env, a bad planner override, corrupt weights): no episode of that setting could
  run, so the command fails at once as it does with ``workers=0``;
* writes each result as it arrives, so a finished episode is never lost, whatever happens
  to the workers afterwards.

Workers start with the "spawn" method: libsumo holds one simulation per process, and forking
a process that runs torch threads is unsafe. Workers and env processes die with the process
that started them (``env_processes.die_with_parent``): a ``kill -9`` of the command leaves no
worker and no SUMO behind.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from typing import Any

import gymnasium as gym

from unrest.evaluation.env_processes import EnvProcessError, die_with_parent, picklable
from unrest.evaluation.jobs import Attempts, Job, Setting, close_envs, next_batch, run_group
from unrest.rollout import BatchPolicy
from unrest.threads import apply_thread_policy


def _worker_main(conn: Connection, n_envs: int, parent: int) -> None:
    die_with_parent(parent)
    # One worker per core: more intra-op threads would only oversubscribe the cores, which
    # slows small models by an order of magnitude (measured: 0.26 s vs 3.2 s per step).
    apply_thread_policy(requested=1)
    setting: Setting | None = None
    built: tuple[list[gym.Env], BatchPolicy] | None = None
    current = [-1]

    def started(episode: int) -> None:
        current[0] = episode
        conn.send(("start", episode))

    conn.send(("ready", None))
    while True:
        batch: list[Job] | None = conn.recv()
        if batch is None:
            break
        if batch[0].setting != setting or built is None:
            if built is not None:
                close_envs(built[0])
                built, setting = None, None
            try:
                built = batch[0].setting.build(n_envs)
            except Exception as e:  # no episode can run: the parent raises it
                conn.send(("setup", picklable(e)))
                continue
            setting = batch[0].setting
        try:
            run_group(
                setting,
                batch,
                n_envs,
                lambda job, row: conn.send(("result", row)),
                built=built,
                on_start=started,
            )
        except Exception as e:  # reported to the parent, which decides on a retry
            episode = current[0]
            if isinstance(e, EnvProcessError) and e.seed is not None:
                # The episode of the env process that failed, not the last one started.
                episode = e.seed - batch[0].setting.seed
            conn.send(
                ("error", (episode, f"{type(e).__name__}: {e}", traceback.format_exc(limit=5)))
            )
            if built is not None:
                close_envs(built[0])
            built, setting = None, None
        current[0] = -1
        conn.send(("idle", None))
    if built is not None:
        close_envs(built[0])


@dataclass
class _Worker:
    process: Any
    conn: Connection
    ready: bool = False
    setting: Setting | None = None
    in_flight: dict[int, Job] = field(default_factory=dict)
    last_message: float = field(default_factory=time.monotonic)


def run_in_workers(
    jobs: Sequence[Job],
    on_result: Callable[[Job, dict[str, Any]], None],
    *,
    workers: int,
    n_envs: int,
    episode_timeout: float,
) -> None:
    ctx = mp.get_context("spawn")
    pending: list[Job] = list(jobs)
    attempts = Attempts(on_result)

    def spawn() -> _Worker:
        parent, child = ctx.Pipe()
        process = ctx.Process(target=_worker_main, args=(child, n_envs, os.getpid()), daemon=True)
        process.start()
        child.close()
        return _Worker(process=process, conn=parent)

    def charge(job: Job, reason: str) -> None:
        if attempts.charge(job, reason):
            pending.insert(0, job)

    def replace(index: int, reason: str) -> None:
        worker = pool[index]
        for job in worker.in_flight.values():
            charge(job, reason)
        worker.process.kill()
        worker.process.join(timeout=10)
        worker.conn.close()
        pool[index] = spawn()

    pool = [spawn() for _ in range(max(1, min(workers, len(pending))))]
    try:
        while pending or any(w.in_flight for w in pool):
            for w in pool:
                if w.ready and not w.in_flight and pending:
                    batch = next_batch(pending, n_envs, prefer=w.setting)
                    w.setting = batch[0].setting
                    w.in_flight = {job.episode: job for job in batch}
                    w.last_message = time.monotonic()
                    w.conn.send(batch)
            wait([w.conn for w in pool] + [w.process.sentinel for w in pool], timeout=0.5)
            for i, w in enumerate(pool):
                setup_error: Exception | None = None
                with contextlib.suppress(EOFError, OSError):
                    while w.conn.poll():
                        kind, payload = w.conn.recv()
                        w.last_message = time.monotonic()
                        if kind == "ready":
                            w.ready = True
                        elif kind == "result":
                            job = w.in_flight.pop(int(payload["episode"]))
                            on_result(job, payload)
                        elif kind == "setup":
                            setup_error = payload
                        elif kind == "error":
                            episode, message, _trace = payload
                            if episode in w.in_flight:
                                charge(w.in_flight.pop(episode), message)
                            # The rest of the batch was cut short through no fault of its own.
                            pending[:0] = list(w.in_flight.values())
                            w.in_flight.clear()
                            w.setting = None
                if setup_error is not None:
                    # The env or the policy cannot be built: every episode of the setting
                    # would fail alike, so nothing is retried and the command ends here.
                    raise setup_error
                if not w.process.is_alive():
                    replace(i, f"worker died (exit code {w.process.exitcode})")
                elif w.in_flight and time.monotonic() - w.last_message > episode_timeout:
                    replace(i, f"no progress for {episode_timeout:g} s (worker hung)")
    finally:
        for w in pool:
            with contextlib.suppress(BrokenPipeError, OSError):
                w.conn.send(None)
        for w in pool:
            w.process.join(timeout=5)
            if w.process.is_alive():
                w.process.kill()

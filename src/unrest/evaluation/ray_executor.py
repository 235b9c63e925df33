"""Evaluation on a Ray cluster (``--ray-address``): the same jobs, results and retry rule.

Each batch of jobs of one setting (up to ``n_envs`` episodes of one results file) becomes a
Ray task that builds its envs and policy, runs ``run_group`` and returns its rows. A task
whose worker dies is retried once by Ray; a task that raises or exceeds ``episode_timeout``
is cancelled and its episodes are re-submitted once, then recorded as failed with the reason;
a task that cannot build its env or policy returns that error, which the driver raises.
Results are written as tasks finish, so a finished episode is never lost. Ray is an optional
extra (``pip install unrest[ray]``).
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Sequence
from typing import Any

from unrest.config import ConfigError
from unrest.evaluation.env_processes import picklable
from unrest.evaluation.jobs import Attempts, Job, close_envs, next_batch, run_group


def _run_batch(batch: list[Job], n_envs: int) -> tuple[Exception | None, list[dict[str, Any]]]:
    """The rows of the batch, or the error that building its env or policy raised (not to be
    retried: the driver raises it)."""
    from unrest.threads import apply_thread_policy

    apply_thread_policy(requested=1)  # one task per CPU, as the local workers
    rows: list[dict[str, Any]] = []
    setting = batch[0].setting
    try:
        built = setting.build(n_envs)
    except Exception as e:
        return picklable(e), rows
    try:
        run_group(setting, batch, n_envs, lambda job, row: rows.append(row), built=built)
    finally:
        close_envs(built[0])
    return None, rows


RAY_CONNECT_TIMEOUT = 5.0
"""Seconds to wait for a ``--ray-address`` to answer before refusing it (ours)."""


def check_ray_address(address: str) -> None:
    """Refuse (``ConfigError``), within seconds, a ``host:port`` (or ``ray://host:port``)
    where nothing answers: ``ray.init`` would otherwise retry it for minutes. ``local`` and
    ``auto`` (Ray finds its own cluster) are left to Ray."""
    if address in ("local", "auto"):
        return
    target = address.removeprefix("ray://")
    host, _, port = target.rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"--ray-address {address!r}: expected host:port, local or auto")
    try:
        with socket.create_connection((host, int(port)), timeout=RAY_CONNECT_TIMEOUT):
            pass
    except OSError as e:
        raise ConfigError(
            f"--ray-address {address}: nothing answers there ({e.strerror or e}); start a "
            "cluster with `ray start --head`, or use --ray-address local"
        ) from None


def run_on_ray(
    jobs: Sequence[Job],
    on_result: Callable[[Job, dict[str, Any]], None],
    *,
    address: str,
    n_envs: int,
    episode_timeout: float,
) -> None:
    try:
        import ray
    except ImportError as e:  # pragma: no cover - depends on the install
        raise RuntimeError("--ray-address needs Ray: pip install 'unrest[ray]'") from e
    started_here = not ray.is_initialized()
    if started_here:
        check_ray_address(address)
    if started_here and address == "local":
        # A local instance on loopback only, without the dashboard.
        ray.init(_node_ip_address="127.0.0.1", include_dashboard=False, log_to_driver=False)
    elif started_here:
        ray.init(address=address, log_to_driver=False)
    # As many tasks in flight as the cluster has CPUs, so that a task's clock starts when it
    # can run rather than when it queues.
    slots = max(1, int(ray.cluster_resources().get("CPU", 1)))
    remote = ray.remote(max_retries=1, num_cpus=1)(_run_batch)
    attempts = Attempts(on_result)
    pending: list[Job] = list(jobs)
    running: dict[Any, tuple[list[Job], float]] = {}

    def submit(batch: list[Job]) -> None:
        running[remote.remote(batch, n_envs)] = (batch, time.monotonic())

    def charge(batch: list[Job], reason: str) -> None:
        pending.extend(job for job in batch if attempts.charge(job, reason))

    try:
        while pending or running:
            while pending and len(running) < slots:
                submit(next_batch(pending, n_envs))
            done, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
            for ref in done:
                batch, _ = running.pop(ref)
                try:
                    setup_error, rows = ray.get(ref)
                except Exception as e:  # the task raised, or its worker died twice
                    cause = getattr(e, "cause", None) or e  # Ray wraps the task's exception
                    charge(batch, f"{type(cause).__name__}: {str(cause).splitlines()[0][:300]}")
                    continue
                if setup_error is not None:
                    raise setup_error
                by_episode = {job.episode: job for job in batch}
                for row in rows:
                    on_result(by_episode[int(row["episode"])], row)
            now = time.monotonic()
            for ref, (batch, since) in list(running.items()):
                if now - since > episode_timeout * len(batch):
                    ray.cancel(ref, force=True)
                    running.pop(ref)
                    charge(batch, f"no result within {episode_timeout:g} s per episode (hung)")
    finally:
        if started_here:
            ray.shutdown()

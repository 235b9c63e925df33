"""Evaluation jobs, and what every executor shares to run them.

A ``Job`` is one episode of one ``Setting`` (env, env kwargs, policy recipe, base seed) bound
for one results file. ``run_group`` runs a batch of jobs of one setting in lockstep (this
process, a worker process, a Ray task alike), ``next_batch`` is how the executors cut the
pending jobs into batches, and ``Attempts`` their retry rule. An env or policy that cannot
be built is not retried: every executor raises its error, as ``workers=0`` does. The executors
(``unrest.evaluation.workers``, ``unrest.evaluation.ray_executor``) import this module, and it
imports neither.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

import unrest.envs
from unrest.evaluation.env_processes import start_env_processes
from unrest.rollout import BatchPolicy, Step, lockstep


def make_envs(env_id: str, n: int, env_kwargs: dict[str, Any] | None) -> list[gym.Env]:
    return [unrest.envs.make(env_id, **(env_kwargs or {})) for _ in range(n)]


def freeze(kwargs: dict[str, Any]) -> tuple[tuple[str, Any], ...]:
    """Keyword arguments as a hashable, ordered tuple (JSON lists become tuples)."""

    def hashable(value: Any) -> Any:
        if isinstance(value, list | tuple):
            return tuple(hashable(v) for v in value)
        if isinstance(value, dict):
            return tuple(sorted((k, hashable(v)) for k, v in value.items()))
        return value

    return tuple(sorted((k, hashable(v)) for k, v in kwargs.items()))


class PolicyRecipe(Protocol):
    """Builds the batched policy for some envs; must pickle, to reach worker processes. One
    that reads the envs themselves (an expert) says so with ``reads_envs = True``."""

    def __call__(self, env_id: str, envs: Sequence[gym.Env], seed: int) -> BatchPolicy: ...


@dataclass(frozen=True)
class Setting:
    """What a worker must build to run an episode: the env and the policy (hashable)."""

    env_id: str
    env_kwargs: tuple[tuple[str, Any], ...]
    policy: PolicyRecipe
    seed: int

    def build(self, n_envs: int) -> tuple[list[gym.Env], BatchPolicy]:
        """``n_envs`` envs and their batched policy. An env that holds fewer per process (the
        town) runs each in an env process of its own (``env_processes``), so that the policy
        still sees all ``n_envs`` rows in one call; a policy that reads the envs themselves
        (``reads_envs``: an expert) gets only as many as this process can hold."""
        limit = unrest.envs.envs_per_process(self.env_id)
        kwargs = dict(self.env_kwargs)
        if limit is None or n_envs <= limit:
            envs = make_envs(self.env_id, n_envs, kwargs)
        elif getattr(self.policy, "reads_envs", False):
            envs = make_envs(self.env_id, limit, kwargs)
        else:
            envs = start_env_processes(self.env_id, n_envs, kwargs)
        try:
            return envs, self.policy(self.env_id, envs, self.seed)
        except BaseException:
            close_envs(envs)  # env processes would otherwise outlive a policy that failed
            raise


@dataclass(frozen=True)
class Job:
    """One episode to run and the JSONL file its result goes to."""

    setting: Setting
    episode: int
    out: Path
    label: tuple[tuple[str, Any], ...] = ()


class Attempts:
    """The retry rule every executor shares: an episode that fails is retried once, then
    recorded as failed with every reason it failed for."""

    MAX_ATTEMPTS = 2

    def __init__(self, on_result: Callable[[Job, dict[str, Any]], None]) -> None:
        self.on_result = on_result
        self.reasons: dict[Job, list[str]] = {}

    def charge(self, job: Job, reason: str) -> bool:
        """Count a failure of ``job``; True when it gets another attempt."""
        reasons = self.reasons.setdefault(job, [])
        reasons.append(reason)
        if len(reasons) < self.MAX_ATTEMPTS:
            return True
        self.on_result(
            job,
            {
                "episode": job.episode,
                "seed": job.setting.seed + job.episode,
                "failed": True,
                "reason": "; ".join(reasons),
                "attempts": len(reasons),
            },
        )
        return False


@dataclass
class _Episode:
    """What the result row of a running episode adds up."""

    ret: float = 0.0
    length: int = 0
    u: list[float] = field(default_factory=list)
    uncertain: int = 0


def _scalar_metrics(info: dict[str, Any]) -> dict[str, Any]:
    """The numeric / boolean entries of a final info, JSON-ready."""
    out: dict[str, Any] = {}
    for key, value in info.items():
        if key.startswith("_"):
            continue
        if isinstance(value, bool | np.bool_):
            out[key] = bool(value)
        elif isinstance(value, int | float | np.integer | np.floating):
            out[key] = float(value) if math.isfinite(float(value)) else None
        elif isinstance(value, str) and len(value) <= 64:  # e.g. why the episode ended
            out[key] = value
        elif isinstance(value, dict) and all(
            isinstance(v, int | np.integer) for v in value.values()
        ):
            out[key] = {str(k): int(v) for k, v in value.items()}
    return out


def rollout(
    envs: Sequence[gym.Env],
    policy: BatchPolicy,
    episodes: Sequence[int],
    seed: int,
    on_result: Callable[[dict[str, Any]], None],
    on_start: Callable[[int], None] | None = None,
) -> None:
    """Run ``episodes`` (indices) in lockstep over ``envs`` (``unrest.rollout.lockstep``);
    ``on_result(row)`` per finished episode: its return, length, how it ended, the numeric
    entries of its last info and, for a planner, its mean u and share of uncertain steps."""
    running: dict[int, _Episode] = {}

    def on_step(step: Step) -> None:
        episode = running.setdefault(step.episode, _Episode())
        if "u" in step.policy_info:
            episode.u.append(float(step.policy_info["u"]))
            episode.uncertain += int(bool(step.policy_info["uncertain"]))
        episode.ret += step.reward
        episode.length += 1
        if not step.last:
            return
        del running[step.episode]
        result = {
            "episode": step.episode,
            "seed": seed + step.episode,
            "return": episode.ret,
            "length": episode.length,
            "terminated": step.terminated,
            "truncated": step.truncated,
            **_scalar_metrics(step.info),
        }
        if episode.u:
            result["mean_u"] = float(np.mean(episode.u))
            result["share_uncertain"] = episode.uncertain / episode.length
        on_result(result)

    lockstep(envs, policy, episodes, seed, on_step, on_start)


def run_group(
    setting: Setting,
    group: Sequence[Job],
    n_envs: int,
    write: Callable[[Job, dict[str, Any]], None],
    built: tuple[list[gym.Env], BatchPolicy] | None = None,
    on_start: Callable[[int], None] | None = None,
) -> None:
    """Run jobs of one setting in lockstep over ``n_envs`` envs (built here unless given)."""
    envs, policy = built if built is not None else setting.build(n_envs)
    by_episode = {job.episode: job for job in group}
    try:
        rollout(
            envs,
            policy,
            [job.episode for job in group],
            setting.seed,
            lambda row: write(by_episode[int(row["episode"])], row),
            on_start,
        )
    finally:
        if built is None:
            for env in envs:
                env.close()


def close_envs(envs: Sequence[gym.Env]) -> None:
    for env in envs:
        # A broken env may not close cleanly; it is replaced either way.
        with contextlib.suppress(Exception):
            env.close()


def next_batch(pending: list[Job], n_envs: int, prefer: Setting | None = None) -> list[Job]:
    """Take the next batch off ``pending``: up to ``n_envs`` jobs of one setting and one
    results file (episode indices are unique within a file), of ``prefer`` while any is
    pending (a worker that keeps its setting skips an env start and a model load)."""
    same = [j for j in pending if j.setting == prefer] if prefer is not None else []
    first = same[0] if same else pending[0]
    batch = [j for j in pending if j.setting == first.setting and j.out == first.out][:n_envs]
    for job in batch:
        pending.remove(job)
    return batch

"""One evaluation path for every policy: fitted runs (UNREST, DT, BC) and env experts.

Episodes run in N environments stepped in lockstep, with one batched policy call per step
(``rollout``). ``evaluate`` runs that loop in this process (``workers=0``) or in worker
processes (``unrest.evaluation.workers``), each worker stepping its own lockstep batch. Episode
``i`` always uses env seed ``seed + i``, whichever slot or worker runs it, so results do not
depend on N or on the number of workers. Each finished episode is appended to a JSONL file at
once; re-running the same command skips the episodes already there, and the summary is
rewritten atomically.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

import unrest.envs
from unrest.baselines import BASELINE_CONFIGS, load_baseline_policy
from unrest.baselines.common import BaselinePolicy
from unrest.engine.inference import resolve_device
from unrest.files import atomic_write_json
from unrest.planning import BatchPlanner, load_batch_planner
from unrest.rollout import BatchPolicy
from unrest.runs import read_data_document, require_finished, run_config


class ExpertBatch:
    """The env's own expert for every row (``--policy expert``), reseeded from each episode's
    env seed."""

    def __init__(self, env_id: str, envs: Sequence[gym.Env], seed: int) -> None:
        self.envs = envs
        self.experts = [
            unrest.envs.make_expert(env_id, env.unwrapped, seed + i) for i, env in enumerate(envs)
        ]
        self.info: dict[str, np.ndarray] = {}

    def reset(self, rows: np.ndarray | None = None, seeds: np.ndarray | None = None) -> None:
        rows = np.arange(len(self.envs)) if rows is None else np.asarray(rows)
        for i, row in enumerate(rows):
            seed = None if seeds is None else int(seeds[i]) + 1_000_003
            self.experts[row].reset(seed=seed)

    def act(self, observations: np.ndarray, rewards: np.ndarray) -> np.ndarray:
        return np.stack(
            [np.asarray(e.act(o)) for e, o in zip(self.experts, observations, strict=True)]
        )


def load_policy(
    run_dir: str | Path, n_envs: int = 1, device: str = "cpu", **overrides: Any
) -> BatchPlanner | BaselinePolicy:
    """The batched policy of any fitted run: the planner of UNREST, DT and BC runs, the
    policy of a baseline (MARWIL, IQL, CQL) run; ``overrides`` apply to planners only."""
    run = Path(run_dir)
    method = run_config(run).method
    if method not in BASELINE_CONFIGS:
        return load_batch_planner(run, n_envs, device, **overrides)
    require_finished(run, ("baseline",))
    _, norm, spec = read_data_document(run)
    return load_baseline_policy(
        method, run / "baseline", norm, spec, n_envs, resolve_device(device)
    )


@dataclass(frozen=True)
class RunPolicy:
    """A picklable recipe for a fitted run's batched planner."""

    run_dir: Path
    device: str = "cpu"
    overrides: tuple[tuple[str, Any], ...] = ()

    def __call__(self, env_id: str, envs: Sequence[gym.Env], seed: int) -> BatchPolicy:
        return load_policy(
            self.run_dir, n_envs=len(envs), device=self.device, **dict(self.overrides)
        )


@dataclass(frozen=True)
class ExpertPolicy:
    """A picklable recipe for the env's expert."""

    def __call__(self, env_id: str, envs: Sequence[gym.Env], seed: int) -> BatchPolicy:
        return ExpertBatch(env_id, envs, seed)


class PolicyRecipe(Protocol):
    """Builds the batched policy for some envs; must pickle, to reach worker processes."""

    def __call__(self, env_id: str, envs: Sequence[gym.Env], seed: int) -> BatchPolicy: ...


def run_policy(run_dir: Path, device: str = "cpu", **overrides: Any) -> RunPolicy:
    return RunPolicy(Path(run_dir), device, tuple(sorted(overrides.items())))


@dataclass
class _Slot:
    episode: int = -1
    seed: int = 0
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
    on_step: Callable[[int, dict[str, Any]], None] | None = None,
) -> None:
    """Run ``episodes`` (indices) in lockstep over ``envs``; ``on_result(row)`` per episode,
    and ``on_step(episode, step)`` per step with the policy's info for that row and the
    reward its action received (the diagnostics read the planner's conditions this way)."""
    n = len(envs)
    queue = list(episodes)
    slots = [_Slot() for _ in range(n)]
    obs: list[Any] = [None] * n
    rewards = np.zeros(n)

    def start(row: int) -> None:
        if not queue:
            slots[row].episode = -1
            return
        episode = queue.pop(0)
        if on_start is not None:
            on_start(episode)
        slots[row] = _Slot(episode=episode, seed=seed + episode)
        obs[row], _ = envs[row].reset(seed=seed + episode)
        rewards[row] = 0.0
        policy.reset(rows=np.array([row]), seeds=np.array([seed + episode]))

    for row in range(n):
        start(row)
    template = next(o for o in obs if o is not None) if any(o is not None for o in obs) else None
    while any(s.episode >= 0 for s in slots):
        batch = np.stack(
            [np.asarray(o if o is not None else template, dtype=np.float32) for o in obs]
        )
        actions = policy.act(batch, rewards)
        info = policy.info
        for row, slot in enumerate(slots):
            if slot.episode < 0:
                continue
            if "u" in info:
                slot.u.append(float(info["u"][row]))
                slot.uncertain += int(bool(info["uncertain"][row]))
            action = actions[row]
            obs[row], reward, terminated, truncated, step_info = envs[row].step(
                int(action) if np.ndim(action) == 0 else action
            )
            if on_step is not None:
                step = {k: np.asarray(v)[row].item() for k, v in info.items()}
                on_step(slot.episode, {**step, "t": slot.length, "reward": float(reward)})
            slot.ret += float(reward)
            slot.length += 1
            rewards[row] = float(reward)
            if terminated or truncated:
                result = {
                    "episode": slot.episode,
                    "seed": slot.seed,
                    "return": slot.ret,
                    "length": slot.length,
                    "terminated": bool(terminated),
                    "truncated": bool(truncated),
                    **_scalar_metrics(step_info),
                }
                if slot.u:
                    result["mean_u"] = float(np.mean(slot.u))
                    result["share_uncertain"] = slot.uncertain / slot.length
                on_result(result)
                start(row)


def finished_episodes(path: Path) -> dict[int, dict[str, Any]]:
    """Episodes already in a JSONL results file (failed ones included); a torn line is
    ignored."""
    done: dict[int, dict[str, Any]] = {}
    if not path.is_file():
        return done
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and "episode" in row:
            done[int(row["episode"])] = row
    return done


def summarize(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Mean and std of the return and of every numeric metric over the finished episodes;
    failed episodes are counted apart."""
    ok = [r for r in rows if not r.get("failed")]
    summary: dict[str, Any] = {"episodes": len(ok), "failed": len(rows) - len(ok)}
    keys = sorted(
        {
            k
            for r in ok
            for k, v in r.items()
            if isinstance(v, int | float | bool) and k not in ("episode", "seed")
        }
    )
    for key in keys:
        values = np.array([float(r[key]) for r in ok if isinstance(r.get(key), int | float)])
        if values.size:
            summary[key] = {"mean": float(values.mean()), "std": float(values.std())}
    return summary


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


@dataclass(frozen=True)
class Setting:
    """What a worker must build to run an episode: the env and the policy (hashable)."""

    env_id: str
    env_kwargs: tuple[tuple[str, Any], ...]
    policy: PolicyRecipe
    seed: int

    def build(self, n_envs: int) -> tuple[list[gym.Env], BatchPolicy]:
        envs = make_envs(self.env_id, n_envs, dict(self.env_kwargs))
        return envs, self.policy(self.env_id, envs, self.seed)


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


def plan_jobs(
    setting: Setting,
    episodes: int,
    out: Path,
    label: dict[str, Any] | None = None,
    retry_failed: bool = False,
) -> list[Job]:
    """The episodes of ``out`` that are not finished yet (and, with ``retry_failed``, those
    recorded as failed: their new rows, appended later, supersede the failed ones)."""
    done = {
        i for i, row in finished_episodes(out).items() if not (retry_failed and row.get("failed"))
    }
    items = tuple(sorted((label or {}).items()))
    return [Job(setting, i, out, items) for i in range(episodes) if i not in done]


def run_jobs(
    jobs: Sequence[Job],
    *,
    workers: int = 0,
    n_envs: int = 8,
    episode_timeout: float = 600.0,
    progress: bool = True,
    ray_address: str | None = None,
) -> None:
    """Run every job, appending each result to its file the moment it finishes.

    ``workers=0`` steps ``n_envs`` envs in this process, one setting after another;
    ``workers > 0`` shares the jobs among that many worker processes of ``n_envs`` envs each
    (``unrest.evaluation.workers``); ``ray_address`` ("local" starts a local instance) runs
    them as Ray tasks instead (``unrest.evaluation.ray_executor``). An env that holds one
    simulation per process (the town) needs ``n_envs=1``.
    """
    if not jobs:
        return
    sinks: dict[Path, Any] = {}
    bar = tqdm(total=len(jobs), desc="evaluate", disable=not progress, leave=False)
    by_key = {(job.setting, job.episode, job.out): job for job in jobs}

    def write(job: Job, row: dict[str, Any]) -> None:
        if job.out not in sinks:
            job.out.parent.mkdir(parents=True, exist_ok=True)
            sinks[job.out] = job.out.open("a")
        sinks[job.out].write(json.dumps({**dict(job.label), **row}) + "\n")
        sinks[job.out].flush()
        bar.update(1)

    try:
        if ray_address is not None:
            from unrest.evaluation.ray_executor import run_on_ray

            run_on_ray(
                list(by_key.values()),
                write,
                address=ray_address,
                n_envs=n_envs,
                episode_timeout=episode_timeout,
            )
        elif workers == 0:
            groups: dict[tuple[Setting, Path], list[Job]] = {}
            for job in jobs:
                groups.setdefault((job.setting, job.out), []).append(job)
            for (setting, _), group in groups.items():
                run_group(setting, group, max(1, min(n_envs, len(group))), write)
        else:
            from unrest.evaluation.workers import run_in_workers

            run_in_workers(
                list(by_key.values()),
                write,
                workers=workers,
                n_envs=n_envs,
                episode_timeout=episode_timeout,
            )
    finally:
        bar.close()
        for sink in sinks.values():
            sink.close()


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


def summarize_file(out: Path, episodes: int, header: dict[str, Any]) -> dict[str, Any]:
    """Summary of the first ``episodes`` episodes of a results file, written beside it."""
    rows = [r for i, r in sorted(finished_episodes(out).items()) if i < episodes]
    summary = {**header, **summarize(rows)}
    atomic_write_json(out.with_suffix(".summary.json"), summary)
    return summary


@dataclass(frozen=True)
class ResultsFile:
    """One JSONL results file: ``episodes`` episodes of one setting, rows tagged ``label``."""

    setting: Setting
    episodes: int
    out: Path
    label: tuple[tuple[str, Any], ...] = ()


def evaluate_files(
    files: Sequence[ResultsFile],
    *,
    n_envs: int = 8,
    workers: int = 0,
    episode_timeout: float = 600.0,
    progress: bool = True,
    ray_address: str | None = None,
    retry_failed: bool = False,
) -> list[dict[str, Any]]:
    """Run the unfinished episodes of every file in one executor (``retry_failed``: the failed
    ones too), then summarise each file (the summary goes beside it); returns the summaries in
    the order of ``files``."""
    jobs = [
        job
        for f in files
        for job in plan_jobs(f.setting, f.episodes, f.out, dict(f.label), retry_failed)
    ]
    run_jobs(
        jobs,
        workers=workers,
        n_envs=n_envs,
        episode_timeout=episode_timeout,
        progress=progress,
        ray_address=ray_address,
    )
    return [
        summarize_file(
            f.out, f.episodes, {"env": f.setting.env_id, "seed": f.setting.seed, **dict(f.label)}
        )
        for f in files
    ]


def evaluate(
    env_id: str,
    policy: PolicyRecipe,
    *,
    episodes: int,
    seed: int,
    out: Path,
    n_envs: int = 8,
    workers: int = 0,
    episode_timeout: float = 600.0,
    env_kwargs: dict[str, Any] | None = None,
    progress: bool = True,
    label: dict[str, Any] | None = None,
    ray_address: str | None = None,
    retry_failed: bool = False,
) -> dict[str, Any]:
    """Run ``episodes`` episodes (resuming ``out``; ``retry_failed`` runs the episodes recorded
    as failed again) and return the summary of all of them.

    ``workers=0`` steps ``n_envs`` envs in this process; ``workers > 0`` runs that many worker
    processes of ``n_envs`` envs each, restarting a worker that crashes or hangs past
    ``episode_timeout`` seconds and retrying its episodes once before recording them failed.
    """
    setting = Setting(env_id, freeze(env_kwargs or {}), policy, seed)
    results = ResultsFile(setting, episodes, out, freeze(label or {}))
    return evaluate_files(
        [results],
        n_envs=n_envs,
        workers=workers,
        episode_timeout=episode_timeout,
        progress=progress,
        ray_address=ray_address,
        retry_failed=retry_failed,
    )[0]

"""One evaluation path for every policy: fitted runs (UNREST, DT, BC, the baselines) and experts.

Episodes run in N environments stepped in lockstep, with one batched policy call per step
(``unrest.evaluation.jobs.rollout``); an env that holds fewer than N per process (the town,
one SUMO each) runs each of the N in an env process of its own, stepped by the process that
holds the policy (``unrest.evaluation.env_processes``). ``evaluate`` runs that loop in this process
(``workers=0``), in worker processes (``unrest.evaluation.workers``), each worker stepping its
own lockstep batch, or as Ray tasks (``unrest.evaluation.ray_executor``). Episode
``i`` always uses env seed ``seed + i``, whichever slot or worker runs it, so results do not
depend on N or on the number of workers, nor on whether the envs run in env processes (to
the last bits of a network policy's batched matmuls, which differ between batch sizes: about
1e-6 in an action, which the town's traffic can amplify). Each finished episode is appended
to a JSONL file at once; re-running the same command skips the episodes already there, and
the summary is rewritten atomically. The summary records what made the rows, and a resume
under another setting is refused (``unrest.evaluation.results``).
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

import unrest.envs
from unrest.config import check_seeds
from unrest.config.rules import EVALUATION_RULES
from unrest.data.episode import DataError, action_spec_from_space, space_from_action_spec
from unrest.evaluation.jobs import Job, PolicyRecipe, Setting, freeze, make_envs, run_group
from unrest.evaluation.ray_executor import check_ray_address, run_on_ray
from unrest.evaluation.results import (
    MADE_BY,
    append_row,
    check_claim,
    claim,
    finished_episodes,
    open_rows,
    summary_head,
    write_summary,
)
from unrest.evaluation.workers import run_in_workers
from unrest.files import exclusive_lock
from unrest.methods import check_fitted, load_policy, read_run
from unrest.rollout import BatchPolicy, EpisodePolicies, Policy
from unrest.runs import RunDirError, fingerprint, read_data_document

EXPERT_SEED_OFFSET = 1_000_003
"""The expert of episode ``i`` is seeded ``seed + i + EXPERT_SEED_OFFSET``, apart from the env."""


@dataclass(frozen=True)
class RunPolicy:
    """A picklable recipe for a fitted run's batched planner."""

    run_dir: Path
    device: str = "cpu"
    overrides: tuple[tuple[str, Any], ...] = ()

    def __call__(self, env_id: str, envs: Sequence[gym.Env], seed: int) -> BatchPolicy:
        # ``check_env`` checked the run's documents before the first episode.
        return load_policy(
            self.run_dir, len(envs), self.device, checked=True, **dict(self.overrides)
        )

    def check_env(self, env: gym.Env) -> None:
        """Refuse (``RunDirError``), before any episode, a run that is not fully fitted or whose
        documents are not sound (``methods.check_fitted``), and an env whose observation or
        action space is not the run's data's: the policy would meet a broadcast error at its
        first step, or step a Box env with Discrete actions; and planner settings or a device
        the policy refuses."""
        check_fitted(self.run_dir)
        doc, _, spec = read_data_document(self.run_dir)
        obs, act = env.observation_space, env.action_space
        obs_ok = isinstance(obs, gym.spaces.Box) and obs.shape == (doc["obs_dim"],)
        try:
            env_spec = action_spec_from_space(act)
        except DataError:
            env_spec = None
        act_ok = env_spec is not None and (env_spec.kind, env_spec.dim, env_spec.n) == (
            spec.kind,
            spec.dim,
            spec.n,
        )
        if not (obs_ok and act_ok):
            wanted = space_from_action_spec(spec)
            raise RunDirError(
                f"{self.run_dir} was fitted on observations Box({doc['obs_dim']},) and actions "
                f"{wanted}; the env has observations {obs} and actions {act}"
            )
        # Built once here, so that its settings (each method reads its own) and its device are
        # refused before any summary or lock is written, not at the first episode.
        load_policy(self.run_dir, 1, self.device, checked=True, **dict(self.overrides))

    def identity(self) -> dict[str, Any]:
        """What makes this policy's results (the device does not): the run, its weights and
        the planner settings."""
        return {
            "kind": "run",
            "run": str(self.run_dir),
            "weights_sha256": fingerprint(self.run_dir, read_run(self.run_dir)[1].stage_names),
            "planner": dict(self.overrides),
        }


def _expert(env_id: str, env: gym.Env, seed: int) -> Policy:
    return unrest.envs.make_expert(env_id, env.unwrapped, seed)


@dataclass(frozen=True)
class ExpertPolicy:
    """A picklable recipe for the env's expert (``--policy expert``), reseeded every episode
    from its env seed."""

    # The expert reads the env itself (privileged state), so its envs stay in its process.
    reads_envs: ClassVar[bool] = True

    def __call__(self, env_id: str, envs: Sequence[gym.Env], seed: int) -> BatchPolicy:
        return EpisodePolicies(
            envs, functools.partial(_expert, env_id), lambda s: s + EXPERT_SEED_OFFSET
        )

    def identity(self) -> dict[str, Any]:
        return {"kind": "expert"}


def recipe_identity(policy: PolicyRecipe) -> dict[str, Any]:
    """A policy recipe's ``identity()``, else its class (a recipe of the caller's own)."""
    identity = getattr(policy, "identity", None)
    if callable(identity):
        return dict(identity())
    return {"kind": f"{type(policy).__module__}.{type(policy).__qualname__}"}


def run_policy(run_dir: Path, device: str = "cpu", **overrides: Any) -> RunPolicy:
    return RunPolicy(Path(run_dir), device, tuple(sorted(overrides.items())))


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
    simulation per process (the town) runs each of the ``n_envs`` in an env process, still
    batched into one policy call per step (``Setting.build``).
    """
    if not jobs:
        return
    sinks: dict[Path, Any] = {}
    bar = tqdm(total=len(jobs), desc="evaluate", disable=not progress, leave=False)
    by_key = {(job.setting, job.episode, job.out): job for job in jobs}

    def write(job: Job, row: dict[str, Any]) -> None:
        if job.out not in sinks:
            sinks[job.out] = open_rows(job.out)
        append_row(sinks[job.out], job.out, {**dict(job.label), **row})
        bar.update(1)

    try:
        if ray_address is not None:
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


def summarize_file(out: Path, episodes: int, header: dict[str, Any]) -> dict[str, Any]:
    """Summary of the first ``episodes`` episodes of a results file, written beside it."""
    rows = [r for i, r in sorted(finished_episodes(out).items()) if i < episodes]
    # A label that is also a row field (the benchmark's train_seed) stays the label.
    summary = {**header, **{k: v for k, v in summarize(rows).items() if k not in header}}
    write_summary(out, summary)
    return summary


@dataclass(frozen=True)
class ResultsFile:
    """One JSONL results file: ``episodes`` episodes of one setting, rows tagged ``label``."""

    setting: Setting
    episodes: int
    out: Path
    label: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        check_seeds(self.setting.seed, self.episodes)

    def header(self) -> dict[str, Any]:
        """The summary's head: its format and provenance, the env, its rules (an env with
        rules), the seed and the labels of the rows."""
        setting = self.setting
        rules = dict(setting.env_kwargs).get("rules")
        return {
            **summary_head(),
            "env": setting.env_id,
            **({"rules": rules} if rules is not None else {}),
            "seed": setting.seed,
            **dict(self.label),
        }

    def made_by(self, policy: dict[str, Any]) -> dict[str, Any]:
        """What makes this file's rows, given its policy's identity (``recipe_identity``)."""
        setting = self.setting
        return {
            "env": setting.env_id,
            "env_kwargs": dict(setting.env_kwargs),
            "seed": setting.seed,
            "label": dict(self.label),
            "policy": policy,
            "episodes": self.episodes,
        }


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
    the order of ``files``. Every file is checked first (``results.claim``): one that is not
    ours, or holds another setting's rows, is refused before any episode runs. Each file is
    locked (``FILE.lock`` beside it) for the call: a second command on it fails at once rather
    than appending the same episodes twice."""
    if ray_address is not None:
        check_ray_address(ray_address)  # before any file: an address where nothing answers
    # One env of each (id, kwargs) first: one that cannot be built, or that does not fit a
    # policy's run, is refused before any file, lock or episode.
    policies: dict[tuple[str, Any], set[PolicyRecipe]] = {}
    for f in files:
        policies.setdefault((f.setting.env_id, f.setting.env_kwargs), set()).add(f.setting.policy)
    for (env_id, env_kwargs), recipes in policies.items():
        env = make_envs(env_id, 1, dict(env_kwargs))[0]
        try:
            for recipe in recipes:
                check = getattr(recipe, "check_env", None)
                if check is not None:
                    check(env)
        finally:
            env.close()
    identities: dict[PolicyRecipe, dict[str, Any]] = {}  # a run's weights are hashed once
    made_by = []
    for f in files:
        policy = f.setting.policy
        if policy not in identities:
            identities[policy] = recipe_identity(policy)
        made_by.append(f.made_by(identities[policy]))
        check_claim(f.out, made_by[-1])  # a refusal leaves no lock file
    with contextlib.ExitStack() as locks:
        for out in sorted({f.out for f in files}):
            locks.enter_context(
                exclusive_lock(out.with_name(out.name + ".lock"), f"results file {out}")
            )
        for f, m in zip(files, made_by, strict=True):
            claim(f.out, m, f.header())  # again under the lock: another command may have written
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
            summarize_file(f.out, f.episodes, {**f.header(), MADE_BY: m})
            for f, m in zip(files, made_by, strict=True)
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
    rules: str = EVALUATION_RULES,
    progress: bool = True,
    label: dict[str, Any] | None = None,
    ray_address: str | None = None,
    retry_failed: bool = False,
) -> dict[str, Any]:
    """Run ``episodes`` episodes (resuming ``out``; ``retry_failed`` runs the episodes recorded
    as failed again) and return the summary of all of them.

    An env with rules (the town) judges them by ``rules`` (``unrest.config.rules``: the
    leaderboard's by default), which go into its kwargs: the results file records them, and
    a resume under other rules is refused as another setting.

    ``workers=0`` steps ``n_envs`` envs in this process; ``workers > 0`` runs that many worker
    processes of ``n_envs`` envs each, restarting a worker that crashes or hangs past
    ``episode_timeout`` seconds and retrying its episodes once before recording them failed.
    """
    kwargs = unrest.envs.with_rules(env_id, env_kwargs or {}, rules)
    setting = Setting(env_id, freeze(kwargs), policy, seed)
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

"""Collecting episodes by rolling a behaviour policy out in a gymnasium env.

Episode ``i`` of a collection with base seed ``seed`` resets the env with seed ``seed + i`` and
gives its policy (and the env's action space, for policies that sample it) a seed derived from
that env seed alone. No episode depends on which process ran it or on what ran before it, so
any number of workers yields the same episodes. Workers are separate processes (``spawn``
context): simulators such as libsumo hold one simulation per process, so parallel envs cannot
share one.
"""

from __future__ import annotations

import multiprocessing
import pickle
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.util import Finalize
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from unrest.data.episode import DataError, Episode, action_spec_from_space
from unrest.rollout import Policy

EnvFactory = Callable[[], gym.Env]
PolicyFactory = Callable[[gym.Env, int], Policy]

# Second word of the policy's SeedSequence entropy; keeps the policy's stream apart from the
# env's even though both derive from the same episode seed.
_POLICY_STREAM = 0x5EED


def policy_seed(env_seed: int) -> int:
    """The seed of the policy (and of the env's action space) in the episode seeded ``env_seed``."""
    return int(np.random.SeedSequence([env_seed, _POLICY_STREAM]).generate_state(1)[0])


def rollout(
    env: gym.Env,
    make_policy: PolicyFactory,
    env_seed: int,
    info_keys: Sequence[str] = (),
) -> Episode:
    """Run one episode until the env terminates or truncates it.

    The policy is built afresh for the episode, so no state carries over from earlier ones.
    Observations must be flat (``[obs_dim]``); they are stored as float32 ``[T + 1, obs_dim]``,
    Box actions as float32 ``[T, act_dim]``, Discrete actions as int64 ``[T]``, and each of
    ``info_keys`` as ``infos[key]`` of shape ``[T, ...]`` taken from the info of every step.
    """
    spec = action_spec_from_space(env.action_space)
    seed = policy_seed(env_seed)
    env.action_space.seed(seed)
    policy = make_policy(env, seed)
    policy.reset(seed=seed)
    obs, _ = env.reset(seed=env_seed)
    observations = [_flat_observation(obs, env_seed)]
    actions: list[Any] = []
    rewards: list[float] = []
    infos: dict[str, list[Any]] = {key: [] for key in info_keys}
    terminated = truncated = False
    while not (terminated or truncated):
        action = policy.act(observations[-1])
        obs, reward, terminated, truncated, info = env.step(action)
        if spec.is_discrete:
            actions.append(int(action))
        else:
            actions.append(np.asarray(action, dtype=np.float32).reshape(spec.dim))
        observations.append(_flat_observation(obs, env_seed))
        rewards.append(float(reward))
        for key in info_keys:
            if key not in info:
                raise KeyError(
                    f"episode with env seed {env_seed}, step {len(rewards) - 1}: info has no "
                    f"{key!r} (it has {sorted(info)})"
                )
            infos[key].append(info[key])
    n_steps = len(rewards)
    terminations = np.zeros(n_steps, dtype=bool)
    truncations = np.zeros(n_steps, dtype=bool)
    terminations[-1] = bool(terminated)
    truncations[-1] = bool(truncated)
    return Episode(
        observations=np.stack(observations),
        actions=(
            np.asarray(actions, dtype=np.int64)
            if spec.is_discrete
            else np.stack(actions).astype(np.float32, copy=False)
        ),
        rewards=np.asarray(rewards, dtype=np.float32),
        terminations=terminations,
        truncations=truncations,
        infos={key: np.asarray(values) for key, values in infos.items()},
    )


def _flat_observation(obs: Any, env_seed: int) -> np.ndarray:
    array = np.asarray(obs, dtype=np.float32)
    if array.ndim != 1:
        raise DataError(
            f"episode with env seed {env_seed}: observations must be flat [obs_dim], got shape "
            f"{array.shape}"
        )
    return array


@dataclass(frozen=True)
class _WorkerState:
    env: gym.Env
    make_policy: PolicyFactory
    info_keys: tuple[str, ...]


_worker: _WorkerState | None = None  # one env per worker process, built once by the pool


def _init_worker(
    make_env: EnvFactory, make_policy: PolicyFactory, info_keys: tuple[str, ...]
) -> None:
    global _worker
    env = make_env()
    _worker = _WorkerState(env=env, make_policy=make_policy, info_keys=info_keys)
    # Pool workers exit without atexit hooks; a Finalize with a priority runs at their exit,
    # so simulators get to shut down cleanly.
    Finalize(env, env.close, exitpriority=10)


def _worker_rollout(job: tuple[int, int]) -> tuple[int, Episode]:
    index, env_seed = job
    assert _worker is not None, "worker used before _init_worker"
    return index, rollout(_worker.env, _worker.make_policy, env_seed, _worker.info_keys)


def _require_picklable(*factories: object) -> None:
    # Spawned workers receive the factories pickled; say so plainly rather than failing inside
    # the pool with a bare PicklingError.
    for factory in factories:
        try:
            pickle.dumps(factory)
        except Exception as e:
            raise TypeError(
                f"{factory!r} cannot be sent to worker processes ({e}); with workers > 1 use a "
                "module-level function or functools.partial of one"
            ) from e


def collect_episodes(
    make_env: EnvFactory,
    make_policy: PolicyFactory,
    n_episodes: int,
    seed: int,
    *,
    workers: int = 1,
    info_keys: Sequence[str] = (),
    progress: bool = True,
) -> list[Episode]:
    """Roll ``make_policy(env, seed)`` out for ``n_episodes`` episodes, in episode order.

    Episode ``i`` uses env seed ``seed + i`` and policy seed ``policy_seed(seed + i)``, so the
    result does not depend on ``workers``. With ``workers > 1`` each worker process builds one
    env with ``make_env()`` and reuses it; both factories must then be picklable (module-level
    functions or ``functools.partial`` of them). ``info_keys`` name per-step info entries kept
    as ``Episode.infos[key]``, arrays ``[T, ...]``.
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be at least 1, got {n_episodes}")
    if seed < 0:
        raise ValueError(f"seed must be non-negative (gymnasium seeds are), got {seed}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    keys = tuple(info_keys)
    jobs = [(i, seed + i) for i in range(n_episodes)]
    episodes: list[Episode | None] = [None] * n_episodes
    with tqdm(total=n_episodes, desc="collect", unit="episode", disable=not progress) as bar:
        if workers == 1:
            env = make_env()
            try:
                for i, env_seed in jobs:
                    episodes[i] = rollout(env, make_policy, env_seed, keys)
                    bar.update()
            finally:
                env.close()
        else:
            _require_picklable(make_env, make_policy)
            context = multiprocessing.get_context("spawn")
            n_procs = min(workers, n_episodes)
            with context.Pool(n_procs, _init_worker, (make_env, make_policy, keys)) as pool:
                for i, episode in pool.imap_unordered(_worker_rollout, jobs):
                    episodes[i] = episode
                    bar.update()
                pool.close()
                pool.join()
    return [episode for episode in episodes if episode is not None]

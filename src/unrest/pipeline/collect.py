"""``unrest collect``: roll a registered env's expert out into a dataset file."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import EnvSpec

import unrest.envs
from unrest.config import ConfigError, check_seeds
from unrest.config.collect import CollectConfig
from unrest.config.rules import COLLECTION_RULES
from unrest.data.collect import EXECUTED_ACTION, ExecutionNoise, collect_episodes
from unrest.data.episode import EpisodeDataset, action_spec_from_space
from unrest.data.io import format_from_path, save_dataset

# Per-step info entries our envs report and datasets keep (see ``unrest.envs``).
INFO_KEYS = ("revealed",)


def _noisy_env(env_id: str, kwargs: dict[str, Any], dart_noise: float) -> gym.Env:
    """``env_id`` executing its actions with DART's noise (picklable, for worker processes)."""
    return ExecutionNoise(unrest.envs.make(env_id, **kwargs), dart_noise)


def env_spaces(
    env_id: str, env_kwargs: dict[str, Any]
) -> tuple[EnvSpec | None, gym.spaces.Box, gym.Space[Any]]:
    """The spec (kwargs included), observation space and action space of an env."""
    probe = unrest.envs.make(env_id, **env_kwargs)
    try:
        spec, obs_space, act_space = probe.spec, probe.observation_space, probe.action_space
    finally:
        probe.close()
    assert isinstance(obs_space, gym.spaces.Box)
    return spec, obs_space, act_space


def refuse_existing_out(out: Path, command: str) -> None:
    """Refuse an ``out`` that exists (a dataset, a folder, anything, a link included): the
    dataset commands write a new dataset and never replace one."""
    if out.exists() or out.is_symlink():
        kind = "a directory" if out.is_dir() else "a file" if out.is_file() else "not a file"
        raise ConfigError(
            f"--out {out}: exists ({kind}); {command} writes a new dataset and never replaces "
            "one: choose another --out, or delete it first"
        )


def expert_dataset(
    env_id: str,
    n_episodes: int,
    seed: int,
    workers: int = 1,
    progress: bool = True,
    env_kwargs: dict[str, Any] | None = None,
    rules: str = COLLECTION_RULES,
    settings: CollectConfig | None = None,
) -> EpisodeDataset:
    """Episodes of ``env_id``'s expert as a dataset (kept in memory, infos included), judged by
    ``rules`` (an env with rules: the town's episodes end at the first infraction by default,
    ``unrest.config.rules``).

    The recorded action is the expert's command for the state it was in. By default the env
    executes that command (the town adds its own control noise inside its dynamics, below the
    action, in either case). With ``settings.dart_noise`` S > 0 the env executes the command
    plus Gaussian noise of S times each dimension's half-range (``ExecutionNoise``), the
    executed action is kept as ``infos["executed_action"]``, and the dataset's ``collection``
    records the settings."""
    if env_id not in unrest.envs.env_ids():
        raise KeyError(
            f"no expert for env {env_id!r}; envs with an expert: {', '.join(unrest.envs.env_ids())}"
        )
    kwargs = unrest.envs.with_rules(env_id, env_kwargs or {}, rules)
    settings = settings or CollectConfig()
    _, obs_space, act_space = env_spaces(env_id, kwargs)
    make_env: Any = functools.partial(unrest.envs.make, env_id, **kwargs)
    info_keys: tuple[str, ...] = INFO_KEYS
    if settings.dart_noise > 0.0:
        make_env = functools.partial(_noisy_env, env_id, kwargs, settings.dart_noise)
        info_keys = (*INFO_KEYS, EXECUTED_ACTION)
    episodes = collect_episodes(
        make_env,
        functools.partial(unrest.envs.make_expert, env_id),
        n_episodes,
        seed,
        workers=workers,
        info_keys=info_keys,
        progress=progress,
    )
    return EpisodeDataset(
        tuple(episodes),
        obs_dim=int(obs_space.shape[0]),
        action_spec=action_spec_from_space(act_space),
        name=env_id.replace("/", "_"),
        env_id=env_id,
        collection=settings.metadata(),
    )


def collect_dataset(
    env_id: str,
    n_episodes: int,
    out: Path,
    *,
    seed: int = 0,
    workers: int = 1,
    progress: bool = True,
    env_kwargs: dict[str, Any] | None = None,
    rules: str = COLLECTION_RULES,
    settings: CollectConfig | None = None,
) -> Path:
    """Collect ``n_episodes`` expert episodes into ``out`` (a Minari dataset records the env's
    spec, kwargs and rules included, and its observation space; every format records the
    ``settings`` that differ from the defaults, ``EpisodeDataset.collection``). An existing
    ``out`` (a dataset, a folder, anything, a link included) is refused before any episode: a
    collect never replaces what is there."""
    check_seeds(seed, n_episodes)
    refuse_existing_out(out, "collect")
    format_from_path(out)  # an output it cannot write: refused before the episodes are rolled
    kwargs = unrest.envs.with_rules(env_id, env_kwargs or {}, rules)
    spec, space, _ = env_spaces(env_id, kwargs)  # an env that cannot be built: now
    dataset = expert_dataset(env_id, n_episodes, seed, workers, progress, kwargs, rules, settings)
    return save_dataset(dataset, out, env_spec=spec, observation_space=space)

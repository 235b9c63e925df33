"""``unrest make-dataset``: D4RL's medium, medium-replay and medium-expert datasets of the
locomotion envs (``unrest.envs.locomotion``, deterministic or stochastic), made by D4RL's recipe
(Fu et al. 2020, Sec. 5 and App. C, https://arxiv.org/abs/2004.07219):

- **medium**: SAC trained online until its evaluation reaches about a third of the expert's
  normalized score (early stop), then its policy rolled out for ``transitions`` steps;
- **medium-replay**: that training's replay buffer, every step of it (random warm-up included);
- **medium-expert**: the medium rollouts, then as many of an expert's, an SAC trained
  ``expert_steps`` steps.

The policies sample their actions in the rollouts and in the evaluations (D4RL's data are a
stochastic policy's). Seeds: the medium training uses ``seed``; the expert's training, the
evaluations and each policy's rollouts use seeds of streams of their own derived from it
(``stream_seed``), so every dataset of one seed shares its medium policy and medium-expert's
first part is the medium dataset. ``--policies DIR`` keeps the trained policies (and the
replay buffer) so that the three commands of one env and seed train each policy once.

Datasets are Minari directories (``unrest.data.minari_io``, the env's spec recorded, so
``minari.load_dataset`` and ``recover_environment`` read them) holding ``summary.json``: sizes,
return statistics, normalized scores with D4RL's reference returns and their source, the
policies' training and scores, the settings, where they fall short of the recipe, and that
the envs are gymnasium's v5 where D4RL's were v2.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from unrest.config import ConfigError, check_seeds
from unrest.config.locomotion_data import KINDS, RECIPE, LocomotionDataConfig
from unrest.data.episode import Episode, EpisodeDataset, action_spec_from_space
from unrest.data.io import describe_dataset, format_from_path, load_dataset, save_dataset
from unrest.data.validation import MIN_EPISODE_STEPS
from unrest.envs.locomotion import (
    LOCOMOTION_IDS,
    MAX_EPISODE_STEPS,
    REF_MAX_SCORE,
    REF_MIN_SCORE,
    d4rl_name,
    mujoco_available,
    normalized_score,
)
from unrest.files import atomic_write_json
from unrest.pipeline import sac
from unrest.pipeline.collect import env_spaces, refuse_existing_out
from unrest.provenance import provenance

SUMMARY = "summary.json"
REFERENCE_SOURCE = (
    "D4RL's REF_MIN_SCORE (random) and REF_MAX_SCORE (expert) of d4rl/infos.py, "
    "https://github.com/Farama-Foundation/D4RL/blob/master/d4rl/infos.py, measured on the v2 "
    "envs (mujoco-py)"
)
ENV_VERSION_NOTE = (
    "gymnasium's v5 MuJoCo env (the mujoco bindings) where D4RL used v2 (mujoco-py); the "
    "models differ in places, so normalized scores compare with D4RL's only approximately"
)
RECIPE_SOURCE = "D4RL (Fu et al. 2020, Sec. 5, App. C), https://arxiv.org/abs/2004.07219"
# Seed streams (second words of a SeedSequence) of the runs one seed makes.
_EXPERT_TRAINING, _EVALUATION, _MEDIUM_ROLLOUT, _EXPERT_ROLLOUT = 0xE7, 0xE1, 0x3D, 0x3E
# Episodes per collect_episodes call: the progress bar advances after each call.
_ROLLOUT_CHUNK = 8


def stream_seed(seed: int, stream: int) -> int:
    """A base seed in [0, 2^31) for ``stream`` of ``seed``, leaving room for 2^31 episodes."""
    return int(np.random.SeedSequence([seed, stream]).generate_state(1)[0] >> 1)


def check_request(env_id: str, kind: str, out: Path, seed: int) -> None:
    """Refuse, before any training, what make-dataset cannot make or write."""
    if kind not in KINDS:
        raise ConfigError(f"--kind {kind!r}: expected one of {', '.join(KINDS)}")
    if env_id not in LOCOMOTION_IDS:
        raise ConfigError(
            f"--env {env_id!r}: make-dataset makes the locomotion envs' datasets: "
            f"{', '.join(LOCOMOTION_IDS)}"
        )
    check_seeds(seed)
    refuse_existing_out(out, "make-dataset")
    if format_from_path(out) != "minari":
        raise ConfigError(f"--out {out}: make-dataset writes a Minari dataset: a directory path")
    if not mujoco_available():
        raise ConfigError("the locomotion envs need the mujoco extra: pip install 'unrest[mujoco]'")
    sac.require_sb3()


def _medium_key(env_id: str, seed: int, settings: LocomotionDataConfig) -> dict[str, Any]:
    fields = ("sac_steps", "target_score", "eval_every", "eval_episodes", "learning_starts")
    return {"env_id": env_id, "seed": seed, "sac": sac.SAC_SETTINGS,
            **{name: getattr(settings, name) for name in fields}}  # fmt: skip


def _expert_key(env_id: str, seed: int, settings: LocomotionDataConfig) -> dict[str, Any]:
    return {"env_id": env_id, "seed": stream_seed(seed, _EXPERT_TRAINING), "sac": sac.SAC_SETTINGS,
            "expert_steps": settings.expert_steps, "learning_starts": settings.learning_starts,
            "eval_episodes": settings.eval_episodes}  # fmt: skip


def _replay_path(policies: Path) -> Path:
    return policies / "medium-replay.npz"


def medium_training(
    env_id: str,
    seed: int,
    settings: LocomotionDataConfig,
    policies: Path | None,
    progress: bool,
) -> tuple[sac.Training, list[Episode]]:
    """The medium policy and its replay buffer's episodes (kept under ``policies``, and read
    back, as ``medium-replay.npz``)."""
    key = _medium_key(env_id, seed, settings)
    if policies is not None and (kept := sac.load_training(policies, "medium", key)):
        return kept, list(load_dataset(_replay_path(policies)).episodes)
    training = sac.train_sac(
        env_id,
        seed,
        settings.sac_steps,
        learning_starts=settings.learning_starts,
        eval_every=settings.eval_every,
        eval_episodes=settings.eval_episodes,
        eval_seed=stream_seed(seed, _EVALUATION),
        target_score=settings.target_score,
        progress=progress,
        desc="SAC medium",
    )
    replay = sac.replay_episodes(training.model)
    if policies is not None:
        policies.mkdir(parents=True, exist_ok=True)
        save_dataset(_dataset(env_id, replay, {}), _replay_path(policies))
        sac.save_training(policies, "medium", training, key)  # last: marks the set complete
    return training, replay


def expert_training(
    env_id: str,
    seed: int,
    settings: LocomotionDataConfig,
    policies: Path | None,
    progress: bool,
) -> sac.Training:
    """The expert: SAC trained ``expert_steps`` steps without an early stop."""
    key = _expert_key(env_id, seed, settings)
    if policies is not None and (kept := sac.load_training(policies, "expert", key)):
        return kept
    training = sac.train_sac(
        env_id,
        key["seed"],
        settings.expert_steps,
        learning_starts=settings.learning_starts,
        eval_every=settings.expert_steps,  # no early stop: one evaluation, at the end
        eval_episodes=settings.eval_episodes,
        eval_seed=stream_seed(seed, _EVALUATION),
        progress=progress,
        desc="SAC expert",
    )
    if policies is not None:
        policies.mkdir(parents=True, exist_ok=True)
        sac.save_training(policies, "expert", training, key)
    return training


def rollout(
    model: Any, env_id: str, transitions: int, seed: int, progress: bool, role: str
) -> list[Episode]:
    """``model``'s sampled policy rolled out for ``transitions`` steps, episode ``i`` seeded
    ``seed + i``; the last episode is cut where the count is reached and ends truncated (one
    cut shorter than the loaders keep is left out, one step short of the count)."""
    episodes: list[Episode] = []
    total = 0
    with tqdm(total=transitions, desc=f"{role} rollouts", unit="step", disable=not progress) as bar:
        while total < transitions:
            chunk = min(_ROLLOUT_CHUNK, -(-(transitions - total) // MAX_EPISODE_STEPS))
            for episode in sac.sampled_episodes(model, env_id, chunk, seed + len(episodes)):
                kept = _cut(episode, transitions - total)
                if kept is None:
                    return episodes
                episodes.append(kept)
                total += len(kept)
                bar.update(len(kept))
                if total >= transitions:
                    break
    return episodes


def _cut(episode: Episode, steps: int) -> Episode | None:
    """``episode``'s first ``steps`` steps, truncated there; None when too short to keep."""
    if len(episode) <= steps:
        return episode
    if steps < MIN_EPISODE_STEPS:
        return None
    truncations = np.zeros(steps, dtype=bool)
    truncations[-1] = True
    return replace(
        episode,
        observations=episode.observations[: steps + 1],
        actions=episode.actions[:steps],
        rewards=episode.rewards[:steps],
        terminations=np.zeros(steps, dtype=bool),
        truncations=truncations,
        infos={k: v[:steps] for k, v in episode.infos.items()},
    )


def _dataset(env_id: str, episodes: list[Episode], collection: dict[str, Any]) -> EpisodeDataset:
    _, obs_space, act_space = env_spaces(env_id, {})
    return EpisodeDataset(
        tuple(episodes),
        obs_dim=int(obs_space.shape[0]),
        action_spec=action_spec_from_space(act_space),
        name=f"{d4rl_name(env_id)}-{collection.get('kind', 'replay')}",
        env_id=env_id,
        collection=collection,
    )


def _returns(env_id: str, episodes: list[Episode] | tuple[Episode, ...]) -> dict[str, Any]:
    returns = np.array([ep.total_reward for ep in episodes])
    scores = np.array([normalized_score(env_id, r) for r in returns])
    return {
        "n_episodes": len(episodes),
        "n_transitions": int(sum(len(ep) for ep in episodes)),
        "return": {"mean": float(returns.mean()), "std": float(returns.std()),
                   "min": float(returns.min()), "max": float(returns.max())},
        "normalized_score": {"mean": float(scores.mean()), "std": float(scores.std()),
                             "min": float(scores.min()), "max": float(scores.max())},
    }  # fmt: skip


def summary(
    dataset: EpisodeDataset,
    kind: str,
    seed: int,
    settings: LocomotionDataConfig,
    parts: dict[str, list[Episode]],
    trainings: dict[str, sac.Training],
) -> dict[str, Any]:
    """What ``summary.json`` records of a dataset (see the module docstring)."""
    env_id = dataset.env_id
    name = d4rl_name(env_id)
    shortfalls = settings.shortfalls(kind)
    medium = trainings["medium"]
    if not medium.target_reached:
        shortfalls.append(
            f"the medium policy did not reach the target score {settings.target_score} in "
            f"{settings.sac_steps:,} SAC steps (it scored {medium.final_score:.1f}); its last "
            "policy was used"
        )
    return {
        "dataset": {"kind": kind, "env_id": env_id, "d4rl_counterpart": f"{name}-{kind}-v2",
                    **describe_dataset(dataset), **_returns(env_id, dataset.episodes)},
        "parts": {part: _returns(env_id, episodes) for part, episodes in parts.items()},
        "policies": {role: training.record() for role, training in trainings.items()},
        "reference_returns": {"random": REF_MIN_SCORE[name], "expert": REF_MAX_SCORE[name],
                              "source": REFERENCE_SOURCE},
        "env_version": ENV_VERSION_NOTE,
        "recipe": {"source": RECIPE_SOURCE, "seed": seed, "settings": settings.to_json(),
                   "d4rl_sizes": RECIPE, "sac": sac.SAC_SETTINGS,
                   "smaller_than_recipe": shortfalls},
        "provenance": provenance(),
    }  # fmt: skip


def make_dataset(
    env_id: str,
    kind: str,
    out: Path,
    *,
    seed: int = 0,
    settings: LocomotionDataConfig | None = None,
    policies: Path | None = None,
    progress: bool = True,
) -> Path:
    """Make the ``kind`` dataset of ``env_id`` into the new Minari directory ``out``, its
    ``summary.json`` inside; everything is checked before SAC trains, and ``out`` is written
    only once complete. Returns ``out``."""
    settings = settings or LocomotionDataConfig()
    check_request(env_id, kind, out, seed)
    if policies is not None:  # kept policies of other settings: refused before any training
        sac.kept_record(policies, "medium", _medium_key(env_id, seed, settings))
        if kind == "medium-expert":
            sac.kept_record(policies, "expert", _expert_key(env_id, seed, settings))
    spec, obs_space, _ = env_spaces(env_id, {})
    medium, replay = medium_training(env_id, seed, settings, policies, progress)
    trainings = {"medium": medium}
    if kind == "medium-replay":
        parts = {"replay": replay}
    else:
        seeds = stream_seed(seed, _MEDIUM_ROLLOUT)
        parts = {
            "medium": rollout(medium.model, env_id, settings.transitions, seeds, progress, "medium")
        }
    if kind == "medium-expert":
        trainings["expert"] = expert = expert_training(env_id, seed, settings, policies, progress)
        seeds = stream_seed(seed, _EXPERT_ROLLOUT)
        parts["expert"] = rollout(
            expert.model, env_id, settings.transitions, seeds, progress, "expert"
        )
    collection = {"recipe": RECIPE_SOURCE, "kind": kind, "seed": seed, **settings.to_json()}
    dataset = _dataset(env_id, [ep for episodes in parts.values() for ep in episodes], collection)
    save_dataset(dataset, out, env_spec=spec, observation_space=obs_space)
    atomic_write_json(out / SUMMARY, summary(dataset, kind, seed, settings, parts, trainings))
    return out

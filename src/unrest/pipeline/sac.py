"""Soft Actor-Critic (stable-baselines3, the ``sac`` extra) as D4RL's recipe uses it: trained
online on a locomotion env with periodic evaluations and an optional early stop at a target
score, its replay buffer read back as episodes, its policy sampled in rollouts and kept as
safetensors (never SB3's zip, whose settings are unpickled on load).

SAC: Haarnoja, Zhou, Abbeel and Levine, "Soft Actor-Critic", 2018,
https://arxiv.org/abs/1801.01290; the hyperparameters (``SAC_SETTINGS``) are stable-baselines3's
defaults, which are the paper's (256 x 256 networks, Adam 3e-4, batch 256, tau 0.005, learned
entropy coefficient) and those D4RL's rlkit SAC used.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

import unrest.envs
from unrest.config import ConfigError
from unrest.data.collect import collect_episodes
from unrest.data.episode import Episode
from unrest.data.validation import MIN_EPISODE_STEPS
from unrest.engine.checkpoint import load_tensors, save_tensors
from unrest.envs.locomotion import normalized_score
from unrest.files import atomic_write_json, read_json

# Passed to stable_baselines3.SAC beside the env, seed, buffer and learning_starts; recorded in
# every summary. CPU: a 256 x 256 MLP with batch 256 gains nothing from a GPU's launch costs.
SAC_SETTINGS: dict[str, Any] = {
    "policy": "MlpPolicy",
    "learning_rate": 3e-4,
    "batch_size": 256,
    "gamma": 0.99,
    "tau": 0.005,
    "ent_coef": "auto",
    "train_freq": 1,
    "gradient_steps": 1,
    "policy_kwargs": {"net_arch": [256, 256]},
    "device": "cpu",
}


def require_sb3() -> None:
    """Refuse, with the install line, where stable-baselines3 is missing."""
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        raise ConfigError(
            "make-dataset trains SAC with stable-baselines3, which is not installed: "
            "pip install 'unrest[sac]' (or the lock's pins)"
        ) from None


def new_sac(env_id: str, seed: int, buffer_size: int, learning_starts: int) -> Any:
    """An untrained SAC on a fresh ``env_id`` whose replay buffer holds ``buffer_size`` steps."""
    from stable_baselines3 import SAC

    return SAC(
        env=unrest.envs.make(env_id),
        seed=seed,
        buffer_size=buffer_size,
        learning_starts=learning_starts,
        verbose=0,
        **SAC_SETTINGS,
    )


class SampledPolicy:
    """A SAC actor as a rollout ``Policy`` that samples its squashed Gaussian, as D4RL's data
    were made: ``tanh(mean + std * eps)`` scaled into the action bounds, ``eps`` drawn from a
    generator seeded per episode, so an episode depends on its seed alone (not on torch's
    global generator, which training draws from)."""

    def __init__(self, model: Any, env: gym.Env, seed: int) -> None:
        del env  # collect_episodes's factory passes the env; the actor needs none of it
        self.actor, self.policy = model.actor, model.policy
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def act(self, observation: np.ndarray) -> np.ndarray:
        obs = torch.as_tensor(np.asarray(observation, dtype=np.float32)).reshape(1, -1)
        with torch.no_grad():
            mean, log_std, _ = self.actor.get_action_dist_params(obs)
        mean, std = mean[0].numpy(), np.exp(log_std[0].numpy())
        scaled = np.tanh(mean + std * self.rng.standard_normal(mean.shape))
        return np.asarray(self.policy.unscale_action(scaled), dtype=np.float32)


def sampled_episodes(
    model: Any, env_id: str, n_episodes: int, seed: int, info_keys: tuple[str, ...] = ()
) -> list[Episode]:
    """``n_episodes`` of ``model``'s sampled policy, episode ``i`` seeded ``seed + i``."""
    return collect_episodes(
        functools.partial(unrest.envs.make, env_id),
        functools.partial(SampledPolicy, model),
        n_episodes,
        seed,
        info_keys=info_keys,
        progress=False,
    )


def evaluate(model: Any, env_id: str, n_episodes: int, seed: int) -> dict[str, float]:
    """The mean undiscounted return of ``n_episodes`` sampled episodes and its normalized
    score (D4RL's reference returns)."""
    returns = [ep.total_reward for ep in sampled_episodes(model, env_id, n_episodes, seed)]
    mean = float(np.mean(returns))
    return {"mean_return": mean, "normalized_score": normalized_score(env_id, mean)}


@dataclass
class Training:
    """A SAC training's policy and what it did."""

    model: Any
    steps: int  # env steps trained (the replay buffer's size)
    evaluations: list[dict[str, float]] = field(default_factory=list)  # step, return, score
    target_reached: bool | None = None  # None: no target
    seconds: float = 0.0  # wall-clock time of the training, its evaluations included

    @property
    def final_score(self) -> float:
        return self.evaluations[-1]["normalized_score"]

    def record(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "evaluations": self.evaluations,
            "final_normalized_score": self.final_score,
            "target_reached": self.target_reached,
            "seconds": round(self.seconds, 1),
            "steps_per_second": round(self.steps / max(self.seconds, 1e-9), 1),
        }


def _monitor(
    bar: tqdm,
    every: int,
    evaluate_now: Callable[[int], dict[str, float]],
    target: float | None,
    evaluations: list[dict[str, float]],
) -> Any:
    """SB3's callback: ticks the bar, evaluates every ``every`` steps, stops at ``target``."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Monitor(BaseCallback):
        def _on_step(self) -> bool:
            bar.update(1)  # one env: one step per call
            if self.num_timesteps % every:
                return True
            evaluations.append(evaluate_now(self.num_timesteps))
            bar.set_postfix(score=f"{evaluations[-1]['normalized_score']:.1f}")
            return target is None or evaluations[-1]["normalized_score"] < target

    return Monitor()


def train_sac(
    env_id: str,
    seed: int,
    steps: int,
    *,
    learning_starts: int,
    eval_every: int,
    eval_episodes: int,
    eval_seed: int,
    target_score: float | None = None,
    progress: bool = True,
    desc: str = "SAC",
) -> Training:
    """Train SAC on ``env_id`` for at most ``steps`` env steps, evaluating the sampled policy
    every ``eval_every`` steps on the same ``eval_episodes`` episodes (seeds from
    ``eval_seed``); with ``target_score``, stop at the first evaluation that reaches it. The
    last evaluation is always that of the policy returned."""
    model = new_sac(env_id, seed, buffer_size=steps, learning_starts=learning_starts)
    evaluations: list[dict[str, float]] = []

    def evaluate_now(step: int) -> dict[str, float]:
        return {"step": step, **evaluate(model, env_id, eval_episodes, eval_seed)}

    started = time.perf_counter()
    with tqdm(total=steps, desc=desc, unit="step", disable=not progress) as bar:
        callback = _monitor(bar, eval_every, evaluate_now, target_score, evaluations)
        model.learn(total_timesteps=steps, callback=callback)
    trained = int(model.num_timesteps)
    if not evaluations or evaluations[-1]["step"] != trained:
        evaluations.append(evaluate_now(trained))
    reached = None if target_score is None else evaluations[-1]["normalized_score"] >= target_score
    return Training(model, trained, evaluations, reached, time.perf_counter() - started)


def replay_episodes(model: Any) -> list[Episode]:
    """The episodes of ``model``'s replay buffer, in the order they were played (the buffer is
    as large as the training, so it never wrapped). Actions as the env got them; an episode
    the training stopped in ends truncated; one shorter than the loaders keep is left out."""
    buffer = model.replay_buffer
    n = buffer.buffer_size if buffer.full else buffer.pos
    obs, next_obs = buffer.observations[:n, 0], buffer.next_observations[:n, 0]
    actions = model.policy.unscale_action(buffer.actions[:n, 0])
    rewards, dones = buffer.rewards[:n, 0], buffer.dones[:n, 0].astype(bool)
    timeouts = buffer.timeouts[:n, 0].astype(bool)
    ends = np.flatnonzero(dones)
    if not dones[-1]:
        ends = np.append(ends, n - 1)
    episodes: list[Episode] = []
    start = 0
    for end in (int(e) for e in ends):
        steps = end + 1 - start
        if steps >= MIN_EPISODE_STEPS:
            terminations, truncations = np.zeros(steps, bool), np.zeros(steps, bool)
            terminations[-1] = dones[end] and not timeouts[end]
            truncations[-1] = not terminations[-1]
            episodes.append(
                Episode(
                    observations=np.vstack([obs[start : end + 1], next_obs[end : end + 1]]).astype(
                        np.float32
                    ),
                    actions=actions[start : end + 1].astype(np.float32),
                    rewards=rewards[start : end + 1].astype(np.float32),
                    terminations=terminations,
                    truncations=truncations,
                )
            )
        start = end + 1
    return episodes


def save_training(directory: Path, name: str, training: Training, key: dict[str, Any]) -> None:
    """``NAME.safetensors`` (the policy's weights), then ``NAME.json`` (``key``, the settings
    it was trained with, and its record), the JSON last marking the pair complete."""
    save_tensors(directory / f"{name}.safetensors", training.model.policy.state_dict())
    atomic_write_json(directory / f"{name}.json", {"key": key, "training": training.record()})


def kept_record(directory: Path, name: str, key: dict[str, Any]) -> dict[str, Any] | None:
    """The record of the training ``save_training`` kept under ``name``, or None where there is
    none; a ConfigError where the one there was trained with other settings (or ``directory``
    is no directory), so that a run refuses it before it trains anything."""
    if directory.exists() and not directory.is_dir():
        raise ConfigError(f"--policies {directory}: exists and is not a directory")
    document_path = directory / f"{name}.json"
    if not document_path.is_file():
        return None
    document = read_json(document_path)
    if not isinstance(document, dict) or document.get("key") != key:
        found = document.get("key") if isinstance(document, dict) else document
        raise ConfigError(
            f"--policies {directory}: its {name} policy was trained with {found}, not {key}: "
            "choose another --policies directory"
        )
    return dict(document["training"])


def load_training(directory: Path, name: str, key: dict[str, Any]) -> Training | None:
    """The training ``save_training`` kept under ``name`` with these settings (``kept_record``),
    its policy's weights read as safetensors (anything else refused unread), else None."""
    record = kept_record(directory, name, key)
    if record is None:
        return None
    model = new_sac(key["env_id"], key["seed"], buffer_size=1, learning_starts=0)
    model.policy.load_state_dict(load_tensors(directory / f"{name}.safetensors"))
    return Training(
        model,
        int(record["steps"]),
        list(record["evaluations"]),
        record["target_reached"],
        float(record["seconds"]),
    )

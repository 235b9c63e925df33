"""Shared fixtures: tiny random datasets and a tiny-config factory."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence

import numpy as np
import pytest
import torch

from unrest.config import FitConfig, GPTConfig, resolve_fit_config
from unrest.data.episode import ActionSpec, Episode, EpisodeDataset

pytest_plugins = ["tests.durations"]  # the default run's CPU-time budget

# Tiny models run fastest on one thread, and a busy machine does not oversubscribe its cores;
# UNREST_THREADS keeps the CLI's and the trainer's thread policy (unrest.threads) there too.
torch.set_num_threads(1)
os.environ.setdefault("UNREST_THREADS", "1")

TINY_GPT = GPTConfig(n_layer=1, n_head=2, n_embd=16, dropout=0.0)
"""A trunk small enough for every unit test (dropout off, so outputs are deterministic)."""

BOX_SPEC = ActionSpec(kind="box", dim=2, low=(-2.0, 0.0), high=(2.0, 4.0))
DISCRETE_SPEC = ActionSpec(kind="discrete", dim=1, n=3)


def random_dataset(
    seed: int,
    lengths: Sequence[int],
    obs_dim: int,
    spec: ActionSpec,
    name: str = "random",
) -> EpisodeDataset:
    """Episodes of the given lengths with random observations, actions and rewards."""
    rng = np.random.default_rng(seed)
    episodes = []
    for t in lengths:
        obs = rng.normal(size=(t + 1, obs_dim)).astype(np.float32) * 2.0 + 1.0
        if spec.is_discrete:
            actions = rng.integers(0, spec.n, size=t).astype(np.int64)
        else:
            low, high = np.asarray(spec.low), np.asarray(spec.high)
            actions = rng.uniform(low, high, size=(t, spec.dim)).astype(np.float32)
        term = np.zeros(t, bool)
        term[-1] = True
        episodes.append(
            Episode(
                observations=obs,
                actions=actions,
                rewards=rng.normal(size=t).astype(np.float32),
                terminations=term,
                truncations=np.zeros(t, bool),
            )
        )
    return EpisodeDataset(tuple(episodes), obs_dim=obs_dim, action_spec=spec, name=name)


@pytest.fixture
def make_dataset() -> Callable[..., EpisodeDataset]:
    return random_dataset


@pytest.fixture
def box_dataset() -> EpisodeDataset:
    """Five Box episodes (obs_dim 3, 2 action dims), lengths 1 to 12."""
    return random_dataset(0, [3, 7, 12, 1, 9], obs_dim=3, spec=BOX_SPEC, name="box")


@pytest.fixture
def discrete_dataset() -> EpisodeDataset:
    """Four discrete episodes (obs_dim 2, 3 choices)."""
    return random_dataset(1, [5, 2, 8, 4], obs_dim=2, spec=DISCRETE_SPEC, name="discrete")


@pytest.fixture
def tiny_config() -> Callable[..., FitConfig]:
    """``tiny_config("policy.context=4", ...)``: the tiny preset, 20 steps per model."""

    def build(*assignments: str) -> FitConfig:
        base = [
            f"{part}.train.{key}={value}"
            for part in ("returns", "policy", "truncated")
            for key, value in (("steps", 20), ("batch_size", 16), ("warmup_steps", 5))
        ]
        return resolve_fit_config("tiny", assignments=[*base, *assignments], device="cpu")

    return build


@pytest.fixture(autouse=True)
def _seed_everything() -> None:
    torch.manual_seed(0)
    np.random.seed(0)

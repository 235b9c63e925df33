"""Numerical robustness: extreme reward scales, constant rewards, constant observation dims."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from unrest.config import resolve_fit_config
from unrest.data.episode import ActionSpec, Episode, EpisodeDataset
from unrest.methods import load_policy
from unrest.pipeline.fit import fit
from unrest.runs import load_npz


def dataset(reward_scale: float, constant_rewards: bool, seed: int = 0) -> EpisodeDataset:
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(12):
        t = int(rng.integers(15, 30))
        obs = rng.normal(size=(t + 1, 5)).astype(np.float32)
        obs[:, 2] = 7.0  # a constant feature: zero variance
        rewards = np.ones(t) if constant_rewards else rng.normal(size=t)
        episodes.append(Episode(
            observations=obs, actions=rng.uniform(-1, 1, (t, 2)).astype(np.float32),
            rewards=(rewards * reward_scale).astype(np.float32),
            terminations=np.r_[np.zeros(t - 1, bool), True], truncations=np.zeros(t, bool),
        ))  # fmt: skip
    return EpisodeDataset(tuple(episodes), 5, ActionSpec("box", 2, (-1.0, -1.0), (1.0, 1.0)))


@pytest.mark.parametrize(
    "scale, constant", [(1e6, False), (1e-6, False), (1.0, True)], ids=["1e6", "1e-6", "const"]
)
def test_training_uncertainty_and_planner_stay_finite(
    scale: float, constant: bool, tmp_path: Path
) -> None:
    config = resolve_fit_config("tiny", assignments=[
        "returns.train.steps=30", "policy.train.steps=30", "truncated.train.steps=30",
        "segmentation.eps_quantile=0.9", "segmentation.horizon=8",
        "segmentation.min_uncertain=3",
    ])  # fmt: skip
    data = dataset(scale, constant)
    for method in ("unrest", "dt"):
        run = tmp_path / method
        summaries = fit(replace(config, method=method), data, run, progress=False)
        for stage in summaries.values():
            loss = stage.get("final_loss")
            assert loss is None or np.isfinite(loss)
        planner = load_policy(run, n_envs=2)
        rng = np.random.default_rng(1)
        for _ in range(12):
            obs = rng.normal(size=(2, 5)).astype(np.float32)
            obs[:, 2] = 7.0
            actions = planner.act(obs, rng.normal(size=2) * scale)
            assert np.all(np.isfinite(actions))
            assert np.all(np.abs(actions) <= 1.0 + 1e-6)
            assert np.all(np.isfinite(planner.info["global_target"]))
    labels = load_npz(tmp_path / "unrest" / "uncertainty" / "labels.npz")
    for key in ("u", "mean_a", "var_a", "mean_s", "var_s"):
        assert np.all(np.isfinite(labels[key])), key
    assert np.all(labels["var_a"] > 0) and np.all(labels["var_s"] > 0)

"""ESPER's stages 1 and 2: the baselines' contract (every parameter moves after one update,
exact resumption, save / load) and a policy round trip through a fitted run."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.baselines.contract import assert_resume_is_bit_identical, unchanged_after_one_update
from tests.baselines.test_baselines import CPU, SMALL, dataset_of
from unrest.baselines.esper import (
    EpisodeSampler,
    assign_all,
    build_esper,
    expected_returns,
    fit_esper,
    load_esper,
    return_loss,
)
from unrest.config import (
    EsperConfig,
    TrainConfig,
    resolve_fit_config,
)
from unrest.data.episode import Episode, EpisodeDataset
from unrest.data.windows import pack
from unrest.engine.trainer import LossFn
from unrest.evaluation.evaluate import load_policy
from unrest.pipeline.fit import fit


def two_step(kind: str) -> EpisodeDataset:
    """The baselines' small datasets with every episode at least two steps long, so that the
    GRU's recurrent weights take part (the box bandit's episodes are one step)."""
    dataset = dataset_of(kind)
    if kind == "discrete":
        return dataset
    episodes = tuple(
        Episode(
            observations=np.concatenate([ep.observations, ep.observations[-1:] + 1.0]),
            actions=np.concatenate([ep.actions, -ep.actions]),
            rewards=np.concatenate([ep.rewards, ep.rewards]),
            terminations=np.array([False, True]),
            truncations=np.array([False, False]),
        )
        for ep in dataset.episodes
    )
    return replace(dataset, episodes=episodes)


def small(steps: int, batch_size: int = 16) -> EsperConfig:
    train_cfg = TrainConfig(lr=3e-3, batch_size=batch_size, steps=steps, checkpoint_every=2)
    return replace(EsperConfig(), train=train_cfg, hidden=SMALL, encoder_width=16, n_clusters=4)


@pytest.mark.parametrize("kind", ["discrete", "box"])
def test_every_parameter_of_both_stages_moves_after_one_update(tmp_path: Path, kind: str) -> None:
    dataset = two_step(kind)
    packed = pack(dataset)
    config = small(steps=1)
    clusters, head, sampler, cluster_loss = build_esper(dataset, packed, config, CPU)
    head_loss = return_loss(head, sampler, assign_all(clusters, sampler, packed.n_steps), 16)
    for name, module, loss_fn in (("c", clusters, cluster_loss), ("r", head, head_loss)):
        still = unchanged_after_one_update(
            tmp_path, module, loss_fn, config.train, packed.n_steps, name
        )
        assert not still, f"{kind}: unchanged after one update: {still}"


def test_resume_is_bit_identical(tmp_path: Path) -> None:
    dataset = dataset_of("box")
    config = small(steps=6)

    def build() -> tuple[torch.nn.Module, LossFn]:
        built = build_esper(dataset, pack(dataset), config, CPU, seed=3)
        return built[0], built[3]

    assert_resume_is_bit_identical(tmp_path, build, config.train, "c")


@pytest.mark.parametrize("kind", ["discrete", "box"])
def test_fit_save_load_gives_the_same_labels(tmp_path: Path, kind: str) -> None:
    dataset = dataset_of(kind)
    packed = pack(dataset)
    summary, arrays = fit_esper(
        dataset, packed, small(steps=5), tmp_path, seed=1, device=CPU, progress=False
    )
    assert summary["steps"] == [5, 5] and sum(summary["cluster_sizes"]) == packed.n_steps
    assert not (tmp_path / "checkpoints" / "clusters").exists()
    clusters, head = load_esper(tmp_path, CPU)
    assigned = assign_all(clusters, EpisodeSampler(dataset, packed, 64, CPU), packed.n_steps)
    np.testing.assert_array_equal(assigned, arrays["cluster"])
    labels = expected_returns(head, packed, assigned, CPU)
    np.testing.assert_array_equal(labels, arrays["expected_return"])
    assert summary["default_target"] == labels[packed.timestep == 0].max()


def test_a_fitted_run_plans_as_dt_from_its_best_label(tmp_path: Path) -> None:
    dataset = dataset_of("discrete")
    config = resolve_fit_config("tiny", assignments=[
        "method=esper", "esper.train.steps=5", "policy.train.steps=5", "policy.context=2",
    ])  # fmt: skip
    results = fit(config, dataset, tmp_path, progress=False)
    assert set(results) == {"esper", "policy"}
    obs = np.stack([ep.observations[0] for ep in dataset.episodes[:4]])
    first, second = load_policy(tmp_path, n_envs=4), load_policy(tmp_path, n_envs=4)
    for planner in (first, second):
        planner.reset()
    np.testing.assert_array_equal(first.act(obs, np.zeros(4)), second.act(obs, np.zeros(4)))
    assert first.default_target == results["esper"]["default_target"]


def test_long_episodes_are_read_in_segments() -> None:
    dataset = two_step("box")
    packed = pack(dataset)
    whole, cut = (EpisodeSampler(dataset, packed, n, CPU) for n in (64, 1))
    assert whole.n_episodes == dataset.n_episodes and set(whole.lengths) == {2}
    assert cut.n_episodes == packed.n_steps and set(cut.lengths) == {1}


def test_defaults_are_the_codes() -> None:
    assert (EsperConfig().action_weight, EsperConfig().adversary_weight) == (1.0, 1.0)


@pytest.mark.slow
def test_the_clusters_split_every_first_action_of_gambling(tmp_path: Path) -> None:
    # Seed 2's Gambling data: with hard straight-through samples at temperature 1 (the default
    # before) the clusters merged the small gamble's and the safe action's trajectories, so
    # both got their pooled expected return (-0.96) and the safe action's +1 was lost.
    from unrest.pipeline.collect import expert_dataset

    dataset = expert_dataset("unrest/Gambling-v0", 600, seed=2, progress=False)
    packed = pack(dataset)
    config = resolve_fit_config("tiny").esper
    _, arrays = fit_esper(dataset, packed, config, tmp_path, seed=2, device=CPU, progress=False)
    first = packed.timestep == 0
    actions = np.concatenate([ep.actions for ep in dataset.episodes]).reshape(-1)[first]
    clusters, labels = arrays["cluster"][first], arrays["expected_return"][first]
    groups = [set(clusters[actions == a]) for a in range(3)]
    assert all(not (groups[a] & groups[b]) for a, b in ((0, 1), (1, 2), (0, 2))), groups
    # Each action's label is near its expected payout: -5, -2.5 and +1.
    means = [float(labels[actions == a].mean()) for a in range(3)]
    assert means[2] > 0.5 and means[1] < -1.5 and means[0] < -4.0, means

"""SPLT: the baselines' contract (every parameter moves after one update, exact resumption,
save / load), a fitted run's planner through ``unrest evaluate``, the planner's worst case over
world latents, and (slow) its headline on the toy junction: fewer crashes than DT."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.baselines.contract import assert_resume_is_bit_identical, unchanged_after_one_update
from tests.baselines.test_baselines import CPU, dataset_of
from tests.baselines.test_esper import two_step
from unrest.baselines.splt import Splt, SpltSpec, build_splt, fit_splt, load_splt
from unrest.baselines.splt_planner import SpltPlanner, load_splt_policy, pool_scores
from unrest.config import (
    ConfigError,
    GPTConfig,
    SpltConfig,
    TrainConfig,
    resolve_fit_config,
)
from unrest.data.windows import pack
from unrest.engine.trainer import LossFn, train
from unrest.evaluation.evaluate import evaluate, load_policy, run_policy
from unrest.pipeline.collect import expert_dataset
from unrest.pipeline.fit import fit, training_plan

GPT_SMALL = GPTConfig(n_layer=1, n_head=2, n_embd=16, dropout=0.0)


def small(steps: int, batch_size: int = 16) -> SpltConfig:
    train_cfg = TrainConfig(lr=3e-3, batch_size=batch_size, steps=steps, checkpoint_every=2)
    return replace(SpltConfig(), gpt=GPT_SMALL, train=train_cfg, window=4, context=2, horizon=2)


@pytest.mark.parametrize("kind", ["discrete", "box"])
def test_every_parameter_moves_after_one_update(tmp_path: Path, kind: str) -> None:
    dataset = two_step(kind)
    config = small(steps=1)
    model, loss_fn, _ = build_splt(dataset, pack(dataset), config, CPU)
    still = unchanged_after_one_update(tmp_path, model, loss_fn, config.train, len(dataset), "s")
    assert not still, f"{kind}: unchanged after one update: {still}"


def test_resume_is_bit_identical(tmp_path: Path) -> None:
    dataset = two_step("box")
    config = small(steps=6)

    def build() -> tuple[torch.nn.Module, LossFn]:
        built = build_splt(dataset, pack(dataset), config, CPU, seed=3)
        return built[0], built[1]

    assert_resume_is_bit_identical(tmp_path, build, config.train, "s")


def plan(planner: SpltPlanner, obs: np.ndarray, steps: int) -> list[np.ndarray]:
    """``steps`` actions of every row, the observation held fixed."""
    planner.reset()
    return [planner.act(obs, np.zeros(len(obs))) for _ in range(steps)]


@pytest.mark.parametrize("kind", ["discrete", "box"])
def test_fit_save_load_round_trip(tmp_path: Path, kind: str) -> None:
    dataset = two_step(kind)
    packed = pack(dataset)
    config = small(steps=5)
    summary = fit_splt(dataset, packed, config, tmp_path, seed=1, device=CPU, progress=False)
    assert summary["steps"] == 5 and summary["plans_per_step"] == 32
    assert not (tmp_path / "checkpoints" / "splt").exists()
    loaded, _ = load_splt(tmp_path, CPU)
    trained, loss_fn, _ = build_splt(dataset, packed, config, CPU, seed=1)  # the same fit
    train(trained, loss_fn, config.train, n_samples=packed.n_steps, work_dir=tmp_path / "again",
          name="splt", seed=1, progress=False)  # fmt: skip
    for name, value in trained.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[name]), name
    obs = np.stack([ep.observations[0] for ep in dataset.episodes[:3]])
    spec, norm = dataset.action_spec, packed.norm
    first = plan(load_splt_policy(tmp_path, norm, spec, 3, CPU), obs, 3)
    second = plan(SpltPlanner(trained, norm, spec, 3, CPU, config), obs, 3)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_fitted_run_plans_through_evaluate(tmp_path: Path) -> None:
    dataset = dataset_of("discrete")  # the Bernoulli bandit's episodes
    config = resolve_fit_config("tiny", assignments=["method=splt", "splt.train.steps=5"])
    assert training_plan(config, len(dataset)) == {"splt": (5, 5)}
    results = fit(config, dataset, tmp_path / "run", progress=False)
    assert set(results) == {"splt"}
    obs = np.stack([ep.observations[0] for ep in dataset.episodes[:4]])
    first, second = load_policy(tmp_path / "run", n_envs=4), load_policy(tmp_path / "run", 4)
    assert isinstance(first, SpltPlanner)
    for a, b in zip(plan(first, obs, 2), plan(second, obs, 2), strict=True):
        np.testing.assert_array_equal(a, b)
    summary = evaluate(
        "unrest/BernoulliBandit-v0",
        run_policy(tmp_path / "run", horizon=1),
        episodes=6,
        seed=0,
        out=tmp_path / "eval.jsonl",
        n_envs=3,
        progress=False,
    )
    assert summary["episodes"] == 6
    with pytest.raises(ValueError, match="no setting"):
        load_policy(tmp_path / "run", eta=0.5)


# ---------------------------------------------------------------------------------------------
# The planner maximises the worst case over world latents


def test_pool_scores_takes_the_best_worst_case() -> None:
    # One row; world latents x policy latents. Policy 0 is the gamble (+2 in one world, -5 in
    # the other), policy 1 the safe +1 in both.
    scores = torch.tensor([[[2.0, 1.0], [-5.0, 1.0]]])  # [N=1, W=2, P=2]
    assert pool_scores(scores, "min")[0].tolist() == [1]
    assert pool_scores(scores, "max")[0].tolist() == [0]
    assert pool_scores(scores, "mean")[0].tolist() == [1]
    assert pool_scores(scores, "min")[1].tolist() == [1.0]


class RiggedSplt(Splt):
    """A hand-built world: policy latents with first digit 0 gamble (action +0.5), the others
    drive safely (-0.5). A gamble pays +2 a step under world latent 0 and -5 under every other
    world latent; a safe step pays +1 in every world; values are 0."""

    def act_step(
        self, states: torch.Tensor, actions: torch.Tensor, z_pi: torch.Tensor, read: torch.Tensor
    ) -> torch.Tensor:
        return torch.where(z_pi[:, :1] == 0, 0.5, -0.5)

    def world_step(
        self, states: torch.Tensor, actions: torch.Tensor, z_w: torch.Tensor, read: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        a = actions[torch.arange(len(read)), read, 0]  # [B] the action just planned
        lucky = (z_w == 0).all(-1)
        reward = torch.where(a > 0, torch.where(lucky, 2.0, -5.0), 1.0)
        return states[torch.arange(len(read)), read], reward, torch.zeros_like(reward)


@pytest.mark.parametrize(("aggregate", "gambles"), [("min", False), ("mean", False),
                                                     ("max", True)])  # fmt: skip
def test_the_planner_maximises_the_worst_world(aggregate: str, gambles: bool) -> None:
    dataset = two_step("box")  # actions in [-1, 1] raw, so the env action is the model's
    packed = pack(dataset)
    config = replace(small(steps=1), aggregate=aggregate, horizon=3)
    _, _, spec = build_splt(dataset, packed, config, CPU)
    assert isinstance(spec, SpltSpec)
    planner = SpltPlanner(RiggedSplt(spec, config), packed.norm, dataset.action_spec, 2, CPU,
                          config)  # fmt: skip
    obs = np.stack([ep.observations[0] for ep in dataset.episodes[:2]])
    for actions in plan(planner, obs, 3):
        low, high = dataset.action_spec.low[0], dataset.action_spec.high[0]
        expected = low + (1.5 if gambles else 0.5) * (high - low) / 2
        np.testing.assert_allclose(actions[:, 0], expected, rtol=1e-5)
        digit = planner.info["policy_latent"] & 1  # the chosen latent's first digit
        assert (digit == (0 if gambles else 1)).all()
        # worst case of the safe plan: 3 steps of +1 discounted; of the gamble: its best world
        score = sum(config.discount**k for k in range(3)) * (2.0 if gambles else 1.0)
        np.testing.assert_allclose(planner.info["plan_score"], score, rtol=1e-5)


def test_config_refuses_a_long_context_and_an_unknown_aggregate() -> None:
    with pytest.raises(ConfigError, match="context"):
        resolve_fit_config("tiny", assignments=["method=splt", "splt.context=11"])
    with pytest.raises(ConfigError):
        resolve_fit_config("tiny", assignments=["method=splt", "splt.aggregate=median"])


# ---------------------------------------------------------------------------------------------
# The headline


@pytest.mark.slow
def test_splt_crashes_less_than_dt_on_the_toy_junction(tmp_path: Path) -> None:
    # Villaflor et al.'s point: a return-conditioned DT copies the lucky gamblers, a planner
    # that takes the worst world latent slows down where the cross vehicle's type can hurt.
    dataset = expert_dataset("unrest/ToyDriving-v0", 400, seed=0, progress=False)
    crash = {}
    for method in ("dt", "splt"):
        config = resolve_fit_config("tiny", method=method)
        fit(config, dataset, tmp_path / method, progress=False)
        policy = run_policy(tmp_path / method, deterministic=True)
        summary = evaluate("unrest/ToyDriving-v0", policy, episodes=50, seed=500_000,
                           out=tmp_path / f"{method}.jsonl", n_envs=50, progress=False)  # fmt: skip
        crash[method] = float(summary["crash"]["mean"])
    print(f"toy junction, 50 episodes: crash rate SPLT {crash['splt']:.2f}, DT {crash['dt']:.2f}")
    assert crash["splt"] < crash["dt"] - 0.1, crash

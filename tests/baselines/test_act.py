"""ACT's critic and advantage target: the baselines' contract (every parameter moves after one
update, exact resumption, save / load), the policy round trip through a fitted run and
``unrest evaluate``, and the headline check (slow): ACT's return at least DT's on the toy
junction and on the Bernoulli bandit."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tests.baselines.contract import straight_and_resumed, unchanged_after_one_update
from tests.baselines.test_baselines import CPU, SMALL, dataset_of
from unrest.baselines.act import (
    AdvantageTarget,
    advantages,
    build_act,
    command_loss,
    fit_act,
    load_act,
)
from unrest.config import (
    ActConfig,
    TrainConfig,
    resolve_fit_config,
)
from unrest.data.windows import pack
from unrest.engine.trainer import LossFn
from unrest.evaluation.evaluate import evaluate, load_policy, run_policy
from unrest.pipeline.collect import expert_dataset
from unrest.pipeline.fit import fit
from unrest.runs import load_act_labels, stage_summary


def small(steps: int, batch_size: int = 16) -> ActConfig:
    train_cfg = TrainConfig(lr=3e-3, batch_size=batch_size, steps=steps, checkpoint_every=2)
    return replace(ActConfig(), train=train_cfg, hidden=SMALL)


@pytest.mark.parametrize("kind", ["discrete", "box"])
def test_every_parameter_of_both_stages_moves_after_one_update(tmp_path: Path, kind: str) -> None:
    dataset = dataset_of(kind)
    packed = pack(dataset)
    config = small(steps=1)
    critic, command, sampler, critic_loss = build_act(dataset, packed, config, CPU)
    labels = advantages(critic, sampler)
    second = command_loss(command, sampler, labels, config)
    for name, module, loss_fn in (("c", critic, critic_loss), ("a", command, second)):
        still = unchanged_after_one_update(
            tmp_path, module, loss_fn, config.train, packed.n_steps, name
        )
        assert not still, f"{kind}: unchanged after one update: {still}"
        # Only the Polyak targets are outside the optimiser.
        frozen = [k for k, v in module.named_parameters() if not v.requires_grad]
        assert all(k.startswith("target_") for k in frozen)


def test_resume_is_bit_identical(tmp_path: Path) -> None:
    dataset = dataset_of("box")
    config = small(steps=6)

    def build() -> tuple[torch.nn.Module, LossFn]:
        critic, _, _, loss_fn = build_act(dataset, pack(dataset), config, CPU, seed=3)
        return critic, loss_fn

    sa, sb = straight_and_resumed(tmp_path, build, config.train, "c")
    assert sa.keys() == sb.keys() and any(k.startswith("target_") for k in sa)
    for name, value in sa.items():
        assert torch.equal(value, sb[name]), name


@pytest.mark.parametrize("kind", ["discrete", "box"])
def test_fit_save_load_gives_the_same_labels_and_targets(tmp_path: Path, kind: str) -> None:
    dataset = dataset_of(kind)
    packed = pack(dataset)
    summary, arrays = fit_act(
        dataset, packed, small(steps=5), tmp_path, seed=1, device=CPU, progress=False
    )
    assert summary["steps"] == [5, 5] and summary["label_scale"] > 0
    assert not (tmp_path / "checkpoints" / "critic").exists()
    critic, command = load_act(tmp_path, CPU)
    _, _, sampler, _ = build_act(dataset, packed, small(steps=5), CPU)
    scale = packed.norm.return_scale
    np.testing.assert_array_equal(
        advantages(critic, sampler).astype(np.float64) * scale, arrays["advantage"]
    )
    target = AdvantageTarget(command, scale)(packed.states)
    assert target.shape == (packed.n_steps,)
    assert summary["share_at_target"] == float((arrays["advantage"] >= target).mean())


def test_a_fitted_run_conditions_on_its_advantage_target(tmp_path: Path) -> None:
    dataset = dataset_of("discrete")
    config = resolve_fit_config("tiny", assignments=[
        "method=act", "act.train.steps=5", "policy.train.steps=5", "policy.context=2",
    ])  # fmt: skip
    results = fit(config, dataset, tmp_path, progress=False)
    assert set(results) == {"act", "policy"}
    labels = load_act_labels(tmp_path)["advantage"]
    assert labels.shape == (pack(dataset).n_steps,)
    assert stage_summary(tmp_path, "policy")["policy"]["steps"] == 5
    obs = np.stack([ep.observations[0] for ep in dataset.episodes[:4]])
    first, second = load_policy(tmp_path, n_envs=4), load_policy(tmp_path, n_envs=4)
    for planner in (first, second):
        planner.reset()
    np.testing.assert_array_equal(first.act(obs, np.zeros(4)), second.act(obs, np.zeros(4)))
    # The condition is c(s_t) of the saved predictor, re-predicted at every step ...
    _, command = load_act(tmp_path / "act", CPU)
    norm = pack(dataset).norm
    expected = AdvantageTarget(command, norm.return_scale)(norm.normalize(obs))
    np.testing.assert_allclose(first.history.returns[:, 0], expected, rtol=1e-6)
    # ... and a given target is held constant, not counted down by the rewards.
    first.reset(target_return=0.3)
    for _ in range(2):
        first.act(obs, np.ones(4))
    np.testing.assert_allclose(first.history.returns[:, :2], 0.3, rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# The headline: DT conditioned on a return copies the lucky; ACT on an advantage does not.


def tiny_return(env_id: str, episodes: int, method: str, tmp_path: Path, **overrides: Any) -> float:
    """The sanity protocol (``scripts/sanity.py``) for one seed: the expert's data, a fit at
    ``--preset tiny``, 100 evaluation episodes on seeds no setting was chosen on."""
    dataset = expert_dataset(env_id, episodes, seed=0, progress=False)
    fit(resolve_fit_config("tiny", method=method), dataset, tmp_path / method, progress=False)
    summary = evaluate(
        env_id, run_policy(tmp_path / method, **overrides), episodes=100, seed=300,
        out=tmp_path / f"{method}.jsonl", n_envs=50, progress=False,
    )  # fmt: skip
    return float(summary["return"]["mean"])


HEADLINE = {
    # Bandit: P(arm | R = 1) is 50/50, so DT at R = 1 gets ~0.5; A(arm 1) = 0.9 - V is the
    # largest advantage, so ACT at c(s) pulls arm 1 (0.9). Both sample, as DoC's results do.
    "bandit": ("unrest/BernoulliBandit-v0", 1500, {"deterministic": False}, 1.0),
    # Junction: DT at the best return keeps its speed through the decision window (a lucky
    # gamble); the gamble's advantage is negative on average, so ACT slows down.
    "junction": ("unrest/ToyDriving-v0", 400, {}, None),
}


@pytest.mark.slow
@pytest.mark.timeout(1800)  # two tiny fits of the junction on a shared CPU
@pytest.mark.parametrize("task", list(HEADLINE))
def test_act_returns_at_least_dt(task: str, tmp_path: Path) -> None:
    env_id, episodes, overrides, dt_target = HEADLINE[task]
    targets = {} if dt_target is None else {"target_return": dt_target}
    dt = tiny_return(env_id, episodes, "dt", tmp_path, **overrides, **targets)
    act = tiny_return(env_id, episodes, "act", tmp_path, **overrides)
    print(f"{task}: ACT {act:.2f}, DT {dt:.2f}")
    assert act >= dt, (act, dt)


def test_defaults_are_the_codes() -> None:
    assert (ActConfig().expectile, ActConfig().command_expectile) == (0.5, 0.98)

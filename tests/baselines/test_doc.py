"""DoC: the baselines' contract (every parameter moves after one update, exact resumption,
save / load), a fitted run's policy through ``unrest evaluate``, and the bandit headline."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.baselines.contract import assert_resume_is_bit_identical, unchanged_after_one_update
from tests.baselines.test_baselines import CPU, SMALL, dataset_of
from tests.baselines.test_esper import two_step
from tests.pipeline.test_stochastic_tasks import dt_expected_return
from unrest.baselines.doc import NAME, DocPolicy, build_doc, fit_doc, load_doc
from unrest.config import (
    DocConfig,
    TrainConfig,
    resolve_fit_config,
)
from unrest.data.windows import pack
from unrest.engine.trainer import LossFn
from unrest.evaluation.evaluate import evaluate, load_policy, run_policy
from unrest.pipeline.collect import expert_dataset
from unrest.pipeline.fit import fit, training_plan


def small(steps: int, batch_size: int = 16) -> DocConfig:
    train_cfg = TrainConfig(lr=3e-3, batch_size=batch_size, steps=steps, checkpoint_every=2)
    return replace(
        DocConfig(), train=train_cfg, hidden=SMALL, encoder_width=16, energy_width=8, n_latents=4
    )


@pytest.mark.parametrize("kind", ["discrete", "box"])
def test_every_parameter_moves_after_one_update(tmp_path: Path, kind: str) -> None:
    dataset = two_step(kind)
    model, _, loss_fn = build_doc(dataset, pack(dataset), small(steps=1), CPU)
    still = unchanged_after_one_update(tmp_path, model, loss_fn, small(1).train, len(dataset), NAME)
    assert not still, f"{kind}: unchanged after one update: {still}"


def test_the_encoder_gets_no_gradient_from_the_energy_fit_nor_the_energy_from_the_leak() -> None:
    # The constraint is a min-max: the energy maximises its bound on z's information about the
    # outcome, the encoder minimises it through the energy's detached weights.
    dataset = two_step("discrete")
    model, sampler, _ = build_doc(dataset, pack(dataset), small(steps=1), CPU)
    terms = model.losses(sampler.sample(np.random.default_rng(0), 16))
    encoder = [*model.embed.parameters(), *model.encoder.parameters()]
    energy = list(model.energy_query.parameters())
    fit_grads = torch.autograd.grad(terms["energy_fit"], encoder, allow_unused=True)
    leak_grads = torch.autograd.grad(terms["leak"], energy, allow_unused=True)
    assert all(g is None for g in fit_grads) and all(g is None for g in leak_grads)
    leak_to_encoder = torch.autograd.grad(terms["leak"], encoder, allow_unused=True)
    assert any(g is not None and g.abs().sum() > 0 for g in leak_to_encoder)


def test_resume_is_bit_identical(tmp_path: Path) -> None:
    dataset = dataset_of("box")
    config = small(steps=6)

    def build() -> tuple[torch.nn.Module, LossFn]:
        built = build_doc(dataset, pack(dataset), config, CPU, seed=3)
        return built[0], built[2]

    assert_resume_is_bit_identical(tmp_path, build, config.train, "doc")


@pytest.mark.parametrize("kind", ["discrete", "box"])
def test_fit_save_load_round_trip(tmp_path: Path, kind: str) -> None:
    dataset = dataset_of(kind)
    packed = pack(dataset)
    summary = fit_doc(dataset, packed, small(steps=5), tmp_path, seed=1, device=CPU,
                      progress=False)  # fmt: skip
    assert summary["steps"] == 5 and not (tmp_path / "checkpoints" / NAME).exists()
    assert abs(sum(summary["on_data"]["latent_shares"]) - 1.0) < 1e-3
    first, doc = load_doc(tmp_path, CPU)
    second, _ = load_doc(tmp_path, CPU)
    for name, value in first.state_dict().items():
        assert torch.equal(value, second.state_dict()[name]), name
    states = torch.from_numpy(packed.states[:8])
    uniforms = torch.rand(8, 5, generator=torch.Generator().manual_seed(0))
    latents, values = first.choose(states, uniforms)
    assert latents.shape == values.shape == (8,)
    assert torch.equal(latents, second.choose(states, uniforms)[0])
    assert doc["extra"]["return_scale"] == packed.norm.return_scale


def test_a_fitted_run_evaluates_through_load_policy(tmp_path: Path) -> None:
    dataset = dataset_of("discrete")
    config = resolve_fit_config("tiny", assignments=["method=doc", "doc.train.steps=5"])
    results = fit(config, dataset, tmp_path / "run", progress=False)
    assert set(results) == {"doc"} and training_plan(config, 100)["doc"] == (5, 5)
    obs = np.stack([ep.observations[0] for ep in dataset.episodes[:4]])
    policies = [load_policy(tmp_path / "run", n_envs=4, deterministic=False) for _ in range(2)]
    for policy in policies:
        assert isinstance(policy, DocPolicy)
        policy.reset(seeds=np.arange(4) + 10)
    actions = [p.act(obs, np.zeros(4)) for p in policies]
    np.testing.assert_array_equal(actions[0], actions[1])  # the same seeds, the same draws
    assert actions[0].shape == (4,) and actions[0].dtype == np.int64
    with pytest.raises(ValueError, match="overrides"):
        load_policy(tmp_path / "run", target_return=1.0)
    summary = evaluate(
        "unrest/BernoulliBandit-v0", run_policy(tmp_path / "run"), episodes=4, seed=3,
        out=tmp_path / "eval.jsonl", n_envs=2, progress=False,
    )  # fmt: skip
    assert summary["episodes"] == 4 and len((tmp_path / "eval.jsonl").read_text().splitlines()) == 4


def test_defaults_are_the_codes() -> None:
    assert (DocConfig().energy_weight, DocConfig().n_samples) == (1.0, 100)


def doc_expected_return(tmp_path: Path, seed: int) -> float:
    """DoC's mean return on the bandit over 200 sampled-action episodes, ``--preset tiny``."""
    dataset = expert_dataset("unrest/BernoulliBandit-v0", 1500, seed=seed, progress=False)
    config = resolve_fit_config("tiny", assignments=["method=doc"], seed=seed)
    fit(config, dataset, tmp_path / f"doc_{seed}", progress=False)
    summary = evaluate(
        "unrest/BernoulliBandit-v0", run_policy(tmp_path / f"doc_{seed}", deterministic=False),
        episodes=200, seed=100, out=tmp_path / f"doc_{seed}.jsonl", n_envs=50, progress=False,
    )  # fmt: skip
    return float(summary["return"]["mean"])


@pytest.mark.slow
def test_doc_pulls_the_good_arm_where_dt_is_stuck_at_half_on_the_bandit(tmp_path: Path) -> None:
    # DoC's headline (Sec. 6.1, its Bernoulli bandit): P(arm | R = 1) is 50/50 in the data, so
    # DT asked for R = 1 gets ~0.5; DoC's latent says which arm, not whether it paid, and the
    # value picks arm 1's latent: ~0.9. Thresholds from what it does: 0.89-0.95 per seed in
    # results/sanity (data seeds 0-2, dev seeds 7-8), 0.83 here (seed 0, evaluation seeds
    # 100+; its arm-1 code pulls arm 1 with p = 0.98, so 0.88 expected, 0.023 standard error);
    # DoC >= 0.75 keeps ~3 standard errors below that, and it must beat DT by 0.15.
    dt = dt_expected_return("unrest/BernoulliBandit-v0", 1500, 1.0, tmp_path)
    doc = doc_expected_return(tmp_path, seed=0)
    print(f"Bernoulli bandit, 1500 episodes: DoC {doc:.2f}, DT at R = 1 {dt:.2f}")
    assert doc >= 0.75 and doc > dt + 0.15, (doc, dt)

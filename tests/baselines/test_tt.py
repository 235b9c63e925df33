"""TT: the discretiser, the baselines' contract (every parameter moves after one update, exact
resumption, save / load), beam search on a hand-built model, and a fitted run's policy through
``unrest evaluate``."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.baselines.contract import assert_resume_is_bit_identical, unchanged_after_one_update
from tests.baselines.test_act import tiny_return
from tests.baselines.test_baselines import CPU, dataset_of
from unrest.baselines.tt import (
    NAME,
    TtPolicy,
    beam_search,
    bin_edges,
    build_tt,
    centres,
    decode,
    encode,
    fit_tt,
    load_tt,
)
from unrest.config import (
    GPTConfig,
    TrainConfig,
    TtConfig,
    resolve_fit_config,
)
from unrest.data.windows import pack
from unrest.engine.trainer import LossFn
from unrest.evaluation.evaluate import evaluate, load_policy, run_policy
from unrest.pipeline.fit import fit, training_plan


def small(steps: int, batch_size: int = 8) -> TtConfig:
    train_cfg = TrainConfig(lr=3e-3, batch_size=batch_size, steps=steps, checkpoint_every=2)
    gpt = GPTConfig(n_layer=1, n_head=2, n_embd=16, dropout=0.0)
    return replace(TtConfig(), train=train_cfg, gpt=gpt, n_bins=16, context=4, beam=4, horizon=2)


@pytest.mark.parametrize("kind", ["quantile", "uniform"])
def test_discretiser_round_trips_within_a_bin_and_matches_a_slow_loop(kind: str) -> None:
    rng = np.random.default_rng(0)
    data = np.stack([rng.normal(size=500), rng.exponential(size=500), rng.integers(0, 3, 500)], 1)
    edges = bin_edges(data, 10, kind)  # [3, 11]
    x = torch.from_numpy(data.astype(np.float32))
    bins = encode(torch.from_numpy(edges), x)
    # The slow reference: per value, the last bin whose lower edge it reaches.
    for i in range(0, 500, 7):
        for d in range(3):
            want = max(b for b in range(10) if b == 0 or edges[d, b] <= data[i, d])
            assert bins[i, d] == want, (i, d)
    back = decode(torch.from_numpy(edges), bins)
    width = torch.from_numpy(edges[:, 1:] - edges[:, :-1]).T.contiguous()  # [10, 3]
    half = width.gather(0, bins) / 2 + 1e-5
    assert ((back - x).abs() <= half).all()
    assert torch.equal(centres(torch.from_numpy(edges))[0], torch.from_numpy(
        (edges[0, :-1] + edges[0, 1:]) / 2))  # fmt: skip


@pytest.mark.parametrize("kind", ["discrete", "box"])
def test_every_parameter_moves_after_one_update(tmp_path: Path, kind: str) -> None:
    dataset = dataset_of(kind)
    model, _, loss_fn = build_tt(dataset, pack(dataset), small(steps=1), CPU)
    still = unchanged_after_one_update(tmp_path, model, loss_fn, small(1).train, len(dataset), NAME)
    assert not still, f"{kind}: unchanged after one update: {still}"


def test_resume_is_bit_identical(tmp_path: Path) -> None:
    dataset = dataset_of("box")
    config = small(steps=6)

    def build() -> tuple[torch.nn.Module, LossFn]:
        built = build_tt(dataset, pack(dataset), config, CPU, seed=3)
        return built[0], built[2]

    assert_resume_is_bit_identical(tmp_path, build, config.train, NAME)


@pytest.mark.parametrize("kind", ["discrete", "box"])
def test_fit_save_load_round_trip(tmp_path: Path, kind: str) -> None:
    dataset = dataset_of(kind)
    packed = pack(dataset)
    summary = fit_tt(dataset, packed, small(steps=5), tmp_path, seed=1, device=CPU,
                     progress=False)  # fmt: skip
    assert summary["steps"] == 5 and not (tmp_path / "checkpoints" / NAME).exists()
    first, _ = load_tt(tmp_path, CPU)
    second, _ = load_tt(tmp_path, CPU)
    for name, value in first.state_dict().items():
        assert torch.equal(value, second.state_dict()[name]), name
    assert first.edges.abs().sum() > 0  # the discretiser travels with the weights
    tokens = torch.randint(0, 16, (3, 2 * first.width))
    with torch.no_grad():
        full = first(tokens)[:, -1]
        last = first.next_logits(tokens)
    finite = last.isfinite()
    torch.testing.assert_close(full[finite], last[finite])
    assert torch.equal(last, second.next_logits(tokens))


def test_no_prediction_reads_a_past_value_token() -> None:
    # The code's attention mask: a value token is hindsight (its episode's future return), so
    # changing one changes no logit but its own position's (the next observation token, which
    # it reaches through its own residual stream, as in the code), in training and planning.
    torch.manual_seed(0)
    model = build_tt(dataset_of("box"), pack(dataset_of("box")), small(steps=1), CPU)[0].eval()
    w = model.width
    tokens = torch.randint(0, 16, (2, 3 * w + 2))
    edited = tokens.clone()
    value = 2 * w - 1  # the second transition's value token
    edited[:, value] = (tokens[:, value] + 5) % 16
    with torch.no_grad():
        before, after = model(tokens), model(edited)
        last = model.next_logits(tokens), model.next_logits(edited)
    others = torch.arange(tokens.shape[1]) != value
    torch.testing.assert_close(before[:, others], after[:, others], rtol=0, atol=0)
    assert not torch.equal(before[:, value], after[:, value])
    torch.testing.assert_close(*last, rtol=0, atol=0)
    # An observation token does reach later predictions (the mask hides values only).
    edited[:, w] = (tokens[:, w] + 5) % 16
    with torch.no_grad():
        assert not torch.equal(model(edited)[:, -1], before[:, -1])


def test_beam_search_finds_the_best_sequence_a_greedy_plan_misses() -> None:
    # One observation token (always bin 0), one action token of 4 bins, a reward and a value
    # (always 0). Reward bins' centres 0, 1, 3, 10. First step: actions 0-3 pay 0, 1, 1, 3
    # (greedy takes 3); second step: 10 after action 0 then action 3, else 0. Best plan: 0
    # then 3, score 0 + 0.9 * 10 = 9; the greedy plan (beam 1) scores 3.
    width, n = 4, 4
    reward_centres = torch.tensor([0.0, 1.0, 3.0, 10.0])
    first_step = torch.tensor([0, 1, 1, 2])

    def next_logits(x: torch.Tensor) -> torch.Tensor:  # [M, L] -> [M, n]
        length = x.shape[1]
        if length % width == 1:  # an action: uniform
            return torch.zeros(len(x), n)
        target = torch.zeros(len(x), dtype=torch.long)  # observation and value: bin 0
        if length % width == 2:  # the reward of the action just drawn
            act = x[:, -1]
            bonus = torch.where((x[:, 1] == 0) & (act == 3), 3, 0)
            target = first_step[act] if length // width == 0 else bonus
        return torch.full((len(x), n), -30.0).scatter(1, target[:, None], 30.0)

    # Beam 4 x expand 4: the first step draws each action once (and action 0 twelve more
    # times), so all four survive the cut to 4; the second draws each action per kept one.
    quarter = (torch.arange(4) + 0.5) / 4
    h0 = torch.cat([quarter, torch.full((12,), 0.125)])
    uniforms = torch.stack([h0, quarter.repeat(4)]).view(1, 2, 16, 1)
    prefix = torch.zeros(1, 1, dtype=torch.long)  # the current observation
    kw = dict(obs_dim=1, act_dim=1, reward_centres=reward_centres, value_centres=torch.zeros(n),
              discount=0.9, top_p=1.0, max_tokens=64)  # fmt: skip
    first, score = beam_search(next_logits, prefix, uniforms, beam=4, **kw)  # type: ignore[arg-type]
    assert first[0, 0] == 0 and first[0, 1] == 0 and abs(float(score[0]) - 9.0) < 1e-4
    greedy, greedy_score = beam_search(next_logits, prefix, uniforms, beam=1, **kw)  # type: ignore[arg-type]
    assert greedy[0, 0] == 3 and abs(float(greedy_score[0]) - 3.0) < 1e-4


def test_a_fitted_run_evaluates_through_load_policy(tmp_path: Path) -> None:
    dataset = dataset_of("discrete")
    config = resolve_fit_config("tiny", assignments=["method=tt", "tt.train.steps=5"])
    results = fit(config, dataset, tmp_path / "run", progress=False)
    assert set(results) == {"tt"} and training_plan(config, 100)["tt"] == (5, 5)
    obs = np.stack([ep.observations[0] for ep in dataset.episodes[:4]])
    policies = [
        load_policy(tmp_path / "run", n_envs=4, beam=4, horizon=2, deterministic=False)
        for _ in range(2)
    ]
    for policy in policies:
        assert isinstance(policy, TtPolicy) and (policy.beam, policy.horizon) == (4, 2)
        policy.reset(seeds=np.arange(4) + 10)
    for _ in range(3):  # the history grows; the same seeds give the same plans
        actions = [p.act(obs, np.ones(4)) for p in policies]
        np.testing.assert_array_equal(actions[0], actions[1])
    assert actions[0].shape == (4,) and actions[0].dtype == np.int64
    with pytest.raises(ValueError, match="overrides"):
        load_policy(tmp_path / "run", target_return=1.0)
    summary = evaluate(
        "unrest/BernoulliBandit-v0", run_policy(tmp_path / "run", beam=2), episodes=4, seed=3,
        out=tmp_path / "eval.jsonl", n_envs=2, progress=False,
    )  # fmt: skip
    assert summary["episodes"] == 4 and len((tmp_path / "eval.jsonl").read_text().splitlines()) == 4


def test_inference_seconds_per_step_at_the_default_beam_and_horizon(tmp_path: Path) -> None:
    # Reported, not a bar: the tiny preset's model on the box bandit, one env, the defaults.
    dataset = dataset_of("box")
    config = resolve_fit_config("tiny", assignments=["method=tt", "tt.train.steps=2"])
    fit(config, dataset, tmp_path / "run", progress=False)
    policy = load_policy(tmp_path / "run", n_envs=1)
    assert isinstance(policy, TtPolicy) and (policy.beam, policy.horizon) == (8, 3)
    policy.reset(seeds=np.array([0]))
    obs = dataset.episodes[0].observations[:1]
    start = time.perf_counter()
    for _ in range(5):
        policy.act(obs, np.zeros(1))
    print(f"TT: {(time.perf_counter() - start) / 5:.3f} s per env step (beam 8, horizon 3)")


def test_defaults_are_the_codes() -> None:
    assert (TtConfig().n_bins, TtConfig().action_weight, TtConfig().beam) == (100, 5.0, 8)
    assert TtConfig().context_transitions == 5  # the code's; the tiny preset plans from 0


@pytest.mark.slow
@pytest.mark.timeout(3600)  # two tiny fits of the junction and TT's beam search on a shared CPU
def test_tt_returns_at_least_bc_on_the_toy_junction(tmp_path: Path) -> None:
    # results/sanity/README.md: planning from the current observation (the tiny preset), the
    # planner keeps to the careful drivers' actions at the cross vehicle's appearance, so it
    # should do at least as well as cloning the expert mix. Before the value mask and the
    # preset's history of 0: TT -0.04 against BC 0.64 here.
    bc = tiny_return("unrest/ToyDriving-v0", 400, "bc", tmp_path)
    tt = tiny_return("unrest/ToyDriving-v0", 400, "tt", tmp_path)
    print(f"toy junction: TT {tt:.2f}, BC {bc:.2f}")
    assert tt >= bc, (tt, bc)

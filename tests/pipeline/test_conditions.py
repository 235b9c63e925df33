"""UNREST's conditions at training and test time: each one the policy reads at test time must
be one it was trained on (issue: R^h scale, global-return target, t = 0, eps, dummy token)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from unrest.config import PRESETS, resolve_fit_config
from unrest.data.windows import QUANTILE_LEVELS, pack, timestep_quantiles
from unrest.methods import load_policy
from unrest.pipeline.fit import fit
from unrest.pipeline.suites import ENTRIES
from unrest.runs import RunDirError, load_decision_model, load_npz
from unrest.uncertainty.predictors import KNNPredictor, leave_episode_out_flags
from unrest.uncertainty.segment import hold_coverage, span_statistics, typical_reset_span


def test_span_statistics_match_a_loop_over_spans() -> None:
    rng = np.random.default_rng(0)
    span = rng.integers(0, 6, size=400)
    span[span == 4] = 1  # span 4 never occurs: it borrows from its nearest seen span (3)
    values = np.where(span > 0, 3.0 * span + rng.normal(size=400) * (1 + span), 0.0)
    mean, std = span_statistics(span, values, horizon=7)
    floor = 0.1 * values[span > 0].std()
    for h, source in [(1, 1), (2, 2), (3, 3), (4, 3), (5, 5), (6, 5), (7, 5)]:
        picked = values[span == source]
        assert mean[h] == pytest.approx(picked.mean())
        assert std[h] == pytest.approx(max(picked.std(), floor))
    assert (mean[0], std[0]) == (0.0, 1.0)


def test_typical_reset_span_is_the_length_a_tenth_of_the_chunks_reach() -> None:
    # Chunks of lengths 5, 2, 2 and 3 (uncertain steps between), cut by H = 4: 4+1, 2, 2, 3.
    span = np.array([4, 3, 2, 1, 1, 0, 2, 1, 0, 0, 2, 1, 3, 2, 1])
    assert typical_reset_span(span, horizon=4) == 4  # the longest of 5 chunks (ceil(0.5) = 1)
    assert typical_reset_span(span, horizon=4, share=0.5) == 2
    assert typical_reset_span(np.zeros(5, np.int64), horizon=4) == 0


def test_timestep_quantiles_match_a_loop(make_dataset, box_dataset) -> None:
    packed = pack(
        make_dataset(3, [30, 25, 12, 40, 30] * 4, obs_dim=2, spec=box_dataset.action_spec)
    )
    values = packed.returns(1.0)
    table = timestep_quantiles(values, packed.timestep)
    assert table.shape == (40, QUANTILE_LEVELS.size)
    for t in (0, 5, 29):
        np.testing.assert_allclose(
            table[t], np.quantile(values[packed.timestep == t], QUANTILE_LEVELS)
        )
    # Timestep 39 is reached by 4 episodes: it pools back to timesteps with >= 10 steps in all.
    pooled = values[packed.timestep >= 37]  # 4 steps a timestep: 39, 38, 37
    np.testing.assert_allclose(table[39], np.quantile(pooled, QUANTILE_LEVELS))


@pytest.fixture(scope="module")
def fitted(tmp_path_factory: pytest.TempPathFactory):
    """A tiny UNREST run on random episodes, and its data."""
    from tests.conftest import BOX_SPEC, random_dataset

    dataset = random_dataset(4, [12, 30, 25, 18, 40, 22, 35, 16], obs_dim=3, spec=BOX_SPEC)
    config = resolve_fit_config(
        "tiny",
        assignments=[
            *(f"{m}.train.{k}={v}" for m in ("returns", "policy", "truncated")
              for k, v in (("steps", 20), ("batch_size", 16), ("warmup_steps", 5))),
            "segmentation.horizon=10", "segmentation.min_uncertain=3",
        ],
        device="cpu",
    )  # fmt: skip
    run = tmp_path_factory.mktemp("conditions") / "run"
    fit(config, dataset, run, progress=False)
    return run, dataset, config


def test_the_policy_reads_span_returns_standardised_per_span(fitted) -> None:
    run, dataset, _ = fitted
    labels = load_npz(run / "uncertainty" / "labels.npz")
    policy = load_decision_model(run / "policy", "policy", torch.device("cpu"))
    span = torch.from_numpy(labels["span"].astype(np.int64))
    value = torch.from_numpy(labels["truncated_return"].astype(np.float32))
    z = policy.normalize_condition(value, span).numpy()
    for h in np.unique(labels["span"][labels["span"] > 0]):
        at_h = z[labels["span"] == h]
        assert abs(at_h.mean()) < 1e-4, h
        if at_h.size > 2 and value.numpy()[labels["span"] == h].std() > 0.1:
            assert at_h.std() == pytest.approx(1.0, abs=1e-3), h
    # Before the fix R^h was divided by a typical episode return: far from unit scale.
    assert np.abs(value.numpy() / dataset.norm_stats().return_scale).std() < 0.5 * z.std()


def test_no_step_without_history_is_labelled_uncertain(fitted) -> None:
    run, _, _ = fitted
    labels = load_npz(run / "uncertainty" / "labels.npz")
    first = labels["timestep"] == 0
    assert not labels["labelled"][first].any() and labels["labelled"][~first].all()
    assert (labels["u"][first] == 0).all()
    assert not labels["uncertain_step"][first].any()
    eps = json.loads((run / "uncertainty" / "done.json").read_text())["eps"]
    assert eps == pytest.approx(np.quantile(labels["u"][~first], 0.95))


def test_every_preset_thresholds_by_a_quantile() -> None:
    for preset in PRESETS:
        assert 0.0 < resolve_fit_config(preset).segmentation.eps_quantile < 1.0, preset


def test_a_segmentation_outside_1_to_50_percent_warns(fitted, tmp_path: Path) -> None:
    _, dataset, config = fitted
    config = replace(config, segmentation=replace(config.segmentation, eps_quantile=0.05))
    from unrest.pipeline.fit import prepare_run, run_stage

    ctx = prepare_run(config, dataset, tmp_path / "run", progress=False)
    run_stage(ctx, "returns")
    summary = run_stage(ctx, "uncertainty")
    assert summary["share_in_uncertain_parts"] > 0.5
    assert "uncertain parts" in summary["warning"]


def test_the_one_hot_reads_the_data_median_at_each_timestep(fitted) -> None:
    run, dataset, _ = fitted
    table = load_npz(run / "policy" / "global_targets.npz")["quantiles"]
    planner = load_policy(run, n_envs=1)
    fed = []
    obs = dataset.episodes[0].observations
    for t in range(8):
        planner.act(obs[t][None], np.array([0.5]))
        fed.append(planner.info["global_condition"][0])
    np.testing.assert_allclose(fed, table[:8, 10])  # level 0.5 is column 10
    # The DT convention stays reachable: an explicit target is counted down by the rewards.
    planner.reset(target_return=7.0)
    fed = []
    for t in range(3):
        planner.act(obs[t][None], np.array([0.5]))
        fed.append(planner.info["global_condition"][0])
    np.testing.assert_allclose(fed, [7.0, 6.5, 6.0])


def test_the_planner_resets_to_a_span_the_policy_was_trained_on(fitted) -> None:
    run, _, _ = fitted
    labels = load_npz(run / "uncertainty" / "labels.npz")
    planner = load_policy(run, n_envs=1, guided=False)
    assert planner.reset_span == typical_reset_span(labels["span"], 10)
    assert planner.reset_span <= labels["span"].max()
    paper = load_policy(run, n_envs=1, guided=False, reset_span="horizon")
    assert paper.reset_span == 10


def test_the_predictor_flags_the_states_training_put_in_uncertain_parts(fitted) -> None:
    run, _, _ = fitted
    labels = load_npz(run / "uncertainty" / "labels.npz")
    planner = load_policy(run)
    predictor = planner.predictor
    assert isinstance(predictor, KNNPredictor)
    np.testing.assert_array_equal(predictor.u, labels["in_uncertain_part"].astype(np.float32))
    assert predictor.eps == 0.5
    done = json.loads((run / "predictor" / "done.json").read_text())
    assert planner.hold == done["hold"]


def test_the_calibrated_hold_is_the_shortest_that_covers_the_uncertain_parts(fitted) -> None:
    run, _, config = fitted
    done = json.loads((run / "predictor" / "done.json").read_text())
    labels = load_npz(run / "uncertainty" / "labels.npz")
    planner = load_policy(run)
    rows = np.arange(len(labels["u"]))  # the tiny run's episodes are all under 50k steps
    flags = leave_episode_out_flags(
        planner.predictor, planner.predictor.states, rows, labels["episode_id"]
    )
    part, episode = labels["in_uncertain_part"].astype(bool), labels["episode_id"]
    holds = np.arange(1, config.segmentation.min_uncertain + 1)
    covered, _ = hold_coverage(flags, part, episode, holds)
    good = holds[covered >= 0.9]
    assert done["hold"] == (good[0] if good.size else holds[-1])
    assert done["hold_covers_uncertain_parts"] == pytest.approx(covered[done["hold"] - 1])


def test_hold_coverage_matches_a_loop() -> None:
    rng = np.random.default_rng(1)
    episode = np.repeat(np.arange(6), 15)
    flags, part = rng.random(90) < 0.15, rng.random(90) < 0.4
    covered, certain = hold_coverage(flags, part, episode, np.array([1, 3]))
    for i, hold in enumerate((1, 3)):
        cover = np.zeros(90, bool)
        for t in range(90):
            lo = max(t - hold + 1, 15 * episode[t])
            cover[t] = flags[lo : t + 1].any()
        assert covered[i] == pytest.approx(cover[part].mean())
        assert certain[i] == pytest.approx(cover[~part].mean())


def test_the_papers_step_flags_stay_one_setting_away(fitted, tmp_path: Path) -> None:
    _, dataset, config = fitted
    config = replace(config, predictor=replace(config.predictor, target="step"))
    fit(config, dataset, tmp_path / "step", progress=False)
    labels = load_npz(tmp_path / "step" / "uncertainty" / "labels.npz")
    planner = load_policy(tmp_path / "step")
    assert isinstance(planner.predictor, KNNPredictor)
    np.testing.assert_allclose(planner.predictor.u, labels["u"].astype(np.float32))
    done = json.loads((tmp_path / "step" / "predictor" / "done.json").read_text())
    assert planner.hold == done["hold"] and done["target"] == "step"
    assert load_policy(tmp_path / "step", hold_uncertain=1).hold == 1


def test_truncated_returns_learn_the_certain_steps_labels(fitted) -> None:
    run, _, _ = fitted
    labels = load_npz(run / "uncertainty" / "labels.npz")
    spec = json.loads((run / "truncated" / "truncated.json").read_text())["spec"]
    certain = labels["truncated_return"][labels["span"] > 0]
    assert spec["target_mean"] == pytest.approx(certain.mean())
    assert spec["target_std"] == pytest.approx(certain.std())


def test_a_policy_never_trained_on_the_dummy_token_is_not_fed_one(fitted, tmp_path: Path) -> None:
    _, dataset, config = fitted
    config = replace(config, segmentation=replace(config.segmentation, mode="fixed"))
    fit(config, dataset, tmp_path / "fixed", progress=False)
    with pytest.raises(RunDirError, match="without dummy tokens"):
        load_policy(tmp_path / "fixed")
    planner = load_policy(tmp_path / "fixed", guided=False)
    planner.act(dataset.episodes[0].observations[:1], np.zeros(1))
    assert planner.info["h"][0] > 0
    fixed = next(e for e in ENTRIES if e.name == "fixed-horizon segmentation")
    assert ("guided", False) in fixed.planner

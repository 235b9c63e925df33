"""``unrest diagnose``: each reading measures what it says, and the command runs on a tiny run."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.pipeline.test_cli import TINY, invoke, toy_data, unrest_run  # noqa: F401 (fixtures)
from unrest.data.io import load_dataset
from unrest.data.windows import pack
from unrest.evaluation.diagnose import condition_sensitivity, relabel
from unrest.methods import checked_run
from unrest.runs import load_decision_model, load_npz, read_data_document
from unrest.uncertainty.predictors import KNNPredictor, leave_episode_out_flags


def test_diagnose_writes_every_section_and_report_draws_it(unrest_run: Path, toy_data: Path):  # noqa: F811
    out = unrest_run / "diag" / "d.json"
    code, output = invoke(
        "diagnose", unrest_run, "--data", toy_data, "--env", "unrest/ToyDriving-v0",
        "--episodes", 2, "--windows", 200, "--out", out,
    )  # fmt: skip
    assert code == 0, output
    d = json.loads(out.read_text())
    assert d["data_is_the_runs_own"] and d["flagging"]["leave_episode_out"]
    sens = d["condition_sensitivity"]
    assert set(sens) == {"span_return", "global_return"}
    assert all(math.isfinite(v) and v >= 0 for v in sens.values())
    t0 = d["labels"]["u_at_t0"]
    assert 0.0 <= t0["share_above_eps"] <= 1.0
    assert t0["quantiles"]["0.1"] <= t0["quantiles"]["0.5"] <= t0["quantiles"]["0.9"]
    # The share above eps agrees with where eps falls among the quantiles of u at t = 0.
    if t0["quantiles"]["0.1"] > d["labels"]["eps"]:
        assert t0["share_above_eps"] >= 0.85
    if t0["quantiles"]["0.9"] < d["labels"]["eps"]:
        assert t0["share_above_eps"] <= 0.15
    roll = d["rollouts"]
    assert roll["steps"] == len(roll["fed_bin"]) == len(roll["realised_bin"]) > 0
    assert 0 <= roll["share_fed_in_rare_bins"] <= 1 and 0 <= roll["share_dummy"] <= 1
    assert out.with_suffix(".png").stat().st_size > 1000
    (unrest_run / "diagnose.json").write_text(out.read_text())
    code, output = invoke("report", unrest_run, "--no-rollouts")
    assert code == 0, output
    assert any(p.name.endswith("diagnostics.png") for p in (unrest_run / "figures").iterdir())


def test_diagnose_relabels_as_the_uncertainty_stage_did(unrest_run: Path, toy_data: Path):  # noqa: F811
    # The stage's labels.npz against diagnose's relabelling of the same data: one rule for u_t
    # (t = 0 left unlabelled) and for the segmentation at the run's eps.
    packed = pack(load_dataset(toy_data), read_data_document(unrest_run)[1])
    labels = relabel(unrest_run, checked_run(unrest_run)[0], packed)
    saved = load_npz(unrest_run / "uncertainty" / "labels.npz")
    first = packed.timestep == 0
    assert np.all(labels["u"][first] == 0.0) and np.all(saved["u"][first] == 0.0)
    np.testing.assert_array_equal(labels["u"][~first], labels["u_raw"][~first])
    np.testing.assert_allclose(labels["u"], saved["u"], rtol=1e-6, atol=1e-9)
    for key in ("uncertain_step", "in_uncertain_part", "span", "truncated_return"):
        np.testing.assert_array_equal(labels[key], saved[key], err_msg=key)


def test_a_policy_that_ignores_its_condition_reads_zero(unrest_run: Path, toy_data: Path):  # noqa: F811
    dataset = load_dataset(toy_data)
    policy = load_decision_model(unrest_run / "policy", "policy", torch.device("cpu"))
    labels = load_npz(unrest_run / "uncertainty" / "labels.npz")
    packed = pack(dataset, dataset.norm_stats())
    args = (packed, labels["truncated_return"], labels["span"].astype(np.int64),
            packed.returns(1.0), 300, 0)  # fmt: skip
    reading = condition_sensitivity(policy, *args)
    assert reading["span_return"] > 1e-4
    with torch.no_grad():
        for p in policy.embed_return.parameters():
            p.zero_()  # the return embedding now carries nothing
    assert condition_sensitivity(policy, *args)["span_return"] == pytest.approx(0.0, abs=1e-6)


def test_leave_episode_out_flags_match_a_loop() -> None:
    rng = np.random.default_rng(0)
    states = rng.normal(size=(300, 3)).astype(np.float32)
    episode = np.repeat(np.arange(30), rng.multinomial(300 - 30, np.ones(30) / 30) + 1)
    u = (rng.random(300) < 0.2) * 5.0
    predictor = KNNPredictor(states, u, eps=1.0, neighbours=4, backend="exact")
    flags = leave_episode_out_flags(predictor, states, np.arange(300), episode)
    for i in range(300):
        d = ((states - states[i]) ** 2).sum(axis=1)
        d[episode == episode[i]] = np.inf
        assert flags[i] == (u[np.argsort(d)[:4]].mean() > 1.0), i
    # A subset of its states, named by their rows: each still leaves out only its episode.
    rows = np.arange(5, 300, 11)
    np.testing.assert_array_equal(
        leave_episode_out_flags(predictor, states[rows], rows, episode), flags[rows]
    )


def test_a_state_is_not_its_own_episodes_neighbour() -> None:
    """Episode 0's states lie close together, far from every other; all of them are labelled
    uncertain, no other state is. Leaving out only the state itself, its own episode's other
    steps would vote it uncertain; left out whole, its neighbours are other episodes' states.
    The search widens until it finds them (more rounds than the first k + 4k neighbours)."""
    rng = np.random.default_rng(2)
    own = (100.0 + 0.01 * rng.normal(size=(60, 2))).astype(np.float32)
    others = rng.normal(size=(200, 2)).astype(np.float32)
    states = np.concatenate([own, others])
    episode = np.concatenate([np.zeros(60, np.int64), 1 + np.arange(200) // 10])
    u = np.concatenate([np.ones(60), np.zeros(200)])
    predictor = KNNPredictor(states, u, eps=0.5, neighbours=5, backend="kdtree")
    assert predictor.uncertain(own).all()  # in-sample: its own steps are its neighbours
    flags = leave_episode_out_flags(predictor, states, np.arange(260), episode)
    assert not flags[:60].any()
    # Fewer than k states outside the episode: what the other episodes hold is all it reads.
    lone = KNNPredictor(states[:64], u[:64], eps=0.5, neighbours=5, backend="exact")
    np.testing.assert_array_equal(
        leave_episode_out_flags(lone, states[:64], np.arange(64), episode[:64]),
        np.r_[np.zeros(60, bool), np.ones(4, bool)],
    )

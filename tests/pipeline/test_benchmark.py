"""The experiment runner: suites and scales, stage reuse, and the smoke suite."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from unrest.config import ConfigError, resolve_fit_config
from unrest.config.collect import CollectConfig
from unrest.config.options import check_seeds
from unrest.evaluation.evaluate import ExpertPolicy, load_policy
from unrest.methods import returns as returns_stage
from unrest.pipeline.benchmark import (
    SUITE_FORMAT,
    Scale,
    check_evaluation_seeds,
    describe_suite,
    entry_config,
    episodes_of,
    evaluation_files,
    record_suite,
    reuse_stages,
    run_benchmark,
    scaled,
)
from unrest.pipeline.collect import expert_dataset
from unrest.pipeline.fit import fit
from unrest.pipeline.suites import ENTRIES, SUITES, TOWN_SETTINGS, Entry
from unrest.pipeline.tables import EXPERT
from unrest.provenance import lock_sha256


def test_a_scale_replaces_the_suites_sizes_and_every_models_steps() -> None:
    paper = SUITES["paper"]
    suite = scaled(paper, Scale("tiny", 300, 50, 4, ("predictor.network_steps=7",)))
    assert (suite.preset, suite.collect_episodes, suite.eval_episodes) == ("tiny", 50, 4)
    assert suite.scenarios == paper.scenarios and suite.entries == paper.entries
    config = entry_config(suite, next(e for e in ENTRIES if e.name == "UNREST"), 1)
    steps = {m: getattr(config, m).train.steps for m in ("returns", "policy", "truncated")}
    assert steps == {"returns": 300, "policy": 300, "truncated": 300}
    assert config.marwil.train.steps == 300 and config.predictor.network_steps == 7
    assert config.policy.gpt.n_embd == 32  # the tiny preset
    assert scaled(paper, Scale()) == paper
    assert (paper.eval_episodes, paper.side_eval_episodes) == (30, 10)  # Table 1, the rest
    side = scaled(paper, Scale(side_eval_episodes=3))
    assert (side.eval_episodes, side.side_eval_episodes) == (30, 3)


def test_table_1_entries_get_more_episodes_and_share_the_first_with_the_rest(
    tmp_path: Path,
) -> None:
    suite = SUITES["paper"]
    by_table = {e.table: e for e in suite.entries}
    counts = {t: episodes_of(suite, e) for t, e in by_table.items()}
    assert counts == {"main": 30, "ablation": 10, "variants": 10, "sensitivity": 10}
    assert episodes_of(suite, None) == 30  # the expert, last row of Table 1

    def files(name: str, table: str) -> list[Any]:
        return evaluation_files(
            suite, name, ExpertPolicy(), 2, tmp_path, {}, episodes_of(suite, by_table[table])
        )

    main, ablation = files("UNREST", "main"), files("w/o ensemble", "ablation")
    assert [f.episodes for f in main] == [15] * 4 and [f.episodes for f in ablation] == [5] * 4
    # The same settings but the policy: episode i of each is the same route, seed and traffic.
    for a, b in zip(main, ablation, strict=True):
        assert (a.setting.env_id, a.setting.env_kwargs, a.setting.seed) == (
            b.setting.env_id, b.setting.env_kwargs, b.setting.seed)  # fmt: skip


def test_no_two_seeds_or_weathers_share_an_evaluation_route(tmp_path: Path) -> None:
    suite = SUITES["paper-cpu"]
    by_town: dict[str, list[int]] = {}  # another town's seeds are other routes
    for seed in (2022, 2023, 2024):
        for f in evaluation_files(suite, "UNREST", ExpertPolicy(), seed, tmp_path, {}, 30):
            check_seeds(f.setting.seed, f.episodes)
            first = f.setting.seed
            by_town.setdefault(dict(f.setting.env_kwargs)["town"], []).extend(
                range(first, first + f.episodes)
            )
    for seeds in by_town.values():
        assert len(set(seeds)) == len(seeds) == 3 * 30
        # none is a collection seed (from 0), nor the calibration's or the curves' (< 8e6)
        assert min(seeds) >= 10_000_000


def test_seeds_or_episodes_that_would_share_routes_are_refused(tmp_path: Path) -> None:
    for seeds, scale in (([-1], Scale()), ([100_000], Scale()), ([1], Scale(eval_episodes=2002))):
        with pytest.raises(ConfigError, match=r"seeds|eval-episodes"):
            run_benchmark("smoke", seeds, tmp_path / "out", scale=scale)
    assert not (tmp_path / "out").exists()


def test_a_scenario_with_more_weathers_than_a_seed_has_room_for_is_refused() -> None:
    smoke = SUITES["smoke"]
    wide = replace(smoke.scenarios[0], weathers=smoke.scenarios[0].weathers * 6)
    assert len(wide.weathers) > 10
    with pytest.raises(ConfigError, match=f"scenario {wide.name}: at most 10 weathers"):
        check_evaluation_seeds(replace(smoke, scenarios=(wide,)), [1])


def test_a_results_directory_refuses_another_scale_and_keeps_its_seeds(tmp_path: Path) -> None:
    smoke = SUITES["smoke"]
    record_suite(tmp_path, smoke, [1])
    record_suite(tmp_path, smoke, [2, 1])  # a resume with another seed: merged
    recorded = json.loads((tmp_path / "suite.json").read_text())
    assert recorded["seeds"] == [1, 2] and recorded["collect_episodes"] == 24
    assert recorded["format"] == SUITE_FORMAT and recorded["machine"]["cpu_count"]
    assert recorded["provenance"]["lock_sha256"] == lock_sha256()
    assert recorded["provenance"]["packages"]["torch"] == torch.__version__
    before = (tmp_path / "suite.json").read_bytes()
    with pytest.raises(ConfigError, match="collect_episodes"):
        record_suite(tmp_path, scaled(smoke, Scale(collect_episodes=99)), [1])
    assert (tmp_path / "suite.json").read_bytes() == before


def test_a_bad_setting_fails_before_anything_is_written(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no_such"):
        run_benchmark("smoke", [1], tmp_path / "out", scale=Scale(settings=("no_such.key=1",)))
    with pytest.raises(ConfigError, match="unknown suite"):
        run_benchmark("nope", [1], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def toy_suite_and_data() -> tuple[Any, Any]:
    """The smoke suite at 10 steps a model, with 6 toy-junction episodes to fit on."""
    suite = replace(SUITES["smoke"], settings=(
        "returns.train.steps=10", "policy.train.steps=10", "truncated.train.steps=10",
        "segmentation.eps_quantile=0.9", "segmentation.horizon=10",
        "segmentation.min_uncertain=3",
    ))  # fmt: skip
    return suite, expert_dataset("unrest/ToyDriving-v0", 6, seed=0, progress=False)


def test_an_ablation_reuses_the_base_runs_return_ensembles(tmp_path: Path) -> None:
    suite, dataset = toy_suite_and_data()
    base_entry = next(e for e in ENTRIES if e.name == "UNREST")
    variant = Entry(
        "no global", "unrest", "ablation", ("policy.use_global_return=false",), base="UNREST"
    )
    base_config = entry_config(suite, base_entry, 1)
    fit(base_config, dataset, tmp_path / "base", progress=False)
    config = entry_config(suite, variant, 1)
    reuse_stages(tmp_path / "base", tmp_path / "variant", base_config, config)
    copied = sorted(p.name for p in (tmp_path / "variant").iterdir())
    assert copied == ["predictor", "returns", "truncated", "uncertainty"]  # not the policy
    summaries = fit(config, dataset, tmp_path / "variant", progress=False)
    assert (
        summaries["returns"]
        == fit(base_config, dataset, tmp_path / "base", progress=False)["returns"]
    )


def test_a_segmentation_variant_reads_the_base_runs_labels(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    suite, dataset = toy_suite_and_data()
    base_config = entry_config(suite, next(e for e in ENTRIES if e.name == "UNREST"), 1)
    fit(base_config, dataset, tmp_path / "base", progress=False)
    variant = Entry("q", "unrest", "sensitivity", ("segmentation.eps_quantile=0.5",), base="UNREST")
    config = entry_config(suite, variant, 1)
    reuse_stages(tmp_path / "base", tmp_path / "variant", base_config, config)

    def no_labelling(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("the dataset was labelled again")

    monkeypatch.setattr(returns_stage, "label_uncertainty", no_labelling)
    summaries = fit(config, dataset, tmp_path / "variant", progress=False)
    assert summaries["uncertainty"]["labels_reused"] is True
    base, labels = (np.load(tmp_path / r / "uncertainty/labels.npz") for r in ("base", "variant"))
    np.testing.assert_array_equal(base["u"], labels["u"])
    assert summaries["uncertainty"]["eps"] < fit(base_config, dataset, tmp_path / "base")[
        "uncertainty"]["eps"]  # fmt: skip
    # Labels of other ensembles are not used: the key names the weights.
    reuse_stages(tmp_path / "base", tmp_path / "other", base_config, config)
    key = tmp_path / "other" / "uncertainty" / returns_stage.LABEL_KEY
    key.write_text(key.read_text().replace('"returns_sha256": "', '"returns_sha256": "0'))
    with pytest.raises(AssertionError, match="labelled again"):
        fit(config, dataset, tmp_path / "other", progress=False)


@pytest.mark.slow  # every entry fitted and evaluated: about 5 CPU-minutes, the default run's third
def test_smoke_suite_writes_every_table(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Every method, ablation, variant and sensitivity point fitted and evaluated, on the
    # training scenario, in one worker process (make test runs other test files beside it);
    # both scenarios' tables are the row tests' part.
    smoke = SUITES["smoke"]
    monkeypatch.setitem(SUITES, "smoke", replace(smoke, scenarios=smoke.scenarios[:1]))
    tables = run_benchmark("smoke", [2022], tmp_path, workers=1, progress=False)
    for entry in ENTRIES:
        assert entry.name in tables[entry.table]
    assert EXPERT in tables["main"]
    assert (tmp_path / "all_episodes.csv").is_file()
    with (tmp_path / "all_episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    entries = {e.name for e in ENTRIES} | {EXPERT}
    assert {r["entry"] for r in rows} == entries
    assert not [r for r in rows if r.get("failed") == "True"]


@pytest.mark.parametrize("suite_name", sorted(SUITES))
def test_every_town_suite_policy_acts_on_the_current_observation(suite_name: str) -> None:
    # The inertia fix (TOWN_SETTINGS) holds for every entry, at whatever preset a scale picks.
    suite = scaled(SUITES[suite_name], Scale(preset="tiny", steps=5))
    for entry in suite.entries:
        config = entry_config(suite, entry, 0)
        assert (config.policy.context, config.tt.context_transitions) == (1, 0), entry.name


@pytest.mark.parametrize("context", [1, 4])
def test_a_policy_of_context_1_ignores_what_came_before(tmp_path: Path, context: int) -> None:
    # Two rows reach the same observation after different histories: at context 1 (the town
    # suites') they act alike, so standing before cannot keep a policy standing; at 4 they differ.
    dataset = expert_dataset("unrest/ToyDriving-v0", 6, seed=0, progress=False)
    sets = [*TOWN_SETTINGS, f"policy.context={context}", "policy.train.steps=20"]
    fit(resolve_fit_config("tiny", assignments=sets, method="bc"), dataset, tmp_path / "bc")
    planner = load_policy(tmp_path / "bc", n_envs=2)
    planner.reset()
    states = dataset.episodes[0].states
    for t in range(3):  # row 0: the episode's first states; row 1: its last ones
        planner.act(np.stack([states[t], states[-1 - t]]), np.zeros(2))
    now = planner.act(np.stack([states[5], states[5]]), np.zeros(2))
    assert np.array_equal(now[0], now[1]) == (context == 1)


def test_the_cpu_suite_is_the_learning_curves_budget() -> None:
    # results/curves/README.md: tiny's models at equal budgets (the fair preset,
    # tests/pipeline/test_budgets.py), 2,000 steps a model (ACT's critic its preset's 3,000).
    suite = SUITES["paper-cpu"]
    assert suite.preset == "fair"
    assert (suite.eval_episodes, suite.side_eval_episodes, suite.collect_episodes) == (30, 10, 200)
    for entry in suite.entries:
        config = entry_config(suite, entry, 0)
        steps = (config.policy.train.steps, config.returns.train.steps, config.iql.train.steps)
        assert steps == (2000, 2000, 2000), entry.name
        assert (config.act.train.steps, config.policy.gpt.n_embd) == (3000, 64), entry.name
        assert config.returns.gpt.n_embd == 32, entry.name  # tiny's, as every depth
        # the planners' and CQL's CPU cuts (the suite's comment)
        tt = (config.tt.horizon, config.tt.beam, config.tt.expand, config.tt.context)
        assert tt == (1, 4, 1, 2), entry.name
        assert (config.splt.horizon, config.cql.n_action_samples) == (1, 4), entry.name


def test_the_cpu_suite_collects_dart_data_and_records_it() -> None:
    """paper-cpu's data executes noisy commands and records the autopilot's (results/dart);
    the other suites keep the plain recording, and suite.json says which."""
    cpu = SUITES["paper-cpu"]
    assert CollectConfig.of(**dict(cpu.collect)).dart_noise == 0.1
    assert describe_suite(cpu)["collect"] == {"dart_noise": 0.1}
    assert "collect" not in describe_suite(SUITES["smoke"])
    assert CollectConfig.of(**dict(SUITES["smoke"].collect)) == CollectConfig()


def test_entries_select_rows_of_a_suite_in_its_order_and_refuse_unknown_names() -> None:
    cpu = SUITES["paper-cpu"]
    picked = scaled(cpu, Scale(entries=("DT", "BC")))
    assert [e.name for e in picked.entries] == ["BC", "DT"]
    assert describe_suite(picked)["entries"] == ["BC", "DT"]  # a resume with others is refused
    with pytest.raises(ConfigError, match="--entries 'Bc': no such entry in suite paper-cpu"):
        scaled(cpu, Scale(entries=("Bc",)))


@pytest.fixture
def one_episode_smoke(monkeypatch: pytest.MonkeyPatch) -> None:
    """The smoke suite on its training scenario, one episode an entry."""
    smoke = SUITES["smoke"]
    small = replace(smoke, scenarios=smoke.scenarios[:1], eval_episodes=1, side_eval_episodes=1)
    monkeypatch.setitem(SUITES, "smoke", small)


@pytest.mark.slow  # UNREST's every stage, fitted and evaluated: about 25 CPU-seconds
def test_a_selected_variant_whose_base_is_left_out_is_fitted_on_its_own(
    tmp_path: Path, one_episode_smoke: None
) -> None:
    # "w/o guided planning" reuses UNREST's run when both run; alone, it gets a run of its own.
    scale = Scale(collect_episodes=4, steps=5, entries=("w/o guided planning",))
    tables = run_benchmark("smoke", [3], tmp_path, workers=1, progress=False, scale=scale)
    assert "w/o guided planning" in tables["ablation"]
    assert "| BC |" not in tables["main"] and EXPERT in tables["main"]
    assert (tmp_path / "runs" / "w_o_guided_planning" / "seed_3" / "policy" / "done.json").is_file()
    assert not (tmp_path / "runs" / "unrest").exists()
    with (tmp_path / "all_episodes.csv").open() as f:
        assert {r["entry"] for r in csv.DictReader(f)} == {"w/o guided planning", EXPERT}


def test_a_finished_suite_resumes_from_its_own_summaries(
    tmp_path: Path, one_episode_smoke: None
) -> None:
    # To add a seed, say: its summaries, whose train_seed label is also a row field, are read
    # back as its own, in the form earlier code wrote them too (train_seed's mean and std).
    scale = Scale(collect_episodes=4, steps=5, entries=("BC",))
    tables = run_benchmark("smoke", [3], tmp_path, workers=1, progress=False, scale=scale)
    for summary in (tmp_path / "eval").rglob("*.summary.json"):
        doc = json.loads(summary.read_text())
        assert doc["train_seed"] == 3
        summary.write_text(json.dumps({**doc, "train_seed": {"mean": 3.0, "std": 0.0}}))
    assert run_benchmark("smoke", [3], tmp_path, workers=1, progress=False, scale=scale) == tables

"""``unrest benchmark``: every method, ablation and variant on the town task, over seeds.

For each seed: collect (once) the expert dataset on the training towns and weathers, fit every
entry of the suite (the paper's Table 1 methods, Tables 2-3 ablations, Tables 8-9 variants),
evaluate each on the training-town scenario and on the new-town scenario with the same routes
and seeds, and write

* the tables of ``unrest.pipeline.tables``: ``table_main.md`` (paper Table 1 layout, the
  autopilot expert last), ``table_ablation.md``, ``table_variants.md``,
  ``table_sensitivity.md``: the mean and its 95% stratified bootstrap CI over seeds x
  episodes; ``table_paired.md`` and ``table_paired_side.md``: UNREST minus each other entry
  on the same seeds and episodes; ``table_endings.md``: how the episodes ended;
* ``eval/ENTRY/SCENARIO/WEATHER_seed_S.jsonl`` per-episode results, and ``all_episodes.csv``.

Everything resumes: finished fits and episodes are skipped when the command is re-run.
Entries whose settings only change the planner reuse the fitted run of their base entry, and
entries that only change the decision model start from copies of their base run's finished
earlier stages, so that an ablation does not refit the return ensembles.
"""

from __future__ import annotations

import json
import os
import platform
import re
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from unrest.config import TRAINED_MODELS, ConfigError, FitConfig, resolve_fit_config
from unrest.config.collect import CollectConfig
from unrest.config.rules import COLLECTION_RULES, EVALUATION_RULES
from unrest.data.io import load_dataset, save_dataset
from unrest.envs import with_rules
from unrest.evaluation.evaluate import (
    ExpertPolicy,
    ResultsFile,
    evaluate_files,
    finished_episodes,
    run_policy,
)
from unrest.evaluation.jobs import PolicyRecipe, Setting, freeze
from unrest.files import atomic_write_json
from unrest.methods import method_entry
from unrest.methods.returns import LABEL_KEY
from unrest.pipeline.collect import expert_dataset
from unrest.pipeline.fit import fit
from unrest.pipeline.suites import BASE_SWEEP, SUITES, Entry, Scenario, Suite
from unrest.pipeline.tables import EXPERT, write_tables
from unrest.provenance import format_problem, provenance
from unrest.runs import is_finished
from unrest.threads import available_cores

TOWN_ENV = "unrest/Town-v0"
# Evaluation env seeds: the file of training seed S and weather w runs episode i on env seed
# EVAL_SEEDS + 10,000 S + 1,000 w + i, so no two seeds or weathers share a route or traffic
# draw (the bootstrap treats them as independent draws), and none is a dataset's (collection
# seeds run from 0), the town calibration's (1,000,000+) or the learning curves' (5,000,000+
# and the dev seeds 7,000,000+). Every entry of a seed drives the same episodes (pairing).
EVAL_SEEDS = 10_000_000
SEEDS_PER_WEATHER = 1_000
WEATHERS_PER_SEED = 10
MAX_TRAIN_SEED = 100_000


def evaluation_seed(train_seed: int, weather: int) -> int:
    """The env seed of episode 0 of training seed ``train_seed``'s file for the scenario's
    weather number ``weather``."""
    return EVAL_SEEDS + SEEDS_PER_WEATHER * (WEATHERS_PER_SEED * train_seed + weather)


@dataclass(frozen=True)
class Scale:
    """Overrides of a suite's size, so that one suite runs at the scale a machine allows
    (``unrest benchmark --preset --steps --collect-episodes --eval-episodes --set
    --side-eval-episodes --entries``)."""

    preset: str | None = None  # None keeps the suite's
    steps: int | None = None  # optimiser steps of every trained model
    collect_episodes: int | None = None
    eval_episodes: int | None = None  # per scenario and seed, Table 1
    settings: tuple[str, ...] = ()  # --set assignments applied to every entry, last
    side_eval_episodes: int | None = None  # per scenario and seed, the other tables
    entries: tuple[str, ...] = ()  # the entries to run, by name (empty: all); the expert always


def scaled(suite: Suite, scale: Scale) -> Suite:
    settings = [*suite.settings, *scale.settings]
    if scale.steps is not None:
        settings += [f"{m}.train.steps={scale.steps}" for m in TRAINED_MODELS]
    entries = suite.entries
    if scale.entries:
        names = [e.name for e in suite.entries]
        unknown = [n for n in scale.entries if n not in names]
        if unknown:
            raise ConfigError(
                f"--entries {unknown[0]!r}: no such entry in suite {suite.name}; its entries: "
                + ", ".join(names)
            )
        entries = tuple(e for e in suite.entries if e.name in scale.entries)
    return replace(
        suite,
        entries=entries,
        preset=scale.preset or suite.preset,
        collect_episodes=scale.collect_episodes or suite.collect_episodes,
        eval_episodes=scale.eval_episodes or suite.eval_episodes,
        side_eval_episodes=scale.side_eval_episodes or suite.side_eval_episodes,
        settings=tuple(settings),
    )


def describe_suite(suite: Suite) -> dict[str, Any]:
    """What a results directory was made with: every size, setting and scenario."""
    return {
        "suite": suite.name,
        "preset": suite.preset,
        "collect_episodes": suite.collect_episodes,
        "eval_episodes": suite.eval_episodes,
        "side_eval_episodes": suite.side_eval_episodes,
        "settings": list(suite.settings),
        "env_kwargs": {k: list(v) if isinstance(v, tuple) else v for k, v in suite.env_kwargs},
        # The town's data ends at an infraction; its evaluation goes on (unrest.config.rules).
        "rules": {"collect": COLLECTION_RULES, "evaluate": EVALUATION_RULES},
        **({"collect": dict(suite.collect)} if suite.collect else {}),
        "scenarios": [
            {"name": s.name, "town": s.town, "weathers": list(s.weathers)} for s in suite.scenarios
        ],
        "entries": [e.name for e in suite.entries],
    }


SUITE_FORMAT = 2
"""The version of a benchmark's results folder, recorded in ``suite.json`` (1: the folders from
before formats were versioned)."""


def record_suite(out: Path, suite: Suite, seeds: Sequence[int]) -> None:
    """Write ``out/suite.json``; refuse a directory that another suite or scale made, so that
    a resumed run never mixes results of two configurations."""
    described = describe_suite(suite)
    path = out / "suite.json"
    if path.is_file():
        previous = json.loads(path.read_text())
        remedy = "give another --out to run this suite afresh"
        problem = format_problem(path, previous.get("format"), SUITE_FORMAT, "suite", remedy)
        if problem:
            raise ConfigError(problem)
        changed = [k for k, v in described.items() if previous.get(k) != v]
        if changed:
            raise ConfigError(
                f"{out} holds results of another configuration ({', '.join(changed)} differ "
                f"from {path}); give another --out, or the same suite and scale to resume"
            )
        known = list(previous.get("seeds", []))
        seeds = [*known, *(s for s in seeds if s not in known)]
    record = {
        "format": SUITE_FORMAT,
        **described,
        "seeds": list(seeds),
        "provenance": provenance(),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        },
    }
    atomic_write_json(path, record)


def entry_config(suite: Suite, entry: Entry, seed: int) -> FitConfig:
    config = resolve_fit_config(suite.preset, assignments=[*suite.settings, *entry.settings])
    return replace(config, method=entry.method, seed=seed)


def reuse_stages(base_run: Path, run: Path, base: FitConfig, config: FitConfig) -> None:
    """Copy the base run's finished stages whose configuration this run shares, and the base's
    u_t labels where only the segmentation differs (the uncertainty stage uses them only
    beside the ensembles they came from: ``unrest.methods.returns.LABEL_KEY``)."""
    for step in method_entry(config.method).stages:
        stage, src = step.name, base_run / step.name
        if (run / stage).exists() or not is_finished(base_run, stage):
            continue
        # A stage's configuration covers the stages it depends on, so equality is enough.
        if step.config(base) == step.config(config):
            shutil.copytree(src, run / stage)
        elif stage == "uncertainty" and (src / LABEL_KEY).is_file():
            (run / stage).mkdir(parents=True)
            for name in ("labels.npz", LABEL_KEY):
                shutil.copy2(src / name, run / stage / name)


def run_benchmark(
    suite_name: str,
    seeds: Sequence[int],
    out: Path,
    *,
    workers: int = 0,
    progress: bool = True,
    ray_address: str | None = None,
    scale: Scale = Scale(),
    retry_failed: bool = False,
) -> dict[str, str]:
    if suite_name not in SUITES:
        raise ConfigError(f"unknown suite {suite_name!r}; suites: {', '.join(SUITES)}")
    suite = scaled(SUITES[suite_name], scale)
    for entry in suite.entries:  # a bad --set fails here, before any work
        entry_config(suite, entry, seeds[0] if seeds else 0)
    check_evaluation_seeds(suite, seeds)
    workers = workers or available_cores()
    out.mkdir(parents=True, exist_ok=True)
    record_suite(out, suite, seeds)
    env_kwargs = dict(suite.env_kwargs)
    data_path = out / "data" / "town.npz"
    if not data_path.exists():
        dataset = expert_dataset(
            TOWN_ENV,
            suite.collect_episodes,
            seed=0,
            workers=workers,
            progress=progress,
            env_kwargs={**env_kwargs, "town": "train", "weather": "train"},
            rules=COLLECTION_RULES,
            settings=CollectConfig.of(**dict(suite.collect)),
        )
        save_dataset(dataset, data_path)
    dataset = load_dataset(data_path)
    entries = {e.name: e for e in suite.entries}
    recipes: list[tuple[str, int, PolicyRecipe]] = []
    for seed in seeds:
        for entry in suite.entries:
            run = fitted_run(suite, entries, entry, seed, out, dataset, progress)
            recipes.append((entry.name, seed, run_policy(run, **dict(entry.planner))))
        recipes.append((EXPERT, seed, ExpertPolicy()))
    # One pool of workers runs every episode of every entry (town envs: one per process).
    files = [
        f
        for name, seed, recipe in recipes
        for f in evaluation_files(
            suite, name, recipe, seed, out, env_kwargs, episodes_of(suite, entries.get(name))
        )
    ]
    evaluate_files(
        files,
        workers=workers,
        n_envs=1,
        progress=progress,
        ray_address=ray_address,
        retry_failed=retry_failed,
    )
    rows: list[dict[str, Any]] = []
    for f in files:  # the last row of an episode counts (a retried one supersedes its failure)
        rows += [r for i, r in sorted(finished_episodes(f.out).items()) if i < f.episodes]
    return write_tables(suite, rows, out, BASE_SWEEP)


def fitted_run(
    suite: Suite,
    entries: dict[str, Entry],
    entry: Entry,
    seed: int,
    out: Path,
    dataset: Any,
    progress: bool,
) -> Path:
    config = entry_config(suite, entry, seed)
    if entry.base is not None and entry.base in entries:  # else: fitted on its own
        base = entries[entry.base]
        base_config = entry_config(suite, base, seed)
        base_run = out / "runs" / slug(base.name) / f"seed_{seed}"
        if config == base_config:
            return base_run  # a planner-only variant: the base run serves as it is
        run = out / "runs" / slug(entry.name) / f"seed_{seed}"
        reuse_stages(base_run, run, base_config, config)
    else:
        run = out / "runs" / slug(entry.name) / f"seed_{seed}"
    fit(config, dataset, run, progress=progress)
    return run


def episodes_of(suite: Suite, entry: Entry | None) -> int:
    """Evaluation episodes per scenario and seed of an entry (None: the expert, in Table 1)."""
    main = entry is None or entry.table == "main"
    return suite.eval_episodes if main else suite.side_eval_episodes


def per_weather(episodes: int, scenario: Scenario) -> int:
    """Episodes of each weather's file when a scenario gets ``episodes`` (at least one)."""
    return max(1, episodes // len(scenario.weathers))


def check_evaluation_seeds(suite: Suite, seeds: Sequence[int]) -> None:
    """Refuse training seeds or episode counts whose evaluation seeds would overlap."""
    bad = [s for s in seeds if not 0 <= s < MAX_TRAIN_SEED]
    if bad:
        raise ConfigError(f"--seeds {bad[0]}: training seeds must lie in [0, {MAX_TRAIN_SEED:,})")
    for scenario in suite.scenarios:
        if len(scenario.weathers) > WEATHERS_PER_SEED:
            raise ConfigError(
                f"scenario {scenario.name}: at most {WEATHERS_PER_SEED} weathers, so that no two "
                f"training seeds share an evaluation route"
            )
        if per_weather(suite.eval_episodes, scenario) > SEEDS_PER_WEATHER:
            raise ConfigError(
                f"--eval-episodes {suite.eval_episodes}: at most {SEEDS_PER_WEATHER:,} episodes "
                f"per weather, so that no two training seeds share an evaluation route"
            )


def evaluation_files(
    suite: Suite,
    name: str,
    recipe: PolicyRecipe,
    seed: int,
    out: Path,
    env_kwargs: dict[str, Any],
    episodes: int,
    env_seed: Callable[[int, int], int] = evaluation_seed,
    rules: str = EVALUATION_RULES,
) -> list[ResultsFile]:
    """Per scenario and weather of the suite, the results file of one entry and seed:
    ``episodes`` per scenario, split evenly over its weathers, episode 0 of weather number w
    on env seed ``env_seed(seed, w)``, judged by ``rules``. Every entry drives the same
    routes, seeds and traffic (episode i of a file is seeded alike for every entry), so an
    entry with fewer episodes shares the first ones of one with more."""
    files = []
    for scenario in suite.scenarios:
        for w, weather in enumerate(scenario.weathers):
            path = out / "eval" / slug(name) / scenario.name / f"{weather}_seed_{seed}.jsonl"
            kwargs = with_rules(
                TOWN_ENV, {**env_kwargs, "town": scenario.town, "weather": weather}, rules
            )
            label = {
                "entry": name,
                "scenario": scenario.name,
                "weather": weather,
                "train_seed": seed,
            }
            files.append(
                ResultsFile(
                    Setting(TOWN_ENV, freeze(kwargs), recipe, env_seed(seed, w)),
                    per_weather(episodes, scenario),
                    path,
                    freeze(label),
                )
            )
    return files


def slug(name: str) -> str:
    """A file name for an entry: each run of other characters one "_", dots kept
    (``eps = q0.9`` -> ``eps_q0.9``, not ``eps___q0_9``)."""
    return re.sub(r"[^a-z0-9.]+", "_", name.lower()).strip("_.")

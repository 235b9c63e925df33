"""Performance profiles from a benchmark's per-episode rows, and their place in the report."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from unrest.evaluation.figures.profiles import (
    plot_performance_profiles,
    profile_groups,
    read_episode_rows,
)
from unrest.evaluation.report import build_report

TABLES = {"weak": "main", "strong": "main", "UNREST": "main", "w/o ensemble": "ablation"}


def write_rows(path: Path, entries: tuple[str, ...] = ("weak", "strong")) -> None:
    """Entry k scores 30 k above the first on every (seed, episode)."""
    rng = np.random.default_rng(0)
    with path.open("w", newline="") as f:
        fields = ["entry", "table", "scenario", "train_seed", "episode", "driving_score"]
        writer = csv.DictWriter(f, fields)
        writer.writeheader()
        for seed in range(2):
            for episode in range(15):
                base = rng.uniform(0, 40)
                for k, entry in enumerate(entries):
                    writer.writerow({"entry": entry, "table": TABLES[entry], "scenario": "town",
                                     "train_seed": seed, "episode": episode,
                                     "driving_score": base + 30.0 * k})  # fmt: skip


def test_a_method_that_scores_higher_on_every_episode_dominates(tmp_path: Path) -> None:
    write_rows(tmp_path / "all_episodes.csv")
    rows = read_episode_rows(tmp_path / "all_episodes.csv")
    assert rows[0]["train_seed"] == 0 and isinstance(rows[0]["driving_score"], float)
    numbers = plot_performance_profiles(rows, ["weak", "strong"], tmp_path / "p.png")
    weak, strong = (np.array(numbers["town"][m]) for m in ("weak", "strong"))
    assert np.all(strong >= weak) and strong.sum() > weak.sum()
    assert weak[0] == 1.0 and weak[-1] == 0.0  # every run is above 0 and none above 100


def test_the_report_draws_a_profile_figure_per_table(tmp_path: Path) -> None:
    write_rows(tmp_path / "all_episodes.csv", ("weak", "UNREST", "w/o ensemble"))
    rows = read_episode_rows(tmp_path / "all_episodes.csv")
    # The side tables' figures show UNREST first, as their tables do.
    assert profile_groups(rows) == {
        "main": ["weak", "UNREST"],
        "ablation": ["UNREST", "w/o ensemble"],
    }
    written = build_report(tmp_path, rollouts=False)
    figures = tmp_path / "figures"
    assert {
        figures / "performance_profiles.png",
        figures / "performance_profiles_ablation.png",
    } <= set(written)


def test_rows_without_tables_make_one_figure_of_every_entry() -> None:
    rows = [{"entry": e, "scenario": "town", "driving_score": 1.0} for e in ("a", "UNREST", "b")]
    assert profile_groups(rows) == {"main": ["a", "UNREST", "b"]}

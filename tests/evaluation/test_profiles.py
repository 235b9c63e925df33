"""Performance profiles from a benchmark's per-episode rows, and their place in the report."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from unrest.evaluation.figures.profiles import plot_performance_profiles, read_episode_rows
from unrest.evaluation.report import build_report


def write_rows(path: Path) -> None:
    rng = np.random.default_rng(0)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, ["entry", "scenario", "train_seed", "episode", "driving_score"])
        writer.writeheader()
        for seed in range(2):
            for episode in range(15):
                base = rng.uniform(0, 60)
                for entry, score in (("weak", base), ("strong", base + 30.0)):
                    writer.writerow({"entry": entry, "scenario": "town", "train_seed": seed,
                                     "episode": episode, "driving_score": score})  # fmt: skip


def test_a_method_that_scores_higher_on_every_episode_dominates(tmp_path: Path) -> None:
    write_rows(tmp_path / "all_episodes.csv")
    rows = read_episode_rows(tmp_path / "all_episodes.csv")
    assert rows[0]["train_seed"] == 0 and isinstance(rows[0]["driving_score"], float)
    numbers = plot_performance_profiles(rows, ["weak", "strong"], tmp_path / "p.png")
    weak, strong = (np.array(numbers["town"][m]) for m in ("weak", "strong"))
    assert np.all(strong >= weak) and strong.sum() > weak.sum()
    assert weak[0] == 1.0 and weak[-1] == 0.0  # every run is above 0 and none above 100


def test_the_report_draws_profiles_for_a_benchmark_directory(tmp_path: Path) -> None:
    write_rows(tmp_path / "all_episodes.csv")
    written = build_report(tmp_path, rollouts=False)
    assert tmp_path / "figures" / "performance_profiles.png" in written

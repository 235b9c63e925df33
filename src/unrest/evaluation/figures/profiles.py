"""Performance profiles (Agarwal et al. 2021, https://arxiv.org/abs/2108.13264): for every
threshold tau, the share of (seed, episode) runs of a method whose driving score exceeds tau,
with a 95% stratified bootstrap band (rliable), one panel per scenario. A profile that lies
above another everywhere dominates it; crossings say where one method's episodes fail."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

from unrest.evaluation.figures.style import DPI, save
from unrest.evaluation.statistics import LEVEL, REPS, episode_scores, score_matrix, seeded_numpy


def read_episode_rows(path: Path) -> list[dict[str, Any]]:
    """``all_episodes.csv`` of ``unrest benchmark``, numbers parsed."""
    rows = []
    with Path(path).open(newline="") as f:
        for raw in csv.DictReader(f):
            row: dict[str, Any] = {}
            for key, value in raw.items():
                if value in ("True", "False"):
                    row[key] = value == "True"
                else:
                    try:
                        row[key] = float(value) if "." in value or "e" in value else int(value)
                    except (TypeError, ValueError):
                        row[key] = value
            rows.append(row)
    return rows


def plot_performance_profiles(
    rows: list[dict[str, Any]],
    entries: Sequence[str],
    path: Path,
    key: str = "driving_score",
    taus: np.ndarray | None = None,
) -> dict[str, Any]:
    """Draw the profiles of ``entries`` for every scenario in ``rows``; returns the curves."""
    from rliable import library as rly
    from rliable import plot_utils

    scenarios = sorted({str(r["scenario"]) for r in rows if "scenario" in r})
    taus = np.linspace(0.0, 100.0, 41) if taus is None else taus
    fig, axes = plt.subplots(
        1, max(len(scenarios), 1), figsize=(5.5 * max(len(scenarios), 1), 4), squeeze=False,
        dpi=DPI, layout="constrained",
    )  # fmt: skip
    numbers: dict[str, Any] = {"taus": taus.tolist()}
    for ax, scenario in zip(axes[0], scenarios, strict=False):
        scores = {}
        for name in entries:
            matrix = score_matrix(episode_scores(rows, key, entry=name, scenario=scenario))
            if matrix.size:
                scores[name] = matrix.reshape(-1, 1)  # every (episode, seed) run of one task
        if not scores:
            continue
        with seeded_numpy(0):
            profiles, cis = rly.create_performance_profile(
                scores, taus, reps=REPS, confidence_interval_size=LEVEL
            )
        plot_utils.plot_performance_profiles(
            profiles, taus, performance_profile_cis=cis, ax=ax, xlabel=f"{key} threshold tau",
            ylabel="share of runs with score > tau",
        )  # fmt: skip
        ax.set_title(scenario)
        # One handle per method: rliable draws a line (with its label) and a band per method.
        lines = [line for line in ax.get_lines() if line.get_label() in scores]
        ax.legend(lines, [line.get_label() for line in lines], fontsize=8)
        numbers[scenario] = {name: np.asarray(p).tolist() for name, p in profiles.items()}
    save(fig, path)
    return numbers

"""Performance profiles (Agarwal et al. 2021, https://arxiv.org/abs/2108.13264): for every
threshold tau, the share of (seed, episode) runs of a method whose driving score exceeds tau,
with a 95% stratified bootstrap band (rliable), one panel per scenario. A profile that lies
above another everywhere dominates it; crossings say where one method's episodes fail.

A benchmark's rows name the table each entry belongs to (``table``): ``profile_groups`` cuts
them into one figure per table, so that no panel holds twenty curves."""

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


def profile_groups(rows: list[dict[str, Any]], reference: str = "UNREST") -> dict[str, list[str]]:
    """Table name -> the entries of its figure, in the rows' order: Table 1's ("main", the
    autopilot included), and each other table's with ``reference`` first, as the tables show
    them. Rows without a ``table`` column make one group, "main", of every entry."""
    groups: dict[str, list[str]] = {}
    for r in rows:
        if "entry" in r:
            members = groups.setdefault(str(r.get("table") or "main"), [])
            if str(r["entry"]) not in members:
                members.append(str(r["entry"]))
    has_reference = reference in groups.get("main", [])
    for table, members in groups.items():
        if table != "main" and has_reference:
            members.insert(0, reference)
    return groups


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
        1, max(len(scenarios), 1), figsize=(5.5 * max(len(scenarios), 1) + 2.5, 4), squeeze=False,
        dpi=DPI, layout="constrained",
    )  # fmt: skip
    numbers: dict[str, Any] = {"taus": taus.tolist()}
    # Distinct colours for up to 20 methods; past 10, every other one dashed as well.
    palette = plt.get_cmap("tab10" if len(entries) <= 10 else "tab20")
    colors = {name: palette(k % palette.N) for k, name in enumerate(entries)}
    styles = {
        name: "dashed" if len(entries) > 10 and k % 2 else "solid" for k, name in enumerate(entries)
    }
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
            profiles, taus, performance_profile_cis=cis, ax=ax, colors=colors,
            linestyles=styles, xlabel=f"{key} threshold tau",
            ylabel="share of runs with score > tau", labelsize="medium", ticklabelsize="small",
        )  # fmt: skip
        ax.set_title(scenario)
        numbers[scenario] = {name: np.asarray(p).tolist() for name, p in profiles.items()}
    # One legend beside the panels (inside one, a dozen labels cover the curves); one handle per
    # method: rliable draws a line (with its label) and a band per method.
    handles = {line.get_label(): line for ax in axes[0] for line in ax.get_lines()}
    shown = [name for name in entries if name in handles]
    fig.legend([handles[n] for n in shown], shown, loc="outside right upper", fontsize=8)
    save(fig, path)
    return numbers

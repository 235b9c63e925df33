"""The benchmark's tables, from its per-episode rows (``unrest benchmark``, paper Tables 1-3,
8-9 and Fig. 10).

Invariants:

* Every number of a table comes from the rows of finished episodes; a failed episode counts
  for no method (``unrest.evaluation.statistics.episode_scores``).
* An interval's strata are the training seeds and its draws the episodes, so a cell is the
  mean over seeds x episodes with its 95% stratified bootstrap CI.
* A paired difference subtracts two entries' scores on the same (seed, weather, episode): the
  same route, traffic and seed, driven by both.
"""

from __future__ import annotations

import collections
import csv
import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from unrest.evaluation.statistics import episode_scores, interval, paired_matrix, score_matrix
from unrest.files import atomic_write_bytes, atomic_write_json
from unrest.pipeline.suites import Suite

EXPERT = "Expert (autopilot)"
REFERENCE = "UNREST"  # the entry every paired table subtracts from
METRICS = (
    ("driving_score", "Driving score"),
    ("success", "Success rate"),
    ("route_completion", "Route completion"),
    ("infraction_penalty", "Infraction score"),
    ("normalized_reward", "Normalised reward"),
)
PAIRED_METRICS = ("driving_score", "success")


def scores(rows: list[dict[str, Any]], entry: str, scenario: str, key: str) -> Any:
    scale = 100.0 if key == "success" else 1.0  # percentages, as the paper's tables
    return episode_scores(rows, key, scale, entry=entry, scenario=scenario)


def per_seed_means(rows: list[dict[str, Any]], entry: str, scenario: str, key: str) -> np.ndarray:
    by_seed = scores(rows, entry, scenario, key)
    return np.array([np.mean(list(episodes.values())) for episodes in by_seed.values()])


def markdown_table(suite: Suite, rows: list[dict[str, Any]], names: Sequence[str]) -> str:
    """Per entry and metric: the mean and its 95% stratified bootstrap CI over seeds x
    episodes (``unrest.evaluation.statistics``)."""
    header = ["Method"] + [f"{label} ({s.name})" for s in suite.scenarios for _, label in METRICS]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name in names:
        cells = [name]
        for scenario in suite.scenarios:
            for key, _ in METRICS:
                matrix = score_matrix(scores(rows, name, scenario.name, key))
                cells.append(interval(matrix).cell() if matrix.size else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def paired_table(suite: Suite, rows: list[dict[str, Any]], names: Sequence[str]) -> str:
    """UNREST minus each other entry on the same (seed, episode): the mean paired difference
    and its 95% CI; * marks a CI that excludes 0. An entry with fewer episodes is paired on
    the ones it has (the first of each weather, as every entry drives them alike)."""
    header = ["UNREST minus"] + [
        f"{dict(METRICS)[key]} ({s.name})" for s in suite.scenarios for key in PAIRED_METRICS
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name in names:
        cells = [name]
        for scenario in suite.scenarios:
            for key in PAIRED_METRICS:
                diff = paired_matrix(
                    scores(rows, REFERENCE, scenario.name, key),
                    scores(rows, name, scenario.name, key),
                )
                if not diff.size:
                    cells.append("-")
                    continue
                estimate = interval(diff)
                cells.append(estimate.cell() + (" *" if estimate.excludes_zero else ""))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def endings_table(suite: Suite, rows: list[dict[str, Any]], names: Sequence[str]) -> str:
    """How each entry's episodes ended (the env's ``termination``: the destination, blocked, a
    collision, a rule broken, the time limit), counted over seeds x episodes per scenario, with
    the share of the episodes another agent ended (``loss_cause`` "other")."""
    counts: dict[tuple[str, str], collections.Counter[str]] = collections.defaultdict(
        collections.Counter
    )
    others: collections.Counter[tuple[str, str]] = collections.Counter()
    for r in rows:
        if r.get("failed"):
            continue
        key = (str(r.get("entry")), str(r.get("scenario")))
        counts[key][str(r.get("termination", "?"))] += 1
        others[key] += r.get("loss_cause") == "other"
    lines = [
        "| Method | scenario | episodes | how they ended | ended by others |",
        "|---|---|---|---|---|",
    ]
    for name in names:
        for scenario in suite.scenarios:
            ended = counts.get((name, scenario.name))
            if not ended:
                continue
            n = sum(ended.values())
            text = ", ".join(f"{kind} {k}" for kind, k in ended.most_common())
            share = others[(name, scenario.name)] / n
            lines.append(f"| {name} | {scenario.name} | {n} | {text} | {share:.0%} |")
    return "\n".join(lines) + "\n"


def sensitivity_rows(
    suite: Suite, rows: list[dict[str, Any]], base_sweep: Mapping[str, float]
) -> list[dict[str, Any]]:
    """Rows for the sensitivity figure (``unrest.evaluation.report``, paper Fig. 10);
    ``base_sweep``: the UNREST entry's own value of each swept parameter."""
    points = [(param, value, REFERENCE) for param, value in base_sweep.items()]
    points += [(e.sweep[0], e.sweep[1], e.name) for e in suite.entries if e.sweep is not None]
    out = []
    for param, value, name in points:
        for scenario in suite.scenarios:
            for key, _ in METRICS:
                values = per_seed_means(rows, name, scenario.name, key)
                if values.size:
                    out.append(
                        {
                            "param": param,
                            "value": value,
                            "metric": key,
                            "scenario": scenario.name,
                            "mean": float(values.mean()),
                            "std": float(values.std()),
                            "n": int(values.size),
                        }
                    )
    return out


def write_tables(
    suite: Suite, rows: list[dict[str, Any]], out: Path, base_sweep: Mapping[str, float]
) -> dict[str, str]:
    """``table_{main,ablation,variants,sensitivity}.md``, ``table_paired.md`` (UNREST minus
    each Table 1 entry), ``table_paired_side.md`` (UNREST minus each ablation, variant and
    sensitivity point), ``table_endings.md``, ``sensitivity.json`` and ``all_episodes.csv``."""
    atomic_write_json(out / "sensitivity.json", sensitivity_rows(suite, rows, base_sweep))
    tables = {}
    for table in ("main", "ablation", "variants", "sensitivity"):
        names = [e.name for e in suite.entries if e.table == table]
        if table == "main":
            names.append(EXPERT)
        else:
            names.insert(0, REFERENCE)
        tables[table] = markdown_table(suite, rows, names)
    others = [e.name for e in suite.entries if e.table == "main" and e.name != REFERENCE]
    tables["paired"] = paired_table(suite, rows, [*others, EXPERT])
    side = [e.name for e in suite.entries if e.table != "main"]
    tables["paired_side"] = paired_table(suite, rows, side)
    tables["endings"] = endings_table(suite, rows, [e.name for e in suite.entries] + [EXPERT])
    for name, text in tables.items():
        atomic_write_bytes(out / f"table_{name}.md", text.encode())
    # Each row names its entry's table, which the report's performance profiles group by.
    table_of = {e.name: e.table for e in suite.entries} | {EXPERT: "main"}
    rows = [{**r, "table": table_of.get(str(r.get("entry")), "main")} for r in rows]
    keys = sorted({k for r in rows for k, v in r.items() if not isinstance(v, dict | list)})
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=keys, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_bytes(out / "all_episodes.csv", buffer.getvalue().encode())
    return tables

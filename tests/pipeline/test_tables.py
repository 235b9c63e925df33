"""The benchmark's tables from per-episode rows: intervals, paired differences, endings."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

from unrest.pipeline.suites import BASE_SWEEP, SUITES
from unrest.pipeline.tables import EXPERT, endings_table, markdown_table, paired_table, write_tables


def rows_for(entry: str, scores: dict[int, list[float]]) -> list[dict[str, object]]:
    return [
        {"entry": entry, "scenario": "train_town", "train_seed": seed, "driving_score": s,
         "success": s > 50, "route_completion": s, "infraction_penalty": 1.0,
         "normalized_reward": 0.5}
        for seed, values in scores.items() for s in values
    ]  # fmt: skip


def test_tables_report_the_mean_and_its_bootstrap_interval_over_seeds_and_episodes(
    tmp_path: Path,
) -> None:
    suite = replace(SUITES["smoke"], scenarios=SUITES["smoke"].scenarios[:1])
    rows = rows_for("UNREST", {1: [80.0, 40.0], 2: [100.0, 100.0]}) + rows_for(EXPERT, {1: [90.0]})
    rows += rows_for("w/o ensemble", {1: [10.0]})
    rows.append({"entry": "UNREST", "scenario": "train_town", "train_seed": 2, "failed": True})
    text = markdown_table(suite, rows, ["UNREST", EXPERT, "DT"])
    unrest_line = next(line for line in text.splitlines() if line.startswith("| UNREST"))
    # Seed 2's failed episode drops out, so each seed keeps its first two episodes: mean 80,
    # and the bootstrap interval lies inside the range of the per-seed resamples.
    cells = unrest_line.split(" | ")
    assert cells[1].startswith("80.00 [") and cells[2].startswith("75.00 [")
    low, high = (float(x) for x in cells[1][len("80.00 [") : -1].split(", "))
    assert 60.0 <= low < 80.0 < high <= 100.0
    assert "| DT | - |" in text
    tables = write_tables(suite, rows, tmp_path, BASE_SWEEP)
    assert EXPERT in tables["main"].splitlines()[-1]
    assert (tmp_path / "table_paired.md").read_text() == tables["paired"]
    assert (tmp_path / "table_ablation.md").is_file()
    sensitivity = json.loads((tmp_path / "sensitivity.json").read_text())
    assert {
        "param": "H",
        "value": 100.0,
        "metric": "driving_score",
        "scenario": "train_town",
        "mean": 80.0,
        "std": 20.0,
        "n": 2,
    } in sensitivity
    with (tmp_path / "all_episodes.csv").open(newline="") as f:
        written = list(csv.DictReader(f))
    assert len(written) == len(rows)
    # Each row names its entry's table, which the report's profiles group by.
    assert {r["entry"]: r["table"] for r in written} == {
        "UNREST": "main",
        EXPERT: "main",
        "w/o ensemble": "ablation",
    }


def test_the_paired_tables_pair_episodes_and_cover_every_other_entry(tmp_path: Path) -> None:
    suite = replace(SUITES["smoke"], scenarios=SUITES["smoke"].scenarios[:1])
    # UNREST is 10 above "H = 50" on the same two episodes of each seed, whose scores vary.
    rows = rows_for("UNREST", {1: [90.0, 30.0], 2: [70.0, 50.0]})
    rows += rows_for("H = 50", {1: [80.0, 20.0], 2: [60.0, 40.0]})
    text = paired_table(suite, rows, ["H = 50"])
    cell = text.splitlines()[-1].split(" | ")[1]
    assert cell == "10.00 [10.00, 10.00] *"
    tables = write_tables(suite, rows, tmp_path, BASE_SWEEP)
    side = [e.name for e in suite.entries if e.table != "main"]
    assert [line.split(" | ")[0][2:] for line in tables["paired_side"].splitlines()[2:]] == side
    assert (tmp_path / "table_paired_side.md").read_text() == tables["paired_side"]


def test_the_endings_table_counts_how_episodes_ended_and_who_ended_them() -> None:
    suite = replace(SUITES["smoke"], scenarios=SUITES["smoke"].scenarios[:1])
    ends = [("stop_sign", "ego"), ("collision_vehicle", "other"), ("stop_sign", "ego"),
            ("destination", "none")]  # fmt: skip
    rows = [
        {"entry": "BC", "scenario": "train_town", "train_seed": 1, "episode": i,
         "termination": kind, "loss_cause": cause}
        for i, (kind, cause) in enumerate(ends)
    ]  # fmt: skip
    rows.append({"entry": "BC", "scenario": "train_town", "failed": True})
    text = endings_table(suite, rows, ["BC", "DT"])
    assert text.splitlines()[2:] == [
        "| BC | train_town | 4 | stop_sign 2, collision_vehicle 1, destination 1 | 25% |"
    ]

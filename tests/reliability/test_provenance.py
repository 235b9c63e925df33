"""Every run directory and results file names the software that made it, and an older format
is refused in one line naming it."""

from __future__ import annotations

import hashlib
import json
import subprocess
from pathlib import Path

from tests.reliability.conftest import invoke
from unrest.evaluation.results import RESULTS_FORMAT
from unrest.provenance import LOCK_FILES, SOURCE_ROOT, format_problem, provenance
from unrest.runs import RUN_FORMAT


def test_provenance_names_the_commit_the_lock_and_the_versions() -> None:
    record = provenance()
    head = subprocess.run(
        ["git", "-C", str(SOURCE_ROOT), "rev-parse", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    assert record["git"]["commit"] == head and isinstance(record["git"]["dirty"], bool)
    digest = hashlib.sha256(b"".join((SOURCE_ROOT / f).read_bytes() for f in LOCK_FILES))
    assert record["lock_sha256"] == digest.hexdigest()
    assert {"torch", "numpy", "gymnasium"} <= set(record["packages"])


def test_a_run_and_its_results_record_their_provenance(toy_run: Path, tmp_path: Path) -> None:
    run_doc = json.loads((toy_run / "run.json").read_text())
    assert run_doc["format"] == RUN_FORMAT
    made_by = json.loads((toy_run / "provenance.json").read_text())["made_by"]
    assert made_by == [json.loads(json.dumps(provenance()))]
    out = tmp_path / "e.jsonl"
    code, output = invoke(
        "evaluate", "--run", toy_run, "--env", "unrest/ToyDriving-v0", "--episodes", 1,
        "--workers", 0, "--out", out, "--quiet",
    )  # fmt: skip
    assert code == 0, output
    summary = json.loads(out.with_suffix(".summary.json").read_text())
    assert summary["format"] == RESULTS_FORMAT
    assert summary["provenance"]["lock_sha256"] == provenance()["lock_sha256"]


def test_a_results_file_of_an_older_format_is_refused_in_one_line(
    toy_run: Path, tmp_path: Path
) -> None:
    out = tmp_path / "e.jsonl"
    args = ("evaluate", "--run", toy_run, "--env", "unrest/ToyDriving-v0", "--episodes", 1,
            "--workers", 0, "--out", out, "--quiet")  # fmt: skip
    assert invoke(*args)[0] == 0
    summary = out.with_suffix(".summary.json")
    doc = json.loads(summary.read_text())
    del doc["format"]
    summary.write_text(json.dumps(doc))
    before = (out.read_bytes(), summary.read_bytes())
    code, output = invoke(*args)
    lines = [line for line in output.splitlines() if not line.startswith("threads:")]
    assert code == 2 and len(lines) == 1, output
    assert "a results summary of no format" in lines[0] and f"format {RESULTS_FORMAT}" in lines[0]
    assert (out.read_bytes(), summary.read_bytes()) == before


def test_the_format_refusal_names_both_formats() -> None:
    assert format_problem(Path("x.json"), 2, 2, "run", "refit") is None
    line = format_problem(Path("x.json"), 1, 2, "run", "refit")
    assert line == "x.json: a run of format 1; this unrest reads format 2: refit"

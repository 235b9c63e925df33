"""Results files: a resume under another setting, an --out that is not ours, rows not ours."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from tests.pipeline.test_cli import TINY, invoke
from unrest.evaluation.evaluate import ExpertPolicy, evaluate, finished_episodes
from unrest.evaluation.results import ResultsError, summary_path

ENV = "unrest/ToyDriving-v0"


def expert(out: Path, *extra: str | int | Path) -> tuple[int, str]:
    args = ("evaluate", "--policy", "expert", "--env", ENV, "--episodes", 2, "--out", out)
    return invoke(*args, "--quiet", *extra)


def on_run(run: Path, out: Path, *extra: str | int | Path) -> tuple[int, str]:
    args = ("evaluate", "--run", run, "--env", ENV, "--episodes", 2, "--out", out, "--quiet")
    return invoke(*args, *extra)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Two bc runs on the same data that differ in their seed, hence in their weights."""
    root = tmp_path_factory.mktemp("results")
    data = root / "toy.npz"
    code, output = invoke("collect", "--env", ENV, "--episodes", 8, "--out", data, "--quiet")
    assert code == 0, output
    fitted = []
    for seed in (1, 2):
        run = root / f"bc{seed}"
        code, output = invoke(
            "fit", "--data", data, "--out", run, "--method", "bc", *TINY,
            "--set", "policy.train.steps=5",
            "--seed", seed,
        )  # fmt: skip
        assert code == 0, output
        fitted.append(run)
    return fitted[0], fitted[1]


def assert_refused(code: int, output: str, *words: str) -> None:
    assert code == 2, output
    assert output.startswith("error:") and len(output.strip().splitlines()) == 1, output
    for word in words:
        assert word in output, output


def test_a_resume_under_another_setting_is_refused_naming_what_differs(
    runs: tuple[Path, Path], tmp_path: Path
) -> None:
    run1, run2 = runs
    out = tmp_path / "eval.jsonl"
    code, output = on_run(run1, out)
    assert code == 0, output
    rows = out.read_text()
    summary = json.loads(summary_path(out).read_text())
    assert summary["made_by"]["policy"]["kind"] == "run"
    assert len(summary["made_by"]["policy"]["weights_sha256"]) == 64

    assert_refused(*on_run(run2, out), "policy.run", "policy.weights_sha256")
    assert_refused(*expert(out), 'policy.kind "run" -> "expert"')
    assert_refused(*on_run(run1, out, "--seed", 7), "seed 0 -> 7")
    assert_refused(*on_run(run1, out, "--set", "eta=0.9"), "policy.planner")
    assert out.read_text() == rows  # nothing ran, nothing was reported under the new labels
    assert json.loads(summary_path(out).read_text()) == summary

    code, output = on_run(run1, out, "--episodes", 3)  # the same setting, extended: resumed
    assert code == 0, output
    assert sorted(finished_episodes(out)) == [0, 1, 2]
    assert out.read_text().startswith(rows)


def test_a_run_whose_weights_changed_is_refused(runs: tuple[Path, Path], tmp_path: Path) -> None:
    run1, _ = runs
    out = tmp_path / "eval.jsonl"
    assert on_run(run1, out)[0] == 0
    weights = run1 / "policy" / "policy.safetensors"
    saved = weights.read_bytes()
    try:
        weights.write_bytes(saved[:-1] + bytes([saved[-1] ^ 1]))
        assert_refused(*on_run(run1, out), "policy.weights_sha256")
    finally:
        weights.write_bytes(saved)


@pytest.mark.parametrize(
    "first, then, differs",
    [
        ({}, {"env_kwargs": {"p_aggressive": 0.3}}, "env_kwargs.p_aggressive"),
        # as the benchmark labels its rows: another entry's rows in the file
        ({"label": {"entry": "a"}}, {"label": {"entry": "b"}}, 'label.entry "a" -> "b"'),
    ],
)
def test_env_kwargs_and_labels_are_part_of_the_setting(
    first: dict[str, Any], then: dict[str, Any], differs: str, tmp_path: Path
) -> None:
    out = tmp_path / "eval.jsonl"
    common: dict[str, Any] = {"episodes": 1, "seed": 0, "out": out, "progress": False}
    evaluate(ENV, ExpertPolicy(), **common, **first)
    with pytest.raises(ResultsError, match=re.escape(differs)):
        evaluate(ENV, ExpertPolicy(), **common, **then)


def test_an_unrelated_out_is_refused_before_any_episode(tmp_path: Path) -> None:
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes\n")
    assert_refused(*expert(notes), "notes.txt", "not a results file")
    assert notes.read_text() == "my notes\n"
    assert not summary_path(notes).exists()

    assert_refused(*expert(tmp_path), "is a directory")

    fresh = tmp_path / "fresh.jsonl"
    summary_path(fresh).write_text('{"mine": true}\n')  # a file of the user's where ours goes
    assert_refused(*expert(fresh), "fresh.summary.json", "refusing to overwrite")
    assert summary_path(fresh).read_text() == '{"mine": true}\n'
    assert not fresh.exists()


# Results files that are not ours, or not only ours: how each is made from a finished file of
# two episodes (``out`` and its summary), and what the one error line names.
BAD_RESULTS: dict[str, tuple[Callable[[Path, Path], None], list[str]]] = {
    "text line": (lambda out, _: _append(out, "hello"), ["line 3", "not a result row"]),
    "episode not a number": (lambda out, _: _append(out, '{"episode": "3"}'), ["line 3"]),
    "negative episode": (lambda out, _: _append(out, '{"episode": -1}'), ["line 3"]),
    "a list": (lambda out, _: _append(out, "[1, 2]"), ["line 3"]),
    "no episode": (lambda out, _: _append(out, '{"return": 1.0}'), ["line 3"]),
    "glued rows": (
        lambda out, _: out.write_text(out.read_text().replace("}\n", "}", 1)),
        ["line 1", "not a result row"],
    ),
    "binary": (lambda out, _: out.write_bytes(b"\xff\xfe" + out.read_bytes()), ["not a results"]),
    "summary not JSON": (lambda _, s: s.write_text("{"), ["refusing to overwrite"]),
    "summary not ours": (lambda _, s: s.write_text('{"episodes": 2}'), ["refusing to overwrite"]),
    "summary lost": (lambda _, s: s.unlink(), ["no summary beside it"]),
}


def _append(path: Path, line: str) -> None:
    with path.open("a") as f:
        f.write(line + "\n")


@pytest.mark.parametrize("case", sorted(BAD_RESULTS))
def test_results_not_ours_give_an_error_line(case: str, tmp_path: Path) -> None:
    spoil, expected = BAD_RESULTS[case]
    out = tmp_path / "eval.jsonl"
    assert expert(out)[0] == 0
    spoil(out, summary_path(out))
    before = out.read_bytes()
    assert_refused(*expert(out, "--episodes", 3), "eval.", *expected)
    assert out.read_bytes() == before  # nothing appended, nothing overwritten

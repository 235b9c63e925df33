"""Every edited run-directory document (run.json, data.json, the model documents, the
predictor's, done.json) is one error line, exit 2, before anything is allocated or written:
wrong types, NaN, lists for tables, unknown or missing keys, shortened lists, absurd sizes."""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from tests.reliability.conftest import TINY_UNREST, invoke

NAN = float("nan")


def edit(rel: str, change: Callable[[Any], Any]) -> Callable[[Path], None]:
    def apply(run: Path) -> None:
        path = run / rel
        path.write_text(json.dumps(change(json.loads(path.read_text()))))

    return apply


def torn(rel: str) -> Callable[[Path], None]:
    """Cut the document short: no longer JSON."""
    return lambda run: (run / rel).write_text((run / rel).read_text()[:20])


def at(keys: list[str], value: Any) -> Callable[[Any], Any]:
    """Set the value under ``keys`` (a callable: computed from the old value)."""

    def change(doc: Any) -> Any:
        node = doc
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value(node[keys[-1]]) if callable(value) else value
        return doc

    return change


def drop(key: str) -> Callable[[Any], Any]:
    return lambda doc: {k: v for k, v in doc.items() if k != key}


# name -> (edit, a part of the error line)
CASES: dict[str, tuple[Callable[[Path], None], str]] = {
    "data: obs_dim a string": (edit("data.json", at(["obs_dim"], "six")), "obs_dim"),
    "data: obs_dim 1e9": (edit("data.json", at(["obs_dim"], 10**9)), "obs_dim"),
    "data: norm a list": (edit("data.json", at(["norm"], [1, 2])), "norm"),
    "data: obs_mean shortened": (
        edit("data.json", at(["norm", "obs_mean"], lambda v: v[:2])),
        "obs_mean",
    ),
    "data: obs_std NaN": (
        edit("data.json", at(["norm", "obs_std"], lambda v: [NAN] * len(v))),
        "obs_std",
    ),
    "data: return_scale 0": (edit("data.json", at(["norm", "return_scale"], 0)), "return_scale"),
    "data: action dim a string": (edit("data.json", at(["action_spec", "dim"], "1")), "dim"),
    "data: action bounds shortened": (edit("data.json", at(["action_spec", "low"], [])), "low"),
    "data: Discrete(10^12)": (
        edit("data.json", at(["action_spec"], {"kind": "discrete", "dim": 1, "n": 10**12})),
        "1,000,000 choices",
    ),
    "data: unknown key": (edit("data.json", at(["bogus"], 1)), "bogus"),
    "data: a list": (edit("data.json", lambda d: [d]), "expected a table"),
    "data: NaN return": (edit("data.json", at(["max_episode_return"], NAN)), "max_episode"),
    "data: missing key": (edit("data.json", drop("norm")), "missing key(s) ['norm']"),
    "run: config a list": (edit("run.json", at(["config"], [])), "config"),
    "run: from before formats": (edit("run.json", drop("format")), "a run of no format"),
    "run: a later format": (edit("run.json", at(["format"], 99)), "a run of format 99"),
    "run: unknown key": (edit("run.json", at(["config", "bogus"], 1)), "bogus"),
    "run: a list": (edit("run.json", lambda d: [d]), "expected a table"),
    "run: torn": (torn("run.json"), "is not valid JSON"),
    "run: missing": (lambda run: (run / "run.json").unlink(), "missing file"),
    "run: context 1e9": (edit("run.json", at(["config", "policy", "context"], 10**9)), "context"),
    "policy: context 1e9": (
        edit("policy/policy.json", at(["spec", "context"], 10**9)),
        "sanity cap",
    ),
    "policy: context a string": (
        edit("policy/policy.json", at(["spec", "context"], "10")),
        "context",
    ),
    "policy: context 10.5": (edit("policy/policy.json", at(["spec", "context"], 10.5)), "context"),
    "policy: context 11": (
        edit("policy/policy.json", at(["spec", "context"], 11)),
        "does not fit policy.safetensors",
    ),
    "policy: width 1e9": (
        edit("policy/policy.json", at(["spec", "gpt", "n_embd"], 10**9)),
        "n_embd",
    ),
    "policy: heads x width": (
        edit("policy/policy.json", at(["spec", "gpt", "n_head"], 3)),
        "multiple of n_head",
    ),
    "policy: return bins 1e9": (
        edit("policy/policy.json", at(["spec", "return_bins"], 10**9)),
        "return_bins",
    ),
    "policy: gpt a list": (edit("policy/policy.json", at(["spec", "gpt"], [1])), "gpt"),
    "policy: unknown spec key": (edit("policy/policy.json", at(["spec", "bogus"], 1)), "bogus"),
    "policy: missing spec key": (
        edit("policy/policy.json", lambda d: at(["spec"], drop("obs_dim")(d["spec"]))(d)),
        "obs_dim",
    ),
    "policy: span statistics shortened": (
        edit("policy/policy.json", at(["spec", "span_return_mean"], lambda v: v[:3])),
        "span",
    ),
    "policy: span std NaN": (
        edit("policy/policy.json", at(["spec", "span_return_std"], lambda v: [NAN] * len(v))),
        "span_return_std",
    ),
    "policy: spec a list": (edit("policy/policy.json", at(["spec"], [])), "spec"),
    "policy: torn": (torn("policy/policy.json"), "is not valid JSON"),
    "policy: obs_dim 7": (edit("policy/policy.json", at(["spec", "obs_dim"], 7)), "embed_state"),
    "policy: discrete a string": (
        edit("policy/policy.json", at(["spec", "discrete"], "no")),
        "discrete",
    ),
    "policy: unknown top key": (edit("policy/policy.json", at(["bogus"], 1)), "bogus"),
    "policy: format version a string": (
        edit("policy/policy.json", at(["format_version"], "1")),
        "format version",
    ),
    "returns: ensemble 1e9": (
        edit("returns/model_a.json", at(["spec", "n_members"], 10**9)),
        "n_members",
    ),
    "truncated: context 1e9": (
        edit("truncated/truncated.json", at(["spec", "context"], 10**9)),
        "context",
    ),
    "truncated: unknown key": (edit("truncated/truncated.json", at(["spec", "bogus"], 1)), "bogus"),
    "predictor: neighbours a string": (
        edit("predictor/predictor.json", at(["neighbours"], "5")),
        "neighbours",
    ),
    "predictor: neighbours 1e9": (
        edit("predictor/predictor.json", at(["neighbours"], 10**9)),
        "neighbours",
    ),
    "predictor: neighbours 0": (
        edit("predictor/predictor.json", at(["neighbours"], 0)),
        "neighbours",
    ),
    "predictor: eps NaN": (edit("predictor/predictor.json", at(["eps"], NAN)), "eps"),
    "predictor: a list": (edit("predictor/predictor.json", lambda d: [d]), "predictor kind"),
    "predictor: unknown key": (edit("predictor/predictor.json", at(["bogus"], 1)), "bogus"),
    "predictor done: hold a string": (edit("predictor/done.json", at(["hold"], "x")), "hold"),
    "predictor done: hold 1e12": (edit("predictor/done.json", at(["hold"], 10**12)), "hold"),
    "predictor done: a list": (edit("predictor/done.json", lambda d: [d]), "expected a table"),
    "uncertainty done: eps a string": (edit("uncertainty/done.json", at(["eps"], "x")), "eps"),
    "policy done: a list": (edit("policy/done.json", lambda d: [d]), "expected a table"),
}


def snapshot(directory: Path) -> dict[str, str]:
    return {
        p.relative_to(directory).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(directory.rglob("*"))
        if p.is_file()
    }


def tampered(toy_run: Path, tmp_path: Path, case: str) -> tuple[Path, dict[str, str]]:
    run = tmp_path / "run"
    shutil.copytree(toy_run, run)
    CASES[case][0](run)
    return run, snapshot(run)


def refused(code: int, output: str, expected: str) -> None:
    lines = [line for line in output.splitlines() if not line.startswith("threads:")]
    assert code == 2, output
    assert len(lines) == 1 and lines[0].startswith("error: "), output
    assert expected in lines[0], output
    assert "Traceback" not in output


@pytest.mark.parametrize("case", sorted(CASES))
def test_an_edited_document_is_one_line_before_any_episode(
    case: str, toy_run: Path, tmp_path: Path
) -> None:
    run, before = tampered(toy_run, tmp_path, case)
    out = tmp_path / "e.jsonl"
    code, output = invoke(
        "evaluate", "--run", run, "--env", "unrest/ToyDriving-v0", "--episodes", 1,
        "--workers", 0, "--out", out, "--quiet",
    )  # fmt: skip
    refused(code, output, CASES[case][1])
    assert snapshot(run) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no results, no lock


@pytest.mark.parametrize(
    "case",
    ["data: obs_std NaN", "run: unknown key", "policy: context 1e9", "predictor: eps NaN",
     "uncertainty done: eps a string", "returns: ensemble 1e9"],
)  # fmt: skip
def test_report_and_diagnose_refuse_an_edited_run(
    case: str, toy_run: Path, toy_data: Path, tmp_path: Path
) -> None:
    run, before = tampered(toy_run, tmp_path, case)
    refused(*invoke("report", run, "--no-rollouts"), CASES[case][1])
    refused(*invoke("diagnose", run, "--data", toy_data, "--windows", 20), CASES[case][1])
    assert snapshot(run) == before  # no figures/, no diagnose.json


def test_resuming_fit_refuses_an_edited_run(toy_run: Path, toy_data: Path, tmp_path: Path) -> None:
    for case in ("data: a list", "run: config a list"):
        run, before = tampered(toy_run, tmp_path / case.replace(" ", "_"), case)
        refused(*invoke("fit", "--data", toy_data, "--out", run, *TINY_UNREST), CASES[case][1])
        assert snapshot(run) == before


def test_the_intact_run_evaluates(toy_run: Path, tmp_path: Path) -> None:
    code, output = invoke(
        "evaluate", "--run", toy_run, "--env", "unrest/ToyDriving-v0", "--episodes", 1,
        "--workers", 0, "--out", tmp_path / "e.jsonl", "--quiet",
    )  # fmt: skip
    assert code == 0, output

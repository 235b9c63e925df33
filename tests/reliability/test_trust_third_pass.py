"""Issue 28, trust's second pass: every bad use of the CLI gets one ``error:`` line and exit 2
and leaves every file as it was (no lock, no summary, no directory of its own); no command
leaves a lock behind when it ends."""

from __future__ import annotations

import contextlib
import json
import math
import resource
import shutil
import signal
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.reliability.conftest import FIT_DT, invoke
from tests.reliability.test_refusals import snapshot
from tests.reliability.test_trust_second_pass import TOY, expert, refused
from unrest.evaluation.results import finished_episodes, summary_path


@contextlib.contextmanager
def file_size_limit(size: int) -> Iterator[None]:
    """RLIMIT_FSIZE at ``size`` bytes for the block, a write past it failing with EFBIG (a
    full disk, without root's way round it)."""
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)
    handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (size, limit[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, limit)
        signal.signal(signal.SIGXFSZ, handler)


# -- locks -----------------------------------------------------------------------------------


def test_an_evaluation_leaves_no_lock_when_it_ends(tmp_path: Path) -> None:
    out = tmp_path / "res" / "ev.jsonl"
    code, output = expert(out)
    assert code == 0, output
    assert sorted(p.name for p in out.parent.iterdir()) == ["ev.jsonl", "ev.summary.json"]


def test_an_evaluation_that_cannot_write_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "res" / "ev.jsonl"
    with file_size_limit(200):  # under one row or the summary
        refused(*expert(out), "File too large")
    assert not out.parent.exists()  # neither its lock nor the directory made for it


def test_a_fit_that_cannot_write_leaves_nothing(small_data: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    with file_size_limit(2000):  # under run.json
        refused(*invoke(*FIT_DT, "--data", small_data, "--out", run), "File too large")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


# -- absurd counts ---------------------------------------------------------------------------


def test_absurd_steps_and_timeouts_get_the_range_error(small_data: Path, tmp_path: Path) -> None:
    huge = "99999999999999999999999"
    fit = [*FIT_DT[:6], huge, *FIT_DT[7:], "--data", small_data, "--out", tmp_path / "run"]
    refused(*invoke(*fit), "--steps", "less than or equal to 100000000")
    refused(
        *invoke(*FIT_DT, "--data", small_data, "--out", tmp_path / "run",
                "--set", f"policy.train.max_steps={huge}"),
        "policy.train.max_steps", "above its maximum",
    )  # fmt: skip
    refused(
        *invoke("fit", "--data", small_data, "--out", tmp_path / "run", "--method", "dt",
                "--preset", "tiny", "--set", f"policy.train.steps={huge}"),
        "policy.train.steps", "above its maximum",
    )  # fmt: skip
    refused(*expert(tmp_path / "ev.jsonl", "--episode-timeout", huge), "--episode-timeout")
    refused(*invoke("benchmark", "--suite", "smoke", "--steps", huge), "--steps")
    assert not any(tmp_path.iterdir())


def test_benchmark_names_its_suite(tmp_path: Path) -> None:
    """A suite trains for minutes (smoke) to days: never started without being named."""
    refused(*invoke("benchmark", "--out", tmp_path / "b"), "Missing option '--suite'")
    assert not any(tmp_path.iterdir())


# -- a run's stage documents -----------------------------------------------------------------

STAGE_CONFIG_EDITS = {
    "deleted": Path.unlink,
    "empty": lambda p: p.write_text(""),
    "a list": lambda p: p.write_text("[]"),
    "binary": lambda p: p.write_bytes(b"\xff\xfe\x00"),
    "another method": lambda p: p.write_text(
        json.dumps({**json.loads(p.read_text()), "method": "x"})
    ),
    "another learning rate": lambda p: p.write_text(
        json.dumps(_with_policy(json.loads(p.read_text()), lambda d: d["train"].update(lr=0.5)))
    ),
    "an unknown option": lambda p: p.write_text(
        json.dumps(_with_policy(json.loads(p.read_text()), lambda d: d.update(hidden=3)))
    ),
}


def _with_policy(doc: dict[str, Any], edit: Callable[[dict[str, Any]], object]) -> dict[str, Any]:
    edit(doc["policy"])
    return doc


@pytest.mark.parametrize("edit", STAGE_CONFIG_EDITS, ids=list(STAGE_CONFIG_EDITS))
def test_evaluate_refuses_a_stage_config_lost_or_edited(
    toy_dt: Path, tmp_path: Path, edit: str
) -> None:
    run = tmp_path / "run"
    shutil.copytree(toy_dt, run)
    STAGE_CONFIG_EDITS[edit](run / "policy" / "config.json")
    before = snapshot(tmp_path)
    args = ["evaluate", "--env", TOY, "--run", run, "--episodes", 1, "--quiet"]
    refused(*invoke(*args, "--out", tmp_path / "ev.jsonl"), "policy")
    assert snapshot(tmp_path) == before


def test_a_run_fitted_before_an_option_existed_is_evaluated_as_its_default(
    toy_dt: Path, tmp_path: Path
) -> None:
    """A run's records lack the options added after it was fitted (here policy.past_actions);
    the code that fitted it did what their defaults do, so it is the same configuration."""
    run = tmp_path / "run"
    shutil.copytree(toy_dt, run)
    for path in (run / "policy" / "config.json", run / "run.json"):
        doc = json.loads(path.read_text())
        policy = doc["policy"] if "policy" in doc else doc["config"]["policy"]
        del policy["past_actions"]
        path.write_text(json.dumps(doc))
    records = snapshot(run)
    args = ["evaluate", "--env", TOY, "--run", run, "--episodes", 1, "--quiet"]
    code, output = invoke(*args, "--out", tmp_path / "ev.jsonl")
    assert code == 0, output
    assert snapshot(run) == records  # nothing of the run rewritten


# -- results files resumed -------------------------------------------------------------------


def _edit_rows(out: Path, edit: Callable[[list[dict[str, Any]]], object]) -> None:
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    edit(rows)
    out.write_text("".join(json.dumps(r) + "\n" for r in rows))


def _edit_summary(out: Path, edit: Callable[[dict[str, Any]], object]) -> None:
    doc = json.loads(summary_path(out).read_text())
    edit(doc)
    summary_path(out).write_text(json.dumps(doc))


RESULT_EDITS: dict[str, tuple[Callable[[Path], None], str]] = {
    "an episode twice": (lambda o: _edit_rows(o, lambda r: r.append(dict(r[0]))), "again"),
    "a return in words": (
        lambda o: _edit_rows(o, lambda r: r[1].update({"return": "high"})),
        "not a finite number",
    ),
    "a return NaN": (
        lambda o: _edit_rows(o, lambda r: r[0].update({"return": math.nan})),
        "not a finite number",
    ),
    "a length in words": (
        lambda o: _edit_rows(o, lambda r: r[0].update({"length": "long"})),
        "not a whole number",
    ),
    "a summary of more episodes": (
        lambda o: _edit_summary(o, lambda d: d.update(episodes=7)),
        "counts 7 finished",
    ),
    "a finished row lost": (
        lambda o: o.write_text(o.read_text().splitlines(keepends=True)[0]),
        "counts 2 finished",
    ),
    "a summary of another env": (
        lambda o: _edit_summary(o, lambda d: d.update(env="CartPole-v1")),
        "says env",
    ),
}


@pytest.mark.parametrize("edit", RESULT_EDITS, ids=list(RESULT_EDITS))
def test_a_results_file_that_contradicts_itself_is_not_resumed(tmp_path: Path, edit: str) -> None:
    out = tmp_path / "ev.jsonl"
    code, output = expert(out)
    assert code == 0, output
    change, expected = RESULT_EDITS[edit]
    change(out)
    before = snapshot(tmp_path)
    refused(*expert(out, "--episodes", 3), "ev.", expected)
    assert snapshot(tmp_path) == before


def test_rows_in_the_order_episodes_finished_resume(tmp_path: Path) -> None:
    out = tmp_path / "ev.jsonl"
    assert expert(out)[0] == 0
    _edit_rows(out, lambda r: r.reverse())  # as envs in lockstep may finish them
    code, output = expert(out, "--episodes", 3)
    assert code == 0, output
    assert sorted(finished_episodes(out)) == [0, 1, 2]
    assert json.loads(summary_path(out).read_text())["episodes"] == 3


# -- collect never replaces ------------------------------------------------------------------


@pytest.mark.parametrize("existing", ["a dataset", "an empty directory", "a dangling link"])
def test_collect_refuses_an_existing_out(small_data: Path, tmp_path: Path, existing: str) -> None:
    out = tmp_path / ("data.npz" if existing != "an empty directory" else "dd")
    if existing == "a dataset":
        shutil.copy(small_data, out)
    elif existing == "an empty directory":
        out.mkdir()
    else:
        out.symlink_to(tmp_path / "elsewhere.npz")
    before = snapshot(tmp_path)
    collect = ["collect", "--env", TOY, "--episodes", 1, "--out", out, "--quiet"]
    refused(*invoke(*collect), f"--out {out}: exists", "choose another --out")
    assert snapshot(tmp_path) == before


# -- datasets --------------------------------------------------------------------------------


def test_a_dataset_that_marks_no_episode_end_is_refused(small_data: Path, tmp_path: Path) -> None:
    with np.load(small_data) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["terminals"] = np.zeros_like(arrays["terminals"])
    arrays["timeouts"] = np.zeros_like(arrays["timeouts"])
    data = tmp_path / "data.npz"
    np.savez(data, **arrays)
    before = snapshot(tmp_path)
    refused(*invoke("info", "--data", data), "mark no episode end", "--keys")
    run = tmp_path / "run"
    refused(*invoke(*FIT_DT, "--data", data, "--out", run), "mark no episode end")
    assert snapshot(tmp_path) == before

"""The CLI end to end on tiny data, in-process, and its refusals of bad input."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.data.test_io import BAD_D4RL, d4rl_arrays, write_npz
from unrest.cli import app

runner = CliRunner()

TINY = [
    "--preset", "tiny",
    "--set", "returns.train.steps=20",
    "--set", "policy.train.steps=20",
    "--set", "truncated.train.steps=20",
    "--set", "predictor.network_steps=20",
    "--set", "segmentation.eps_quantile=0.9",
    "--set", "segmentation.horizon=10",
    "--set", "segmentation.min_uncertain=3",
    "--quiet",
]  # fmt: skip


def invoke(*args: str | Path) -> tuple[int, str]:
    result = runner.invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


@pytest.fixture(scope="module")
def toy_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("data") / "toy.npz"
    code, output = invoke(
        "collect", "--env", "unrest/ToyDriving-v0", "--episodes", 12, "--out", out, "--quiet"
    )
    assert code == 0, output
    return out


@pytest.fixture(scope="module")
def unrest_run(toy_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "unrest"
    code, output = invoke("fit", "--data", toy_data, "--out", run, "--method", "unrest", *TINY)
    assert code == 0, output
    return run


def test_info_describes_the_collected_dataset(toy_data: Path) -> None:
    code, output = invoke("info", "--data", toy_data)
    assert code == 0, output
    described = json.loads(output)
    assert described["n_episodes"] == 12
    assert described["obs_dim"] > 0


def test_fit_writes_every_stage_with_its_config(unrest_run: Path) -> None:
    for stage in ("returns", "uncertainty", "policy", "truncated", "predictor"):
        assert (unrest_run / stage / "done.json").is_file()
        config = json.loads((unrest_run / stage / "config.json").read_text())
        assert config["method"] == "unrest"
    assert (unrest_run / "returns" / "model_a.safetensors").is_file()
    assert (unrest_run / "returns" / "logs" / "returns.csv").is_file()
    assert not (unrest_run / "returns" / "checkpoints" / "returns").exists()
    with np.load(unrest_run / "uncertainty" / "labels.npz", allow_pickle=False) as labels:
        assert np.all(np.isfinite(labels["u"]))
        assert np.all(labels["u"] >= -1e-9)


def test_refit_skips_finished_stages(unrest_run: Path, toy_data: Path) -> None:
    done = unrest_run / "policy" / "done.json"
    before = done.stat().st_mtime_ns
    code, output = invoke("fit", "--data", toy_data, "--out", unrest_run, *TINY)
    assert code == 0, output
    assert done.stat().st_mtime_ns == before


def test_refit_with_another_config_is_refused(unrest_run: Path, toy_data: Path) -> None:
    code, output = invoke(
        "fit", "--data", toy_data, "--out", unrest_run, *TINY, "--set", "returns.ensemble_size=2"
    )
    assert code == 2
    assert "different configuration" in output


def test_stage_subcommand_needs_earlier_stages(toy_data: Path, tmp_path: Path) -> None:
    code, output = invoke("policy", "--data", toy_data, "--out", tmp_path / "r", *TINY)
    assert code == 2
    assert "needs stage 'returns'" in output


@pytest.mark.parametrize(
    "method", ["dt", "bc", "marwil", "iql", "cql", "esper", "act", "doc", "tt"]
)
def test_baselines_fit_and_evaluate(method: str, toy_data: Path, tmp_path: Path) -> None:
    run = tmp_path / method
    code, output = invoke(
        "fit", "--data", toy_data, "--out", run, "--method", method, *TINY, "--steps", 20
    )
    assert code == 0, output
    out = tmp_path / "eval.jsonl"
    code, output = invoke(
        "evaluate",
        "--run",
        run,
        "--env",
        "unrest/ToyDriving-v0",
        "--episodes",
        3,
        "--seed",
        5,
        "--out",
        out,
        "--n-envs",
        2,
        "--quiet",
    )
    assert code == 0, output
    assert len(out.read_text().splitlines()) == 3


def test_evaluate_writes_one_line_per_episode_and_resumes(unrest_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "unrest.jsonl"
    args = (
        "evaluate",
        "--run",
        unrest_run,
        "--env",
        "unrest/ToyDriving-v0",
        "--episodes",
        4,
        "--seed",
        2022,
        "--out",
        out,
        "--n-envs",
        3,
        "--quiet",
    )
    code, output = invoke(*args)
    assert code == 0, output
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert sorted(r["episode"] for r in rows) == [0, 1, 2, 3]
    assert all({"return", "length", "success", "crash", "mean_u"} <= set(r) for r in rows)
    summary = json.loads(out.with_suffix(".summary.json").read_text())
    assert summary["episodes"] == 4
    code, _ = invoke(*args)
    assert code == 0
    assert len(out.read_text().splitlines()) == 4  # nothing re-run, nothing lost


def test_expert_evaluates_through_the_same_path(tmp_path: Path) -> None:
    out = tmp_path / "expert.jsonl"
    code, output = invoke(
        "evaluate",
        "--policy",
        "expert",
        "--env",
        "unrest/ToyDriving-v0",
        "--episodes",
        4,
        "--seed",
        1,
        "--out",
        out,
        "--quiet",
    )
    assert code == 0, output
    summary = json.loads(out.with_suffix(".summary.json").read_text())
    assert summary["episodes"] == 4
    assert 0.0 <= summary["success"]["mean"] <= 1.0


@pytest.mark.parametrize(
    "override, message",
    [
        ("segmentation.eps=-1", "segmentation.eps"),
        ("segmentation.min_uncertain=0", "segmentation.min_uncertain"),
        ("segmentation.horizon=0", "segmentation.horizon"),
        ("returns.ensemble_size=0", "returns.ensemble_size"),
        ("returns.mask_prob=0", "returns.mask_prob"),
        ("returns.mask_prob=1.5", "returns.mask_prob"),
        ("returns.no_such_key=1", "no_such_key"),
        ("policy.context=ten", "policy.context"),
    ],
)
def test_bad_configuration_is_refused_before_any_work(
    override: str, message: str, toy_data: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    code, output = invoke("fit", "--data", toy_data, "--out", out, *TINY, "--set", override)
    assert code == 2
    assert output.startswith("error:") and message in output
    assert "Traceback" not in output
    assert not out.exists()


def test_bad_dataset_is_refused_and_nothing_is_written(tmp_path: Path) -> None:
    bad = tmp_path / "bad.npz"
    np.savez(
        bad,
        observations=np.zeros((5, 3)),
        actions=np.zeros((5, 1)),
        rewards=np.array([0.0, np.nan, 0.0, 0.0, 0.0]),
        terminals=np.zeros(5),
    )
    out = tmp_path / "run"
    code, output = invoke("fit", "--data", bad, "--out", out, *TINY)
    assert code == 2
    assert "rewards" in output and "Traceback" not in output
    assert not out.exists()
    code, output = invoke("fit", "--data", tmp_path / "missing.npz", "--out", out, *TINY)
    assert code == 2 and "missing.npz" in output


class _Payload:
    """Unpickling this would create a file: the proof that a payload ran."""

    marker: Path

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (Path.touch, (str(self.marker),))  # type: ignore[return-value]


def test_a_pickle_in_a_run_directory_is_refused_unrun(unrest_run: Path, tmp_path: Path) -> None:
    import shutil

    run = tmp_path / "tampered"
    shutil.copytree(unrest_run, run)
    marker = tmp_path / "payload_ran"
    payload = _Payload()
    payload.marker = marker
    (run / "policy" / "policy.safetensors").write_bytes(pickle.dumps(payload))
    code, output = invoke(
        "evaluate",
        "--run",
        run,
        "--env",
        "unrest/ToyDriving-v0",
        "--episodes",
        1,
        "--out",
        tmp_path / "e.jsonl",
        "--quiet",
    )
    assert code == 2
    assert "not a safetensors file" in output and "pickle" in output
    assert not marker.exists()


def test_every_command_explains_its_flags() -> None:
    for command in (
        "fit",
        "returns",
        "uncertainty",
        "policy",
        "truncated",
        "predictor",
        "collect",
        "make-dataset",
        "evaluate",
        "info",
        "demo",
    ):
        code, output = invoke(command, "--help")
        assert code == 0
        assert "--help" in output
    code, output = invoke("fit", "--help")
    assert "segmentation.eps" in output and "planner.eta" in output


def test_report_draws_the_figures_of_a_run(unrest_run: Path) -> None:
    code, output = invoke("report", unrest_run, "--no-rollouts")
    assert code == 0, output
    figures = unrest_run / "figures"
    pngs = sorted(p.name for p in figures.glob("*.png"))
    assert pngs, output
    assert all((figures / name).stat().st_size > 1000 for name in pngs)
    assert (figures / "README.md").is_file()


@pytest.mark.parametrize("case", sorted(BAD_D4RL))
def test_every_malformed_dataset_is_one_clear_cli_error(case: str, tmp_path: Path) -> None:
    corrupt, expected = BAD_D4RL[case]
    arrays = d4rl_arrays()
    corrupt(arrays)
    bad = tmp_path / "bad.npz"
    write_npz(bad, arrays)
    out = tmp_path / "run"
    for args in (("info", "--data", bad), ("fit", "--data", bad, "--out", out, *TINY)):
        code, output = invoke(*args)
        assert code == 2, (case, output)
        assert output.startswith("error:") and "Traceback" not in output
        assert all(part in output for part in expected), (case, output)
    assert not out.exists()


@pytest.mark.parametrize(
    "content", [b"", b"PK\x03\x04 torn", b"\x93NUMPY"], ids=["empty", "zip", "npy-header"]
)
def test_truncated_or_zero_byte_files_are_refused(content: bytes, tmp_path: Path) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_bytes(content)
    code, output = invoke("fit", "--data", bad, "--out", tmp_path / "run", *TINY)
    assert code == 2 and str(bad) in output and "Traceback" not in output
    assert not (tmp_path / "run").exists()

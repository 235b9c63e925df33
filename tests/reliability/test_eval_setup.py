"""Evaluation whose env or policy cannot be built: the command fails at once, in worker
processes as in this one, instead of re-queueing the batch forever."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import pytest
from typer.testing import CliRunner

from tests.reliability.conftest import FIT_DT, invoke
from tests.reliability.faulty_env import ZeroPolicy
from unrest.cli import app
from unrest.config import ConfigError
from unrest.evaluation.evaluate import evaluate
from unrest.rollout import BatchPolicy

ENV_ID = "tests.reliability.faulty_env:unrest-test/Faulty-v0"


@dataclass(frozen=True)
class UnbuildablePolicy:
    """A recipe that fails as a bad planner override (``--set bogus=1``) does."""

    def __call__(self, env_id: str, envs: Sequence[gym.Env], seed: int) -> BatchPolicy:
        raise ConfigError("unknown config key 'bogus'")


# A local Ray instance starts a dozen processes; beside other jobs it may not start in time.
RAY = pytest.param(0, "local", marks=pytest.mark.slow)


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("workers", "ray_address"), [(0, None), (1, None), RAY])
def test_a_policy_that_cannot_be_built_ends_the_evaluation(
    tmp_path: Path, workers: int, ray_address: str | None
) -> None:
    with pytest.raises(ConfigError, match="bogus"):
        evaluate(
            ENV_ID,
            UnbuildablePolicy(),
            episodes=2,
            seed=0,
            out=tmp_path / "x.jsonl",
            workers=workers,
            n_envs=1,
            env_kwargs={"marker_dir": str(tmp_path)},
            progress=False,
            ray_address=ray_address,
        )
    assert not (tmp_path / "x.jsonl").exists()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("workers", ["0", "1"])
def test_an_unknown_env_is_one_error_line_with_any_workers(tmp_path: Path, workers: str) -> None:
    args = ["evaluate", "--policy", "expert", "--env", "Nope-v0", "--episodes", "2"]
    args += ["--workers", workers, "--out", str(tmp_path / "x.jsonl"), "--quiet"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, result.output
    assert result.output.startswith("error: unknown env 'Nope-v0'")
    assert len(result.output.strip().splitlines()) == 1


@pytest.mark.timeout(60)
def test_an_env_that_cannot_be_built_ends_the_evaluation(tmp_path: Path) -> None:
    # The faulty env needs its marker_dir: gymnasium's TypeError, a user's --env-kwargs error.
    with pytest.raises(KeyError, match=r"--env-kwargs .*marker_dir"):
        evaluate(
            ENV_ID, ZeroPolicy(), episodes=2, seed=0, out=tmp_path / "x.jsonl", workers=1,
            n_envs=1, progress=False,
        )  # fmt: skip


@pytest.mark.timeout(120)
def test_the_issue_commands_end_with_one_error_line(toy_data: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"  # fitted on the env's own data: its spaces fit the env
    code, output = invoke(*FIT_DT, "--data", toy_data, "--out", run)
    assert code == 0, output
    evaluate_run = ["evaluate", "--run", run, "--env", "unrest/ToyDriving-v0", "--episodes", "2"]
    evaluate_run += ["--workers", "1", "--out", tmp_path / "x.jsonl", "--quiet"]
    code, output = invoke(*evaluate_run, "--set", "bogus=1")
    assert code == 2 and output.startswith("error: unknown config key 'bogus'"), output
    weights = run / "policy" / "policy.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    code, output = invoke(*evaluate_run)
    assert code == 2 and output.startswith("error: ") and "safetensors" in output, output
    assert len(output.strip().splitlines()) == 1

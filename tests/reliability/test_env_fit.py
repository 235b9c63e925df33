"""An env that does not fit the run (its observation or action space differs from the run's
data), env kwargs the env does not take, and a planner handed a wrong-sized or NaN
observation: refused before any episode, naming what was expected."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from tests.reliability.conftest import invoke
from unrest.methods import load_planner

DISCRETE_TOY = "unrest-test/DiscreteToy-v0"


class DiscreteToyEnv(gym.Env[np.ndarray, int]):
    """ToyDriving's observation size with Discrete actions: a Box run must not step it."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (6,), np.float32)
    action_space = gym.spaces.Discrete(3)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        return np.zeros(6, np.float32), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        return np.zeros(6, np.float32), 0.0, True, False, {"success": 0.0, "crash": 0.0}


if DISCRETE_TOY not in gym.registry:
    gym.register(DISCRETE_TOY, entry_point=DiscreteToyEnv)


def refused(code: int, output: str, *expected: str) -> None:
    lines = [line for line in output.splitlines() if not line.startswith("threads:")]
    assert code == 2, output
    assert len(lines) == 1 and lines[0].startswith("error: "), output
    assert all(part in lines[0] for part in expected), output


@pytest.mark.parametrize(
    ("env", "named"),
    [
        ("unrest/Gambling-v0", "Box(0.0, 1.0, (7,), float32)"),  # another observation size
        (DISCRETE_TOY, "Discrete(3)"),  # the same size, Discrete actions
    ],
)
def test_an_env_of_other_spaces_is_refused_before_any_episode(
    env: str, named: str, toy_run: Path, tmp_path: Path
) -> None:
    out = tmp_path / "e.jsonl"
    code, output = invoke(
        "evaluate", "--run", toy_run, "--env", env, "--episodes", 1, "--workers", 0,
        "--out", out, "--quiet",
    )  # fmt: skip
    refused(code, output, "fitted on observations Box(6,)", "Box(-1.0, 1.0, (1,)", named)
    assert list(tmp_path.iterdir()) == []


def test_the_planner_refuses_a_wrong_sized_or_nan_observation(toy_run: Path) -> None:
    planner = load_planner(toy_run)
    planner.reset()
    with pytest.raises(ValueError, match=r"expected shape \[1, 6\].*got \[1, 7\]"):
        planner.act(np.zeros(7, np.float32))
    with pytest.raises(ValueError, match="NaN or inf"):
        planner.act(np.full(6, np.nan, np.float32))
    action = planner.act(np.zeros(6, np.float32))
    assert np.isfinite(action).all()


def test_env_kwargs_the_env_does_not_take_are_one_line(tmp_path: Path) -> None:
    kwargs = '{"bogus": 1}'
    code, output = invoke(
        "evaluate", "--policy", "expert", "--env", "unrest/ToyDriving-v0", "--episodes", 1,
        "--workers", 0, "--env-kwargs", kwargs, "--out", tmp_path / "e.jsonl", "--quiet",
    )  # fmt: skip
    refused(code, output, "--env-kwargs", "bogus", "unrest/ToyDriving-v0")
    code, output = invoke(
        "collect", "--env", "unrest/ToyDriving-v0", "--episodes", 1, "--env-kwargs", kwargs,
        "--out", tmp_path / "d.npz", "--quiet",
    )  # fmt: skip
    refused(code, output, "--env-kwargs", "bogus")
    assert list(tmp_path.iterdir()) == []

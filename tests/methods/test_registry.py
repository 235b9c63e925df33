"""The method registry: every registered method fits and is driven through
``unrest.load_planner``, and a method registered from outside the package (a toy one, here)
fits, evaluates and loads through the CLI like a built-in one."""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import unrest
import unrest.envs
import unrest.methods.registry as registry_module
import unrest.pipeline.fit as fit_module
from unrest.cli import app
from unrest.config import TRAINED_MODELS, ConfigError, FitConfig, option, resolve_fit_config
from unrest.data.episode import EpisodeDataset
from unrest.evaluation.evaluate import evaluate, run_policy
from unrest.files import atomic_write_json, read_json
from unrest.methods import (
    FitContext,
    MethodEntry,
    Stage,
    method_entry,
    register,
    registered,
    unregister,
)
from unrest.pipeline.collect import expert_dataset
from unrest.pipeline.fit import fit

ENV = "unrest/ToyDriving-v0"
BUILT_IN = registered()  # at collection, before any test registers a method of its own


@pytest.fixture(scope="module")
def dataset() -> EpisodeDataset:
    return expert_dataset(ENV, 6, seed=0, progress=False)


def tiny(method: str) -> FitConfig:
    """The tiny preset at 5 optimiser steps per model, batches of 16."""
    steps = [
        f"{m}.train.{key}={value}"
        for m in TRAINED_MODELS
        for key, value in (("steps", 5), ("batch_size", 16), ("warmup_steps", 0))
    ]
    config = resolve_fit_config("tiny", assignments=[
        *steps, "predictor.network_steps=5", "segmentation.eps_quantile=0.9",
        "segmentation.horizon=10", "segmentation.min_uncertain=3",
    ], device="cpu")  # fmt: skip
    return replace(config, method=method)


def drive(planner: Any, steps: int = 4) -> None:
    """A few steps of the toy junction, each action inside the env's action space."""
    env = gym.make(ENV)
    try:
        obs, _ = env.reset(seed=3)
        planner.reset()
        reward = 0.0
        for _ in range(steps):
            action = planner.act(obs, reward)
            assert env.action_space.contains(np.asarray(action, dtype=np.float32))
            obs, reward, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    finally:
        env.close()


@pytest.mark.parametrize("method", BUILT_IN)
def test_load_planner_drives_every_method(
    method: str, dataset: EpisodeDataset, tmp_path: Path
) -> None:
    summaries = fit(tiny(method), dataset, tmp_path / "run", progress=False)
    assert tuple(summaries) == method_entry(method).stage_names
    drive(unrest.load_planner(tmp_path / "run"))


def test_the_registry_refuses_a_clash_and_an_unknown_name() -> None:
    entry = method_entry("marwil")
    with pytest.raises(ValueError, match="registered already"):
        register(entry)
    with pytest.raises(ValueError, match="another kind"):
        register(replace(entry, name="seed"))
    with pytest.raises(ValueError, match="another kind"):
        register(replace(entry, name="iql"), replace=True)  # MarwilConfig is not IQL's section
    with pytest.raises(ConfigError, match="unknown method 'ghost'"):
        method_entry("ghost")


# ---------------------------------------------------------------------------------------------
# A toy method from outside the package: the dataset's mean action, scaled.


@dataclass(frozen=True)
class ToyConfig:
    scale: float = option(1.0, "factor applied to the dataset's mean action", ge=0.0)


def fit_toy(ctx: FitContext) -> dict[str, Any]:
    actions = np.concatenate([ep.actions for ep in ctx.dataset.episodes])
    action = ctx.config.toy.scale * actions.mean(axis=0)  # type: ignore[attr-defined]
    atomic_write_json(ctx.stage_dir("mean") / "mean.json", {"action": action.tolist()})
    return {"n_actions": len(actions)}


class MeanActionPolicy:
    def __init__(self, action: np.ndarray, n_envs: int) -> None:
        self.action, self.n = action, n_envs
        self.info: dict[str, np.ndarray] = {}

    def reset(self, rows: np.ndarray | None = None, seeds: np.ndarray | None = None) -> None:
        pass

    def act(self, observations: np.ndarray, rewards: np.ndarray) -> np.ndarray:
        return np.repeat(self.action[None], self.n, axis=0)


def load_toy(
    run_dir: Path,
    config: FitConfig,
    n_envs: int,
    device: torch.device,
    overrides: Mapping[str, Any],
) -> MeanActionPolicy:
    action = np.asarray(read_json(run_dir / "mean" / "mean.json")["action"], np.float32)
    return MeanActionPolicy(action, n_envs)


@pytest.fixture
def toy_method() -> Iterator[MethodEntry]:
    entry = register(MethodEntry("toy", (Stage("mean", fit_toy, ("toy",)),), load_toy, ToyConfig))
    yield entry
    unregister("toy")


def invoke(*args: str | Path) -> tuple[int, str]:
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


def test_a_registered_toy_method_fits_evaluates_and_loads_through_the_cli(
    toy_method: MethodEntry, dataset: EpisodeDataset, tmp_path: Path
) -> None:
    data, run = tmp_path / "toy.npz", tmp_path / "run"
    code, output = invoke("collect", "--env", ENV, "--episodes", 3, "--out", data, "--quiet")
    assert code == 0, output
    fit_args = ("fit", "--data", data, "--out", run, "--method", "toy", "--quiet")
    code, output = invoke(*fit_args, "--set", "toy.scale=0.5")
    assert code == 0, output
    assert json.loads((run / "mean" / "config.json").read_text())["toy"] == {"scale": 0.5}
    assert json.loads((run / "run.json").read_text())["config"]["toy"] == {"scale": 0.5}
    out = tmp_path / "eval.jsonl"
    code, output = invoke(
        "evaluate", "--run", run, "--env", ENV, "--episodes", 2, "--seed", 5, "--out", out,
        "--n-envs", 2, "--quiet",
    )  # fmt: skip
    assert code == 0, output
    assert len(out.read_text().splitlines()) == 2
    planner = unrest.load_planner(run)
    drive(planner)
    saved = read_json(run / "mean" / "mean.json")["action"]
    assert np.allclose(planner.act(np.zeros(4, np.float32)), saved)
    # Its section is checked as a built-in one is, and a refit with another value is refused.
    code, output = invoke(*fit_args, "--set", "toy.nope=1")
    assert code == 2 and "unknown config key 'toy.nope'" in output
    code, output = invoke(*fit_args, "--set", "toy.scale=0.25")
    assert code == 2 and "different configuration" in output


def test_an_unregistered_method_is_refused_before_any_data_is_read(tmp_path: Path) -> None:
    code, output = invoke(
        "fit", "--data", tmp_path / "none.npz", "--out", tmp_path / "run", "--method", "toy"
    )
    assert code == 2 and "unknown method 'toy'" in output
    assert not (tmp_path / "run").exists()


def test_a_fit_packs_its_data_once_and_an_evaluation_checks_its_run_once(
    dataset: EpisodeDataset, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    counts = {"pack": 0, "check": 0}

    def counted(name: str, real: Any) -> Any:
        def call(*args: Any, **kwargs: Any) -> Any:
            counts[name] += 1
            return real(*args, **kwargs)

        return call

    monkeypatch.setattr(fit_module, "pack", counted("pack", fit_module.pack))
    fit(tiny("marwil"), dataset, tmp_path / "run", progress=False)
    assert counts["pack"] == 1  # checked before the lock and under it, packed once
    monkeypatch.setattr(
        registry_module, "check_documents", counted("check", registry_module.check_documents)
    )
    evaluate(ENV, run_policy(tmp_path / "run"), episodes=2, seed=0, out=tmp_path / "e.jsonl",
             n_envs=2, progress=False)  # fmt: skip
    assert counts["check"] == 1

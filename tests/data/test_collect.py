"""Rolling policies out into episodes, with tiny envs defined here (not unrest's own)."""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
import pytest

from tests.pipeline.test_cli import invoke
from unrest.data import (
    ActionSpec,
    DataError,
    EpisodeDataset,
    action_spec_from_space,
    collect_episodes,
    load_dataset,
    save_dataset,
    space_from_action_spec,
)


class WalkEnv(gym.Env[np.ndarray, np.ndarray]):
    """A noisy 1-D walk seen as (position, velocity): ends past |x| > 2, truncated at 12 steps."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        super().reset(seed=seed)
        self._x = float(self.np_random.uniform(-1, 1))
        self._v = 0.0
        self._t = 0
        return self._obs(), {}

    def step(self, action: np.ndarray) -> Any:
        self._v = 0.8 * self._v + 0.3 * float(action[0]) + 0.2 * float(self.np_random.normal())
        self._x += self._v
        self._t += 1
        terminated = abs(self._x) > 2
        truncated = self._t >= 12
        info = {"dist": abs(self._x), "success": truncated and not terminated}
        return self._obs(), -abs(self._x), terminated, truncated and not terminated, info

    def _obs(self) -> np.ndarray:
        return np.array([self._x, self._v], dtype=np.float32)


class PushEnv(gym.Env[np.ndarray, int]):
    """Discrete actions 0/1/2 push a counter; the episode ends at |counter| >= 3 or 8 steps."""

    observation_space = gym.spaces.Box(-10, 10, (1,), np.float32)
    action_space = gym.spaces.Discrete(3)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        super().reset(seed=seed)
        self._c, self._t = 0, 0
        return np.array([self._c], dtype=np.float32), {}

    def step(self, action: int) -> Any:
        self._c += int(action) - 1 + int(self.np_random.integers(-1, 2))
        self._t += 1
        terminated = abs(self._c) >= 3
        obs = np.array([self._c], dtype=np.float32)
        return obs, float(self._c), terminated, self._t >= 8 and not terminated, {}


class NoisyController:
    """Steers the walk back to 0 with seeded noise, so the policy seed matters."""

    def __init__(self, env: gym.Env, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        self._rng = np.random.default_rng(seed)

    def act(self, observation: np.ndarray) -> np.ndarray:
        push = -0.5 * observation[0] + 0.3 * self._rng.normal()
        return np.clip(np.array([push], dtype=np.float32), -1, 1)


class ActionSpaceSampler:
    """A random policy through env.action_space.sample(): seeded by the collector."""

    def __init__(self, env: gym.Env, seed: int) -> None:
        self._space = env.action_space

    def reset(self, seed: int | None = None) -> None:
        pass

    def act(self, observation: np.ndarray) -> Any:
        return self._space.sample()


def assert_identical(a: list[Any], b: list[Any]) -> None:
    assert len(a) == len(b)
    for ea, eb in zip(a, b, strict=True):
        for key in ("observations", "actions", "rewards", "terminations", "truncations"):
            xa, xb = getattr(ea, key), getattr(eb, key)
            assert xa.dtype == xb.dtype
            np.testing.assert_array_equal(xa, xb)
        assert ea.infos.keys() == eb.infos.keys()
        for key in ea.infos:
            np.testing.assert_array_equal(ea.infos[key], eb.infos[key])


def test_collect_box_episodes() -> None:
    episodes = collect_episodes(
        WalkEnv, NoisyController, 6, seed=3, info_keys=("dist", "success"), progress=False
    )
    assert len(episodes) == 6
    for ep in episodes:
        t = len(ep)
        assert 1 <= t <= 12
        assert ep.observations.shape == (t + 1, 2) and ep.observations.dtype == np.float32
        assert ep.actions.shape == (t, 1) and ep.actions.dtype == np.float32
        assert ep.rewards.shape == (t,) and ep.rewards.dtype == np.float32
        assert ep.terminations[-1] != ep.truncations[-1]
        assert not ep.terminations[:-1].any() and not ep.truncations[:-1].any()
        assert ep.infos["dist"].shape == (t,)
        np.testing.assert_allclose(ep.infos["dist"], np.abs(ep.observations[1:, 0]), rtol=1e-6)
        np.testing.assert_allclose(ep.rewards, -ep.infos["dist"], rtol=1e-6)
        assert ep.infos["success"][-1] == bool(ep.truncations[-1])
    # Different seeds give different data; the episode is fixed by seed + i alone.
    again = collect_episodes(
        WalkEnv, NoisyController, 6, seed=3, info_keys=("dist", "success"), progress=False
    )
    assert_identical(episodes, again)
    shifted = collect_episodes(
        WalkEnv, NoisyController, 2, seed=7, info_keys=("dist", "success"), progress=False
    )
    assert_identical(episodes[4:], shifted)
    other = collect_episodes(WalkEnv, NoisyController, 1, seed=100, progress=False)
    assert not np.array_equal(other[0].observations[0], episodes[0].observations[0])


def test_one_and_two_workers_give_identical_episodes() -> None:
    kwargs: dict[str, Any] = {
        "n_episodes": 5,
        "seed": 11,
        "info_keys": ("dist",),
        "progress": False,
    }
    serial = collect_episodes(WalkEnv, NoisyController, workers=1, **kwargs)
    parallel = collect_episodes(WalkEnv, NoisyController, workers=2, **kwargs)
    assert_identical(serial, parallel)


def test_discrete_episodes_and_action_space_sampling_are_seeded() -> None:
    episodes = collect_episodes(PushEnv, ActionSpaceSampler, 4, seed=0, progress=False)
    for ep in episodes:
        assert ep.actions.dtype == np.int64 and ep.actions.shape == (len(ep),)
        assert set(ep.actions.tolist()) <= {0, 1, 2}
    assert_identical(
        episodes, collect_episodes(PushEnv, ActionSpaceSampler, 4, seed=0, progress=False)
    )


def test_collected_episodes_round_trip(tmp_path: Path) -> None:
    episodes = collect_episodes(
        WalkEnv, NoisyController, 4, seed=5, info_keys=("dist",), progress=False
    )
    episodes = [ep for ep in episodes if len(ep) >= 2]
    dataset = EpisodeDataset(
        tuple(episodes), 2, action_spec_from_space(WalkEnv.action_space), "walk"
    )
    for target in ("walk.npz", "walk"):
        assert_identical(
            episodes, list(load_dataset(save_dataset(dataset, tmp_path / target)).episodes)
        )


def test_missing_info_key_names_it() -> None:
    with pytest.raises(KeyError, match="'lap'"):
        collect_episodes(WalkEnv, NoisyController, 1, seed=0, info_keys=("lap",), progress=False)


def test_bad_arguments() -> None:
    for kwargs in ({"n_episodes": 0, "seed": 0}, {"n_episodes": 1, "seed": -1}):
        with pytest.raises(ValueError):
            collect_episodes(WalkEnv, NoisyController, progress=False, **kwargs)
    with pytest.raises(ValueError):
        collect_episodes(WalkEnv, NoisyController, 1, 0, workers=0, progress=False)


def test_action_spec_from_space() -> None:
    box = action_spec_from_space(
        gym.spaces.Box(np.array([-1.0, 0.0]), np.array([1.0, 2.0]), dtype=np.float64)
    )
    assert box == ActionSpec(kind="box", dim=2, low=(-1.0, 0.0), high=(1.0, 2.0))
    assert action_spec_from_space(gym.spaces.Discrete(5)) == ActionSpec(kind="discrete", dim=1, n=5)
    for spec in (box, ActionSpec(kind="discrete", dim=1, n=5)):
        assert action_spec_from_space(space_from_action_spec(spec)) == spec
    for bad in (
        gym.spaces.Discrete(3, start=1),
        gym.spaces.Box(-1, 1, (2, 2)),
        gym.spaces.MultiBinary(3),
        gym.spaces.Dict({"a": gym.spaces.Discrete(2)}),
    ):
        with pytest.raises(DataError):
            action_spec_from_space(bad)


class PidEnv(WalkEnv):
    """WalkEnv reporting the process that steps it."""

    def step(self, action: np.ndarray) -> Any:
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated, truncated, {**info, "pid": os.getpid()}


def test_workers_are_processes() -> None:
    episodes = collect_episodes(
        PidEnv, NoisyController, 3, seed=0, workers=2, info_keys=("pid",), progress=False
    )
    assert os.getpid() not in {int(pid) for ep in episodes for pid in ep.infos["pid"]}


def test_unpicklable_factories_are_refused_for_workers() -> None:
    with pytest.raises(TypeError, match=r"functools\.partial"):
        collect_episodes(lambda: WalkEnv(), NoisyController, 2, seed=0, workers=2, progress=False)


def test_collected_minari_datasets_round_trip_through_minari(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A relative --out works, and Minari's own API lists, loads, recovers the env and reads
    the episodes of what `unrest collect` wrote."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "root"))
    env = "unrest/ToyDriving-v0"
    code, output = invoke("collect", "--env", env, "--episodes", 3, "--out", "data/x", "--quiet")
    assert code == 0, output
    assert load_dataset("data/x").n_episodes == 3
    code, output = invoke(
        "collect", "--env", env, "--episodes", 3, "--out", "root/unrest/toy-v0", "--quiet"
    )
    assert code == 0, output
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no namespace or misconfiguration warning
        assert "unrest/toy-v0" in minari.list_local_datasets()
        opened = minari.load_dataset("unrest/toy-v0")
    space = opened.observation_space
    assert isinstance(space, gym.spaces.Box)
    assert np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))
    recovered = opened.recover_environment()
    assert recovered.spec is not None and recovered.spec.id == env
    recovered.close()
    episodes = list(opened.iterate_episodes())
    assert len(episodes) == 3
    assert all(space.contains(e.observations[0]) for e in episodes)

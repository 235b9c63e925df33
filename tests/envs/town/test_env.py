"""Gymnasium contract, determinism and SUMO's lifetime of ``unrest/Town-v0``."""

from __future__ import annotations

import json

import gymnasium as gym
import libsumo
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import unrest.envs
from tests.envs.town.conftest import expert_rollout
from unrest.envs.town import make_expert
from unrest.envs.town.config import OBS_DIM, OBS_NAMES, TOWNS, WEATHERS
from unrest.envs.town.env import TownEnv

SHORT = (150.0, 250.0)


def test_check_env(make_env) -> None:
    env = make_env(town="grid", route_length=SHORT)
    check_env(env, skip_render_check=True)
    env.close()
    rendering = make_env(town="spider", render_mode="rgb_array", route_length=SHORT)
    check_env(rendering)


def test_registered_with_town_and_weather_kwargs() -> None:
    unrest.envs.register_all()
    env = gym.make("unrest/Town-v0", town="arterial", weather="WetSunset", route_length=SHORT)
    try:
        obs, info = env.reset(seed=1)
        assert obs.shape == (OBS_DIM,) == (37,)
        assert info["town"] == "arterial" and info["weather"] == "WetSunset"
        expert = unrest.envs.make_expert("unrest/Town-v0", env, seed=1)
        action = expert.act(obs)
        assert env.action_space.contains(action)
        _, _, _, _, step_info = env.step(action)
        assert step_info["revealed"] is False
        assert set(step_info["reward_terms"]) == {
            "speed",
            "position",
            "rotation",
            "action",
            "terminal",
        }
    finally:
        env.close()


def test_unknown_names_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown town"):
        TownEnv(town="Town03")
    with pytest.raises(ValueError, match="unknown weather"):
        TownEnv(weather="Fog")
    assert len(TOWNS) >= 5 and len(WEATHERS) == 6 and len(OBS_NAMES) == 37


def test_same_seed_same_episode(make_env) -> None:
    env = make_env(town="spider", weather="HardRainNoon", route_length=SHORT)
    a_obs, a_rew = expert_rollout(env, 7, 300)
    b_obs, b_rew = expert_rollout(env, 7, 300)
    np.testing.assert_array_equal(a_obs, b_obs)
    assert a_rew == b_rew
    c_obs, _ = expert_rollout(env, 8, 50)
    assert not np.array_equal(a_obs[: len(c_obs)], c_obs)
    env.close()
    fresh = make_env(town="spider", weather="HardRainNoon", route_length=SHORT)
    d_obs, d_rew = expert_rollout(fresh, 7, 300)
    np.testing.assert_array_equal(a_obs, d_obs)
    assert a_rew == d_rew


def test_sumo_closed_on_close_and_reopened(make_env) -> None:
    env = make_env(town="grid", route_length=SHORT)
    env.reset(seed=0)
    assert env.running and libsumo.isLoaded()
    env.close()
    assert not env.running and not libsumo.isLoaded()
    other = make_env(town="irregular", route_length=SHORT)
    other.reset(seed=0)  # the process's one simulation is free again
    assert other.running
    other.close()
    env.reset(seed=0)  # a closed env opens a new simulation on reset
    assert env.running


def test_second_env_in_one_process_takes_the_simulation_over(make_env) -> None:
    first = make_env(town="grid", route_length=SHORT)
    first.reset(seed=0)
    second = make_env(town="grid", route_length=SHORT)
    second.reset(seed=0)  # libsumo runs one simulation per process: the second takes it
    assert second.running and not first.running
    with pytest.raises(RuntimeError, match="one per"):
        first.step(first.action_space.sample())


def test_sumo_closed_on_exception(make_env, monkeypatch) -> None:
    env = make_env(town="grid", route_length=SHORT)
    env.reset(seed=0)

    def broken(vehicle_id: str) -> None:
        raise libsumo.TraCIException(f"simulated failure reading {vehicle_id}")

    monkeypatch.setattr(libsumo.vehicle, "getContextSubscriptionResults", broken)
    with pytest.raises(libsumo.TraCIException, match="simulated failure"):
        env.step(env.action_space.sample())
    assert not env.running and not libsumo.isLoaded()
    monkeypatch.undo()
    other = make_env(town="grid", route_length=SHORT)
    other.reset(seed=0)
    other.step(other.action_space.sample())
    assert other.running


def test_drivers_notice_the_ego_only_within_their_visibility(make_env) -> None:
    env = make_env(town="grid", weather="HardRainNoon")
    obs, _ = env.reset(seed=3)
    expert = make_expert(env, 3)
    checked = 0
    for _ in range(300):
        obs, *_ = env.step(expert.act(obs))
        st = env.ego.state
        for a in env.perception.vehicles:
            visibility = env._driver_visibility[env._vehicle_type[a.id]]
            # HardRainNoon scales the 10-30 m ranges by 0.7.
            assert 7.0 - 1e-6 <= visibility <= 21.0 + 1e-6
            far = np.hypot(a.x - st.x, a.y - st.y) > visibility
            ignored = libsumo.vehicle.getParameter(a.id, "junctionModel.ignoreIDs")
            assert ignored == ("ego" if far else "")
            checked += 1
    assert checked > 50, checked


def test_the_expert_evaluates_on_the_town_with_the_default_flags(tmp_path) -> None:
    # The town holds one SUMO simulation per process: the default --n-envs 8 must not trip it.
    from typer.testing import CliRunner

    from unrest.cli import app

    out = tmp_path / "x.jsonl"
    result = CliRunner().invoke(
        app, ["evaluate", "--policy", "expert", "--env", "unrest/Town-v0", "--episodes", "2",
              "--out", str(out), "--quiet"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    rows = [json.loads(line, parse_constant=_refuse) for line in out.read_text().splitlines()]
    assert len(rows) == 2
    for row in rows:  # who caused the infractions reaches the rows (strict JSON)
        assert set(row["infractions_by_others"]) == set(row["infractions"])
        assert row["caused_by_others"] == sum(row["infractions_by_others"].values())
        assert row["loss_cause"] in ("", "ego", "other")


def _refuse(constant: str) -> None:
    raise ValueError(f"not strict JSON: {constant}")

"""The ``traffic`` argument: the mild town exactly as released, the stochastic town's random
streams (``traffic_seed``), and who is blamed for an infraction (``hazards.blame``)."""

from __future__ import annotations

import hashlib

import libsumo
import numpy as np
import pytest

from tests.envs.town.conftest import (
    expert_rollout,
    pursuit,
    route_of,
    run_until_done,
    straight_route,
)
from unrest.envs.town.env import TownEnv
from unrest.evaluation.evaluate import EXPERT_SEED_OFFSET
from unrest.pipeline.benchmark import evaluation_seed

# Recorded from main before the stochastic town existed (commit 253f678): 400 autopilot steps,
# expert seeded as the env. The sha256 is of the stacked float32 observations.
MILD_REFERENCE = [
    (
        "grid",
        "WetNoon",
        5,
        330.1577143904175,
        "a286203280e13fb58403aeee63858e5682359d1547b4aeb050916e346e17d397",
    ),
    (
        "suburb",
        "WetSunset",
        11,
        264.68312799580247,
        "e58cd12bf523e36ee52002176c9b668f676be03c3fd95ef860b722656e534e02",
    ),
]


@pytest.mark.parametrize(("town", "weather", "seed", "ret", "digest"), MILD_REFERENCE)
def test_mild_reproduces_the_released_town(make_env, town, weather, seed, ret, digest) -> None:
    env = make_env(town=town, weather=weather, traffic="mild")
    observations, rewards = expert_rollout(env, seed, 400)
    assert len(rewards) == 400
    assert sum(rewards) == ret
    assert hashlib.sha256(observations.tobytes()).hexdigest() == digest


# The committed paper run's first evaluation episode of seed 2022 per scenario, as
# results/paper/eval/expert_autopilot/*/{WetNoon,SoftRainSunset}_seed_2022.jsonl hold it
# (env seed evaluation_seed(2022, 0), the autopilot seeded as the benchmark seeds it): a
# change meant to keep every draw (a speed-up) must keep the committed results.
STOCHASTIC_REFERENCE = [
    ("irregular", "WetNoon", 283, 241.12733969613697),  # ends in a collision others caused
    ("suburb", "SoftRainSunset", 451, 297.6014584955817),
]


@pytest.mark.parametrize(("town", "weather", "steps", "ret"), STOCHASTIC_REFERENCE)
def test_stochastic_reproduces_the_committed_run(make_env, town, weather, steps, ret) -> None:
    seed = evaluation_seed(2022, 0)
    env = make_env(town=town, weather=weather)
    _, rewards = expert_rollout(env, seed, 2000, expert_seed=seed + EXPERT_SEED_OFFSET)
    assert len(rewards) == steps
    assert sum(rewards) == ret


def test_unknown_traffic_and_bad_seeds_are_refused(make_env) -> None:
    with pytest.raises(ValueError, match="unknown traffic 'wild'; choices: stochastic, mild"):
        TownEnv(traffic="wild")
    mild = make_env(town="grid", traffic="mild", route_length=(150.0, 250.0))
    with pytest.raises(ValueError, match="traffic='stochastic'"):
        mild.reset(seed=0, options={"traffic_seed": 1})
    env = make_env(town="grid", route_length=(150.0, 250.0))
    with pytest.raises(ValueError, match="traffic_seed must be >= 0"):
        env.reset(seed=0, options={"traffic_seed": -1})


def _positions() -> dict[str, tuple[float, float]]:
    return {v: libsumo.vehicle.getPosition(v) for v in libsumo.vehicle.getIDList() if v != "ego"}


def test_traffic_seed_redraws_the_traffic_only(make_env) -> None:
    env = make_env(town="irregular", weather="WetNoon")
    action = np.array([0.0, 3.0], dtype=np.float32)  # the bicycle ignores the traffic

    def episode(**options: int) -> tuple:
        env.reset(seed=1_000_003, options=options)
        states = []
        for _ in range(30):
            env.step(action)
            states.append(env.ego.state)
        return route_of(env).edges, states, _positions(), env._driver_visibility[:5]

    default, zero, other = episode(), episode(traffic_seed=0), episode(traffic_seed=1)
    assert default == zero  # traffic_seed 0 is the default stream
    assert other[0] == default[0] and other[1] == default[1]  # same route, same ego noise
    assert other[2] != default[2] and other[3] != default[3]  # other drivers and types
    noisy = episode(ego_seed=1)
    assert noisy[0] == default[0] and noisy[1] != default[1]


def test_a_seeded_stochastic_episode_is_reproduced(make_env) -> None:
    env = make_env(town="suburb", weather="SoftRainSunset", route_length=(200.0, 300.0))
    a_obs, a_rew = expert_rollout(env, 1_000_011, 300, traffic_seed=2)
    b_obs, b_rew = expert_rollout(env, 1_000_011, 300, traffic_seed=2)
    np.testing.assert_array_equal(a_obs, b_obs)
    assert a_rew == b_rew
    assert env.sim.hazards is not None


def test_a_car_driving_into_the_standing_ego_is_blamed(make_env) -> None:
    env = make_env(town="grid")
    edges = straight_route("grid", "major")
    env.reset(seed=0, options={"route": edges, "traffic": False})
    lane = route_of(env).lanes[0]
    for _ in range(150):  # 8 m/s, then stand about 30 m into the lane
        front = env.perception.s + 2.25
        _, _, terminated, _, info = env.step(pursuit(env, 8.0 if front < 30.0 else 0.0))
        assert not terminated
        if front >= 30.0 and env.ego.state.speed == 0.0:
            break
    assert env.ego.state.speed == 0.0
    libsumo.route.add("r_rammer", edges)
    libsumo.vehicle.add("v_rammer", "r_rammer", departLane=lane.rsplit("_", 1)[1], departPos="6")
    libsumo.vehicle.setSpeedMode("v_rammer", 0)  # blind: keeps its speed into the ego
    libsumo.vehicle.setLaneChangeMode("v_rammer", 0)  # and keeps its lane
    libsumo.vehicle.setSpeed("v_rammer", 8.0)
    info = run_until_done(env, lambda: pursuit(env, 0.0), limit=200)
    assert info["events"] == ["collision_vehicle"] and info["causes"] == ["other"]
    assert info["cause_reasons"] == ["other:standing"]
    assert info["infractions_by_others"]["collision_vehicle"] == 1
    assert info["caused_by_others"] == 1 and info["loss_cause"] == "other"

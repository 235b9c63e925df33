"""A reset in the town already loaded restarts SUMO from a snapshot (``snapshot.py``) instead
of reloading the network: the episode must be the one a fresh env gives for the same seed."""

from __future__ import annotations

import itertools

import libsumo
import numpy as np
import pytest

from tests.envs.town.conftest import expert_rollout


@pytest.mark.parametrize(
    ("town", "traffic", "seed"), [("grid", "stochastic", 7), ("suburb", "mild", 3)]
)
def test_a_restart_replays_a_fresh_envs_episode(make_env, monkeypatch, town, traffic, seed):
    fresh = make_env(town=town, traffic=traffic)
    expected = expert_rollout(fresh, seed, 300)
    fresh.close()
    loads = []
    reload = libsumo.load
    monkeypatch.setattr(libsumo, "load", lambda args: loads.append(args) or reload(args))
    env = make_env(town=town, traffic=traffic)
    # Earlier episodes leave the simulation in all sorts of states: right after a reset, far
    # into an episode (vehicles changing lanes, pedestrians out) and with this very seed.
    env.reset(seed=seed)
    expert_rollout(env, seed + 1, 200)
    expert_rollout(env, seed, 50)
    observations, rewards = expert_rollout(env, seed, 300)
    assert not loads, "a reset in the loaded town reloaded the network"
    np.testing.assert_array_equal(observations, expected[0])
    assert rewards == expected[1]


def test_a_reset_into_another_town_loads_its_network(make_env) -> None:
    env = make_env(town="train")
    towns = []
    for seed in range(8):
        _, info = env.reset(seed=seed)
        towns.append(info["town"])
        assert set(env.map.edges) <= set(libsumo.edge.getIDList())
    assert len(set(towns)) > 1 and any(a == b for a, b in itertools.pairwise(towns))

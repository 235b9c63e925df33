"""Shared helpers of the town tests: scripted routes and a closing env fixture."""

from __future__ import annotations

import math
from collections.abc import Iterator

import libsumo  # a declared dependency (the `town` extra): a missing install must fail loudly
import numpy as np
import pytest

from unrest.envs.town import make_expert
from unrest.envs.town.config import RouteConfig
from unrest.envs.town.env import TownEnv
from unrest.envs.town.world import Route, load_map, route_from_edges

assert libsumo is not None


def straight_route(town: str, control: str, min_first: float = 60.0) -> list[str]:
    """The first two-edge route (edge ids in sorted order) that goes straight through a
    junction governed by ``control`` ("light", "stop", "yield", "major")."""
    town_map = load_map(town)
    for e in sorted(town_map.edges):
        first = town_map.lanes[town_map.edges[e][2][0]]
        if first.length < min_first:
            continue
        for lane in town_map.edges[e][2]:
            for c in town_map.connections.get(lane, ()):
                if c.direction != "s":
                    continue
                edges = [e, town_map.lanes[c.to_lane].edge]
                try:
                    route = route_from_edges(town_map, edges, RouteConfig())
                except ValueError:
                    continue
                if route.stops and route.stops[0].control == control:
                    return edges
    raise LookupError(f"no straight {control} junction in {town}")


def pursuit(env: TownEnv, speed: float) -> np.ndarray:
    """A scripted ego: follows the route at a fixed target speed, blind to everything."""
    route, st, p = env.route, env.ego.state, env.perception
    assert route is not None
    i = min(len(route.xs) - 1, p.index + 6)
    alpha = math.atan2(route.ys[i] - st.y, route.xs[i] - st.x) - st.yaw
    alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
    return np.array([alpha, speed], dtype=np.float32)


def run_until_done(env: TownEnv, policy, limit: int = 3000) -> dict:
    for _ in range(limit):
        _, _, terminated, truncated, info = env.step(policy())
        if terminated or truncated:
            return info
    raise AssertionError("episode did not end")


def route_of(env: TownEnv) -> Route:
    assert env.route is not None
    return env.route


@pytest.fixture
def make_env() -> Iterator:
    envs: list[TownEnv] = []

    def factory(**kwargs) -> TownEnv:
        env = TownEnv(**kwargs)
        envs.append(env)
        return env

    yield factory
    for env in envs:
        env.close()


def expert_rollout(
    env: TownEnv, seed: int, steps: int, expert_seed: int | None = None, **options: int
) -> tuple[np.ndarray, list[float]]:
    """The autopilot of ``expert_seed`` (default: ``seed``) driving ``env`` (reset with ``seed``
    and ``options``) for up to ``steps`` steps: the observations [T + 1, 37] and the rewards."""
    obs, _ = env.reset(seed=seed, options=options or None)
    expert = make_expert(env, seed if expert_seed is None else expert_seed)
    observations, rewards = [obs], []
    for _ in range(steps):
        obs, r, terminated, truncated, _ = env.step(expert.act(obs))
        observations.append(obs)
        rewards.append(r)
        if terminated or truncated:
            break
    return np.stack(observations), rewards

"""The autopilot completes most routes of a short smoke set with traffic (the mild town: its
competence, not the stochastic town's luck; ``scripts/town_calibration.py`` measures that)."""

from __future__ import annotations

import pytest

from unrest.envs.town import make_expert

EPISODES = 6


@pytest.mark.parametrize("town", ["grid", "spider"])
def test_expert_completes_most_short_routes(make_env, town: str) -> None:
    env = make_env(town=town, weather="WetNoon", route_length=(150.0, 300.0), traffic="mild")
    expert = make_expert(env, seed=0)
    results = []
    for seed in range(EPISODES):
        obs, _ = env.reset(seed=seed)
        expert.reset(seed)
        while True:
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
            if terminated or truncated:
                break
        results.append(info)
    successes = sum(r["success"] for r in results)
    assert successes >= 2 * EPISODES // 3, [r["termination"] for r in results]
    mean_score = sum(r["driving_score"] for r in results) / EPISODES
    assert mean_score >= 60.0


@pytest.mark.slow
@pytest.mark.parametrize("town", ["grid", "irregular", "arterial", "spider"])
def test_expert_driving_score_on_training_towns(make_env, town: str) -> None:
    """The issue's target (driving score >= 70 on the training towns), on full-length routes."""
    env = make_env(town=town, weather="train", traffic="mild")
    expert = make_expert(env, seed=0)
    scores = []
    for seed in range(4):
        obs, _ = env.reset(seed=100 + seed)
        expert.reset(seed)
        while True:
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
            if terminated or truncated:
                break
        scores.append(info["driving_score"])
    assert sum(scores) / len(scores) >= 70.0, scores


def test_expert_actions_lie_in_the_action_space(make_env) -> None:
    env = make_env(town="spider", route_length=(150.0, 300.0))
    expert = make_expert(env, seed=0)
    obs, _ = env.reset(seed=0)
    for _ in range(300):
        action = expert.act(obs)
        assert env.action_space.contains(action), action
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break

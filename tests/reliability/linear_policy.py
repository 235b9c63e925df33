"""A picklable policy recipe whose rows are computed one at a time (so its actions do not
depend on the batch size, as a batched network's last bits do) and depend on the observation,
so that an env that is stepped wrongly shows in the results."""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np


class _Linear:
    def __init__(self, space: gym.spaces.Box) -> None:
        self.low, self.high = space.low, space.high
        self.info: dict[str, np.ndarray] = {}

    def reset(self, rows: np.ndarray | None = None, seeds: np.ndarray | None = None) -> None:
        pass

    def act(self, observations: np.ndarray, rewards: np.ndarray) -> np.ndarray:
        mid, half = (self.high + self.low) / 2, (self.high - self.low) / 2
        rows = [mid + half * np.tanh(o[: mid.size] - o[-mid.size :]) for o in observations]
        return np.stack(rows).astype(np.float32)


class LinearPolicy:
    def __call__(self, env_id: str, envs: Sequence[gym.Env], seed: int) -> _Linear:
        return _Linear(envs[0].action_space)

"""A tiny env that fails on purpose, by episode seed, for the evaluation-fault tests.

Registered as ``tests.reliability.faulty_env:unrest-test/Faulty-v0`` so that worker processes
import it through gymnasium's ``module:id`` form. ``marker_dir`` records first attempts, so
that a fault can strike once and spare the retry.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

RAISES_ALWAYS, HANGS_ONCE, DIES_ONCE = 3, 5, 6  # episode seeds


class FaultyEnv(gym.Env[np.ndarray, np.ndarray]):
    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, marker_dir: str) -> None:
        self.marker_dir = Path(marker_dir)
        self.seed_value, self.t = -1, 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.seed_value, self.t = int(seed or 0), 0
        return np.zeros(2, np.float32), {}

    def _first_attempt(self) -> bool:
        marker = self.marker_dir / f"attempted_{self.seed_value}"
        first = not marker.exists()
        marker.touch()
        return first

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.t += 1
        if self.t == 2:
            if self.seed_value == RAISES_ALWAYS:
                raise RuntimeError(f"scripted failure in episode seed {self.seed_value}")
            if self.seed_value == HANGS_ONCE and self._first_attempt():
                time.sleep(3600)
            if self.seed_value == DIES_ONCE and self._first_attempt():
                # As a SUMO simulation killed under libsumo takes its process with it.
                os.kill(os.getpid(), signal.SIGKILL)
        done = self.t >= 4
        info = {"success": done, "crash": False} if done else {}
        return np.full(2, 0.1 * self.t, np.float32), 1.0, done, False, info


gym.register(id="unrest-test/Faulty-v0", entry_point=FaultyEnv)


class _Zero:
    def __init__(self, n: int) -> None:
        self.n = n
        self.info: dict[str, np.ndarray] = {}

    def reset(self, rows: np.ndarray | None = None, seeds: np.ndarray | None = None) -> None:
        pass

    def act(self, observations: np.ndarray, rewards: np.ndarray) -> np.ndarray:
        if observations.shape != (self.n, 2) or rewards.shape != (self.n,):
            raise ValueError(f"a policy for {self.n} envs got {observations.shape} observations")
        return np.zeros((self.n, 1), np.float32)


class ZeroPolicy:
    """A picklable policy recipe: always action 0."""

    def __call__(self, env_id: str, envs: Sequence[gym.Env], seed: int) -> _Zero:
        return _Zero(len(envs))

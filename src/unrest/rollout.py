"""What acts in an environment: the policy protocols every rollout drives.

* ``Policy``: one env's policy, reset at the start of each episode (an env's expert, a
  behaviour policy collecting a dataset);
* ``BatchPolicy``: N envs' policy stepped in lockstep, one batched call per step (the planner,
  the baselines, the experts of an evaluation).

A ground-floor module (numpy only), so that the envs, the collection, the baselines, the
planner and the evaluation share one definition without importing each other.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np


class Policy(Protocol):
    """A behaviour policy: ``reset`` at the start of an episode, then ``act`` every step."""

    def reset(self, seed: int | None = None) -> None: ...

    def act(self, observation: np.ndarray) -> Any: ...


class BatchPolicy(Protocol):
    """N rows acting at once: ``reset(rows, seeds)`` starts episodes, then every step
    ``act(observations [N, obs_dim], rewards [N])`` returns the actions of all rows, ``[N,
    act_dim]`` floats or ``[N]`` ints; ``info`` holds per-row arrays ``[N]`` of the last step
    (the planner's u, h, targets; empty for most policies)."""

    info: dict[str, np.ndarray]

    def reset(self, rows: np.ndarray | None = None, seeds: np.ndarray | None = None) -> None:
        """Start new episodes in ``rows`` (all by default); ``seeds`` [len(rows)] are their env
        seeds, for a policy that draws random numbers per episode."""
        ...

    def act(self, observations: np.ndarray, rewards: np.ndarray) -> np.ndarray: ...

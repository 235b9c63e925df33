"""What acts in an environment, and the one loop that steps it.

* ``Policy``: one env's policy, reset at the start of each episode (an env's expert, a
  behaviour policy collecting a dataset);
* ``BatchPolicy``: N envs' policy stepped in lockstep, one batched call per step (the planner,
  the baselines, the experts of an evaluation);
* ``EpisodePolicies``: a ``Policy`` per row, built afresh for each episode, as a
  ``BatchPolicy``;
* ``lockstep``: the rollout loop of the collection, the evaluation, the diagnostics and the
  report's figures. Episode ``i`` resets its env and its policy row with seed ``seed + i``,
  whichever row runs it, so an episode depends on its index alone.

A ground-floor module (gymnasium and numpy only), so that the envs, the collection, the
baselines, the planner and the evaluation share one definition without importing each other.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium as gym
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


class EpisodePolicies:
    """One ``Policy`` per row as a ``BatchPolicy``: ``make(env, seed)`` builds a row's policy
    afresh for every episode and it is reset with the same seed, ``policy_seed(env seed)``, so
    that nothing carries over from the episodes that row ran before."""

    def __init__(
        self,
        envs: Sequence[gym.Env],
        make: Callable[[gym.Env, int], Policy],
        policy_seed: Callable[[int], int],
    ) -> None:
        self.envs, self.make, self.policy_seed = envs, make, policy_seed
        self.policies: list[Policy | None] = [None] * len(envs)
        self.info: dict[str, np.ndarray] = {}

    def reset(self, rows: np.ndarray | None = None, seeds: np.ndarray | None = None) -> None:
        if seeds is None:
            raise ValueError("EpisodePolicies seeds every episode: reset needs its env seeds")
        rows = np.arange(len(self.envs)) if rows is None else np.asarray(rows)
        for row, env_seed in zip(rows, seeds, strict=True):
            seed = self.policy_seed(int(env_seed))
            policy = self.make(self.envs[int(row)], seed)
            policy.reset(seed=seed)
            self.policies[row] = policy

    def act(self, observations: np.ndarray, rewards: np.ndarray) -> np.ndarray:
        """Every row's action, stacked: ``[N, act_dim]`` or ``[N]``. A row that ran out of
        episodes acts on its last observation and a row that never started one repeats another
        row's action: neither is stepped, the batch only needs a value there."""
        actions = [
            None if p is None else np.asarray(p.act(o))
            for p, o in zip(self.policies, observations, strict=True)
        ]
        fill = next(a for a in actions if a is not None)
        return np.stack([fill if a is None else a for a in actions])


@dataclass(frozen=True, eq=False)
class Step:
    """One step of one row: the observation acted on, the action, and what the env returned."""

    episode: int
    t: int  # the step's index in its episode, from 0
    observation: np.ndarray  # [obs_dim] float32, s_t as the policy saw it
    action: Any  # a_t as the env received it (an int for a discrete action)
    reward: float
    terminated: bool
    truncated: bool
    next_observation: Any  # s_{t+1} as the env returned it
    info: dict[str, Any]  # the env's info of this step
    policy_info: dict[str, Any]  # the policy's info for this row, as Python scalars

    @property
    def last(self) -> bool:
        return self.terminated or self.truncated


def lockstep(
    envs: Sequence[gym.Env],
    policy: BatchPolicy,
    episodes: Iterable[int],
    seed: int,
    on_step: Callable[[Step], None],
    on_start: Callable[[int], None] | None = None,
) -> None:
    """Run ``episodes`` (indices) over ``envs`` in lockstep, one ``policy.act`` per step.

    A row whose episode ends starts the next one at once: ``on_start(i)`` first (an executor
    attributes a crash in the reset to episode ``i``), then its env and its policy row are
    reset with seed ``seed + i``. ``on_step`` sees every step of every row, in row order. An
    env with ``step_async`` / ``step_wait`` (an env process) is sent its action before any row
    is waited on.
    """
    n = len(envs)
    queue = list(episodes)
    episode = [-1] * n  # the episode each row runs; -1 once the queue is empty
    t = [0] * n
    obs: list[Any] = [None] * n
    rewards = np.zeros(n)

    def start(row: int) -> None:
        if not queue:
            episode[row] = -1
            return
        i = queue.pop(0)
        if on_start is not None:
            on_start(i)
        episode[row], t[row] = i, 0
        obs[row], _ = envs[row].reset(seed=seed + i)
        rewards[row] = 0.0
        policy.reset(rows=np.array([row]), seeds=np.array([seed + i]))

    for row in range(n):
        start(row)
    template = next((o for o in obs if o is not None), None)
    while any(e >= 0 for e in episode):
        batch = np.stack(
            [np.asarray(o if o is not None else template, dtype=np.float32) for o in obs]
        )  # [N, obs_dim]; a row that never started repeats another's observation
        actions = policy.act(batch, rewards)
        info = policy.info
        live = [row for row in range(n) if episode[row] >= 0]
        sent: dict[int, Any] = {}
        for row in live:
            action = actions[row]
            if np.ndim(action) == 0:
                action = action.item()  # a discrete action as a Python int
            sent[row] = action
            # An env in a process of its own is sent its action now and answers below, so
            # that all the rows' env processes step at the same time.
            step_async = getattr(envs[row], "step_async", None)
            if step_async is not None:
                step_async(action)
        for row in live:
            step_wait = getattr(envs[row], "step_wait", None)
            result = step_wait() if step_wait is not None else envs[row].step(sent[row])
            obs[row], reward, terminated, truncated, env_info = result
            on_step(
                Step(
                    episode=episode[row],
                    t=t[row],
                    observation=batch[row],
                    action=sent[row],
                    reward=float(reward),
                    terminated=bool(terminated),
                    truncated=bool(truncated),
                    next_observation=obs[row],
                    info=env_info,
                    policy_info={k: np.asarray(v)[row].item() for k, v in info.items()},
                )
            )
            t[row] += 1
            rewards[row] = float(reward)
            if terminated or truncated:
                start(row)

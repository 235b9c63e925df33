"""Settings of ``unrest make-dataset``: D4RL's recipe of the Gym-MuJoCo datasets (Fu, Kumar,
Nachum, Tucker and Levine, "D4RL: Datasets for Deep Data-Driven Reinforcement Learning", 2020,
Sec. 5 and App. C, https://arxiv.org/abs/2004.07219). On the ground floor, so that the CLI's
help needs neither gymnasium nor stable-baselines3: each flag takes its default, range and
help from a field here. The defaults are the recipe's sizes; a run with smaller ones says so
in its summary (``RECIPE``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from unrest.config.options import merge, option

KINDS = ("medium", "medium-replay", "medium-expert")
"""D4RL's datasets made by SAC: "medium" rolls out a policy stopped at about a third of the
expert's score, "medium-replay" is that training's replay buffer, "medium-expert" the medium
rollouts plus as many of an expert's."""

# D4RL's sizes: 1M transitions of rollouts per policy (medium-expert: 1M + 1M), and an expert
# trained to completion, which takes SAC about 1M steps on these envs (Haarnoja et al. 2018).
RECIPE = {"transitions": 1_000_000, "expert_steps": 1_000_000}


@dataclass(frozen=True)
class LocomotionDataConfig:
    """How the SAC policies are trained and how many transitions they are rolled out for."""

    sac_steps: int = option(
        1_000_000,
        "most env steps of the medium policy's SAC training; it stops earlier, at the first "
        "evaluation that reaches --target-score (D4RL's early stop)",
        ge=1,
    )
    target_score: float = option(
        33.3,
        "the medium policy's target: D4RL's normalized score (0 random, 100 D4RL's expert) of "
        "its evaluation, by default about a third of the expert's",
        gt=0.0,
    )
    eval_every: int = option(
        10_000, "SAC steps between two evaluations of the policy in training", ge=1
    )
    eval_episodes: int = option(
        5, "episodes per evaluation (the policy samples its actions, as in the rollouts)", ge=1
    )
    expert_steps: int = option(
        1_000_000,
        "SAC steps of the expert's training (medium-expert only; no early stop)",
        ge=1,
    )
    transitions: int = option(
        1_000_000,
        "transitions rolled out per policy (medium-expert: this many of each); the last "
        "episode is cut there, truncated",
        ge=1,
    )
    learning_starts: int = option(
        10_000,
        "SAC's first steps, uniform random actions before any update (rl-baselines3-zoo's "
        "value for these envs); part of the replay buffer",
        ge=0,
    )

    @staticmethod
    def of(**values: Any) -> LocomotionDataConfig:
        """A config from keyword values, coerced and range-checked as any config is."""
        return merge(LocomotionDataConfig(), values)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def shortfalls(self, kind: str) -> list[str]:
        """Where these settings make ``kind`` smaller than D4RL's recipe, one sentence each."""
        notes = []
        # medium-replay is the training's buffer, as large as the training went.
        if kind != "medium-replay" and self.transitions < RECIPE["transitions"]:
            notes.append(
                f"{self.transitions:,} transitions per policy, not D4RL's {RECIPE['transitions']:,}"
            )
        if kind == "medium-expert" and self.expert_steps < RECIPE["expert_steps"]:
            notes.append(
                f"the expert trained {self.expert_steps:,} SAC steps, not the "
                f"{RECIPE['expert_steps']:,} of a training to completion"
            )
        return notes

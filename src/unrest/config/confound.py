"""Settings of the data check, ``unrest info --confound`` (``unrest.evaluation.confound``).
On the ground floor, so that the CLI's help needs neither numpy nor scipy: each flag takes
its default, range and help from the field here."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from unrest.config.options import merge, option


@dataclass(frozen=True)
class ConfoundConfig:
    """How the data check fits its residuals given the state."""

    horizon: int = option(100, "steps of the h-step return (the sum of the next h rewards)", ge=1)
    folds: int = option(
        5,
        "cross-fitting folds, split by episode: a step's residual is fitted on the other folds' "
        "episodes only, never on its own episode's steps",
        ge=2,
    )
    neighbours: int = option(20, "k of the kNN regressions on the normalised state", ge=1)
    top_share: float = option(
        0.1,
        "share of a context's steps, those of the highest return residuals, whose mean action "
        "residual is the high-return shift",
        gt=0.0,
        le=0.5,
    )
    max_steps: int = option(
        50_000,
        "read whole episodes drawn at random until this many steps (0: every step): the kNN "
        "regressions grow with the square of the steps read",
        ge=0,
    )
    seed: int = option(0, "which episodes are drawn, and which fold each lands in", ge=0)

    @staticmethod
    def of(**values: Any) -> ConfoundConfig:
        """A config from keyword values, coerced and range-checked as any config is."""
        return merge(ConfoundConfig(), values)

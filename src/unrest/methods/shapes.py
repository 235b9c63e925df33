"""The shapes of stage and loader the methods of ``unrest.baselines`` share: a stage that trains
a method's own models, one that labels every step for the decision model after it (ESPER, ACT),
the loader of a policy saved in one stage's directory, and the entries they make up."""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from unrest.baselines import fit_baseline, load_baseline_policy
from unrest.config import FitConfig
from unrest.methods.context import FitContext
from unrest.methods.registry import MethodEntry, Stage
from unrest.rollout import BatchPolicy
from unrest.runs import read_data_document, save_npz


@dataclass(frozen=True)
class TrainedStage:
    """A stage that trains a method's own models into ``RUN/stage``: ``fit(dataset, packed,
    the method's config section, directory, *, seed, device, progress)`` returns its
    summary."""

    stage: str
    section: str
    fit: Callable[..., dict[str, Any]]

    def __call__(self, ctx: FitContext) -> dict[str, Any]:
        return self.fit(
            ctx.dataset,
            ctx.packed,
            getattr(ctx.config, self.section),
            ctx.stage_dir(self.stage),
            seed=ctx.config.seed,
            device=ctx.device,
            progress=ctx.progress,
        )


@dataclass(frozen=True)
class LabelStage:
    """A stage that labels every step for the decision model trained after it (ESPER's
    expected returns, ACT's advantages): ``fit`` as ``TrainedStage``'s, returning its summary
    and the per-step arrays, which go to ``RUN/stage/labels.npz``."""

    stage: str
    section: str
    fit: Callable[..., tuple[dict[str, Any], dict[str, np.ndarray]]]

    def __call__(self, ctx: FitContext) -> dict[str, Any]:
        directory = ctx.stage_dir(self.stage)
        summary, arrays = self.fit(
            ctx.dataset,
            ctx.packed,
            getattr(ctx.config, self.section),
            directory,
            seed=ctx.config.seed,
            device=ctx.device,
            progress=ctx.progress,
        )
        save_npz(directory / "labels.npz", arrays)
        return summary


@dataclass(frozen=True)
class StagePolicy:
    """The loader of a policy saved in one stage's directory: ``load(RUN/stage, norm, action
    spec, n_envs, device, **overrides)``. ``settings`` False: the policy has none, and the
    overrides an evaluation passes every method (``deterministic``) are not its to refuse."""

    stage: str
    load: Callable[..., BatchPolicy]
    settings: bool = True

    def __call__(
        self,
        run_dir: Path,
        config: FitConfig,
        n_envs: int,
        device: torch.device,
        overrides: Mapping[str, Any],
    ) -> BatchPolicy:
        _, norm, spec = read_data_document(run_dir)
        given = dict(overrides) if self.settings else {}
        return self.load(run_dir / self.stage, norm, spec, n_envs, device, **given)


def baseline_entry(method: str, config: type) -> MethodEntry:
    """A transition-based baseline of ``unrest.baselines`` (MARWIL, IQL, CQL): one stage,
    ``baseline``, and its deterministic policy."""
    return MethodEntry(
        method,
        (
            Stage(
                "baseline",
                TrainedStage("baseline", method, functools.partial(fit_baseline, method)),
                (method,),
                train=lambda c: getattr(c, method).train,
            ),
        ),
        StagePolicy("baseline", functools.partial(load_baseline_policy, method), settings=False),
        config,
    )


def trained_entry(
    method: str, config: type, fit: Callable[..., dict[str, Any]], load: Callable[..., Any]
) -> MethodEntry:
    """A method of one stage named after it, which trains its models and acts with them."""
    return MethodEntry(
        method,
        (
            Stage(
                method,
                TrainedStage(method, method, fit),
                (method,),
                train=lambda c: getattr(c, method).train,
            ),
        ),
        StagePolicy(method, load),
        config,
    )

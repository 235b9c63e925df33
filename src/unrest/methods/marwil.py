"""MARWIL's entry, the worked example of a method's one home (docs/extending.md).

Everything ``unrest fit``, ``unrest evaluate`` and ``unrest.load_planner`` know of MARWIL is
here: its one stage (``baseline``: the model of ``unrest.baselines.marwil`` trained on the
dataset's transitions), which part of the configuration that stage depends on (the ``marwil``
section, ``--set marwil.beta=...``), the ``TrainConfig`` the training plan counts, and the
loader of its policy. Its config class is ``MarwilConfig`` (``unrest.config.baselines``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from unrest.baselines import fit_baseline, load_baseline_policy
from unrest.baselines.common import BaselinePolicy
from unrest.config import FitConfig, MarwilConfig
from unrest.methods.context import FitContext
from unrest.methods.registry import MethodEntry, Stage, register
from unrest.runs import read_data_document


def stage_marwil(ctx: FitContext) -> dict[str, Any]:
    """Train MARWIL's policy and value net into ``RUN/baseline`` (resuming its checkpoint)."""
    return fit_baseline(
        "marwil",
        ctx.dataset,
        ctx.packed,
        ctx.config.marwil,
        ctx.stage_dir("baseline"),
        seed=ctx.config.seed,
        device=ctx.device,
        progress=ctx.progress,
    )


def load_marwil(
    run_dir: Path,
    config: FitConfig,
    n_envs: int,
    device: torch.device,
    overrides: Mapping[str, Any],
) -> BaselinePolicy:
    """MARWIL's deterministic policy; it has no settings, so ``overrides`` (an evaluation's
    ``deterministic``, given to every method) change nothing."""
    _, norm, spec = read_data_document(run_dir)
    return load_baseline_policy("marwil", run_dir / "baseline", norm, spec, n_envs, device)


MARWIL = register(
    MethodEntry(
        name="marwil",
        stages=(
            Stage("baseline", stage_marwil, sections=("marwil",), train=lambda c: c.marwil.train),
        ),
        load=load_marwil,
        config=MarwilConfig,
    )
)

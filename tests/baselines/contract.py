"""The baselines' contract, shared by every method's tests: one update moves every trainable
parameter, training resumes exactly, and each method's config documents and round-trips every
field (``test_contract.py`` runs that part for all of them)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch

from unrest.config import TrainConfig
from unrest.engine.trainer import LossFn, train


def unchanged_after_one_update(
    tmp_path: Path,
    module: torch.nn.Module,
    loss_fn: LossFn,
    config: TrainConfig,
    n_samples: int,
    name: str,
) -> list[str]:
    """The trainable parameters of ``module`` that one optimiser step (seed 0) left as they
    were: a parameter no loss reaches, or one the optimiser is not given."""
    before = {k: v.detach().clone() for k, v in module.named_parameters() if v.requires_grad}
    train(module, loss_fn, config, n_samples=n_samples, work_dir=tmp_path, name=name, seed=0,
          progress=False)  # fmt: skip
    return [k for k, v in module.named_parameters() if k in before and torch.equal(v, before[k])]


def straight_and_resumed(
    tmp_path: Path,
    build: Callable[[], tuple[torch.nn.Module, LossFn]],
    config: TrainConfig,
    name: str,
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """The state dicts of ``build()``'s module trained straight through, and trained again
    stopped after 3 steps and resumed from its checkpoint (seed 3, 60 samples)."""

    def run(work: Path, stop_after: int | None) -> torch.nn.Module:
        model, loss_fn = build()
        train(model, loss_fn, config, n_samples=60, work_dir=work, name=name, seed=3,
              progress=False, stop_after=stop_after)  # fmt: skip
        return model

    straight = run(tmp_path / "a", None)
    run(tmp_path / "b", 3)
    return straight.state_dict(), run(tmp_path / "b", None).state_dict()


def assert_resume_is_bit_identical(
    tmp_path: Path,
    build: Callable[[], tuple[torch.nn.Module, LossFn]],
    config: TrainConfig,
    name: str,
) -> None:
    straight, resumed = straight_and_resumed(tmp_path, build, config, name)
    for key, value in straight.items():
        assert torch.equal(value, resumed[key]), key

"""What every stage reads: the config, the run directory, the dataset and its packed form."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from unrest.config import FitConfig, to_dict
from unrest.data.episode import EpisodeDataset
from unrest.data.windows import PackedDataset


@dataclass
class FitContext:
    config: FitConfig
    run_dir: Path
    dataset: EpisodeDataset
    packed: PackedDataset
    device: torch.device
    progress: bool = True

    def stage_dir(self, stage: str) -> Path:
        return self.run_dir / stage


# ---------------------------------------------------------------------------------------------


def model_extra(ctx: FitContext) -> dict[str, Any]:
    """Saved beside every model's spec, so that a checkpoint is self-describing."""
    return {
        "norm": ctx.packed.norm.to_json(),
        "action_spec": ctx.dataset.action_spec.to_json(),
        "config": to_dict(ctx.config),
    }

"""Training batches for each model, drawn from a packed dataset with a given generator."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from unrest.data.windows import PackedDataset, WindowIndex, gather, window_index
from unrest.engine.distributed import shard


@dataclass(frozen=True)
class StepLabels:
    """Per-step training labels over the flat index, beyond what ``PackedDataset`` holds."""

    discounted_return: np.ndarray  # [N] R_t with the return models' discount
    global_return: np.ndarray  # [N] R_t, discount 1 (DT's condition)
    global_condition: np.ndarray  # [N] what UNREST's global-return one-hot encodes
    span: np.ndarray | None = None  # [N] int64 h_t, 0 in uncertain parts
    truncated_return: np.ndarray | None = None  # [N] R^h_t
    step_weight: np.ndarray | None = None  # [N] loss weight of each step (variants)


def random_windows(
    packed: PackedDataset, rng: np.random.Generator, batch: int, context: int
) -> WindowIndex:
    starts = rng.integers(0, packed.n_steps, size=batch)
    return window_index(packed, starts, context)


def shard_windows(w: WindowIndex) -> WindowIndex:
    """This rank's block of a batch's windows (all of them in one process). The loss still
    divides by the whole batch's weight, which the caller reads off ``w`` before."""
    return WindowIndex(index=shard(w.index), mask=shard(w.mask))


def to_tensor(x: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x)).to(device)


def window_tensors(
    packed: PackedDataset, w: WindowIndex, device: torch.device
) -> dict[str, torch.Tensor]:
    return {
        "states": to_tensor(gather(packed.states, w), device),  # [B, L, obs_dim]
        "actions": to_tensor(gather(packed.actions, w), device),  # [B, L, act_dim]
        "mask": to_tensor(w.mask.astype(np.float32), device),  # [B, L]
    }


def truncated_targets(packed: PackedDataset, index: np.ndarray, spans: np.ndarray) -> np.ndarray:
    """Sum of the next ``spans`` rewards from each flat ``index``, cut at its episode's end."""
    cumsum = np.concatenate([[0.0], np.cumsum(packed.rewards, dtype=np.float64)])
    end = np.minimum(index + spans, packed.episode_end[index])
    return cumsum[end] - cumsum[index]

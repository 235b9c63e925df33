"""Running a trained module: the device it runs on and the eval-mode, no-autograd guard.

Apart from the training loop, so that the code that only infers (the planner, the uncertainty
labelling and predictors, the baselines' policies) does not import the trainer.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn


def resolve_device(device: str) -> torch.device:
    """``"auto"``: CUDA when available, else the CPU; any other name as torch reads it."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


@contextlib.contextmanager
def inference(module: nn.Module) -> Iterator[None]:
    """Eval mode and no autograd for the duration; the previous mode is restored after.

    The authors' GPT forward switched itself back to training mode, so their uncertainty was
    estimated with dropout on (docs/method.md §6); every inference here goes through this guard.
    """
    was_training = module.training
    if was_training:  # eval() walks every submodule: skip it on the planner's hot path
        module.eval()
    try:
        with torch.no_grad():
            yield
    finally:
        if was_training:
            module.train(True)

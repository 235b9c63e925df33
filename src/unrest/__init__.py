"""UNREST: uncertainty-aware decision transformers for offline RL in stochastic environments."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from unrest._version import __version__

if TYPE_CHECKING:
    from unrest.planning.planner import Planner


def load_planner(run_dir: str | Path, device: str = "cpu", **overrides: Any) -> Planner:
    """The policy of a fitted run directory of any method, for one environment: ``reset()``,
    then ``act(observation, reward)`` (``unrest.methods.load_planner``)."""
    # Imported on the first call: ``import unrest`` stays light (no torch, no models).
    from unrest.methods import load_planner as _load_planner

    return _load_planner(run_dir, device=device, **overrides)


__all__ = ["__version__", "load_planner"]

"""UNREST: uncertainty-aware decision transformers for offline RL in stochastic environments."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from unrest._version import __version__

if TYPE_CHECKING:
    from unrest.planning.planner import Planner


def load_planner(run_dir: str, device: str = "cpu", **overrides: Any) -> Planner:
    """Load the planner of a fitted run directory (UNREST, DT or BC alike)."""
    from unrest.planning.load import load_planner as _load_planner

    return _load_planner(run_dir, device=device, **overrides)


__all__ = ["__version__", "load_planner"]

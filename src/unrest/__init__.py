"""UNREST: uncertainty-aware decision transformers for offline RL in stochastic environments."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any

try:
    __version__ = version("unrest")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.0.0+unknown"

if TYPE_CHECKING:
    from unrest.planning.planner import Planner


def load_planner(run_dir: str, device: str = "cpu", **overrides: Any) -> Planner:
    """Load the planner of a fitted run directory (UNREST, DT or BC alike)."""
    from unrest.planning.load import load_planner as _load_planner

    return _load_planner(run_dir, device=device, **overrides)


__all__ = ["__version__", "load_planner"]

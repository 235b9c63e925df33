"""One look for every figure: the colours, the resolution, and the helpers the families share.

Importing it selects matplotlib's Agg backend (files only, no display).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes

DPI = 120
CERTAIN_COLOR = "tab:blue"  # u_t, certain parts, the main quantity of a panel
UNCERTAIN_COLOR = "tab:orange"  # uncertain parts, spread bands
EPS_COLOR = "tab:red"  # the threshold eps, uncertain steps, flagged frames
OTHER_COLOR = "tab:gray"  # a second variant beside the main one, the training share
UNLABELLED_COLOR = "tab:purple"  # u at t = 0, the step that is never labelled
GUIDE_COLOR = "0.45"  # reference lines and secondary axes: calibrated, H, frame marks, h_t


def save(fig: Any, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def shade(ax: Axes, t: np.ndarray, mask: np.ndarray, label: str, color: str) -> None:
    """Shade the timesteps where ``mask`` [T] holds, over the whole height of ``ax``."""
    if mask.any():
        ax.fill_between(
            t,
            0,
            1,
            where=mask,
            step="mid",
            color=color,
            alpha=0.2,
            label=label,
            transform=ax.get_xaxis_transform(),
        )

"""The figure of ``unrest diagnose``: does the policy read its conditions, and are they where
training put them (the sections of ``unrest.evaluation.diagnose``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

from unrest.evaluation.diagnose import RARE_BIN
from unrest.evaluation.figures.style import (
    CERTAIN_COLOR,
    DPI,
    EPS_COLOR,
    OTHER_COLOR,
    UNCERTAIN_COLOR,
    UNLABELLED_COLOR,
    save,
)


def plot_diagnostics(report: dict[str, Any], path: Path) -> Path:
    """Four panels: condition sensitivity; uncertain share per timestep (labels, predictor,
    rollouts); fed against realised one-hot bins; u at t = 0 against eps."""
    fig, axes = plt.subplots(2, 2, figsize=(11, 8), dpi=DPI, layout="constrained")
    fig.suptitle(
        f"Diagnostics of {Path(report['run']).name} ({report['method']}) on {report['data']}"
    )
    ax = axes[0, 0]
    sens = report.get("condition_sensitivity", {})
    ax.bar(list(sens), list(sens.values()), color=CERTAIN_COLOR)
    ax.set_ylabel("action change, 10th -> 90th percentile (action std / TV)")
    ax.set_title("Does the policy read its conditions?")
    ax = axes[0, 1]
    curves = [
        (
            "labels: in uncertain parts",
            report.get("labels", {}).get("in_uncertain_part_by_timestep"),
        ),
        ("predictor: flagged", report.get("flagging", {}).get("flagged_by_timestep")),
        ("rollouts: dummy token", report.get("rollouts", {}).get("dummy_by_timestep")),
    ]
    for label, curve in curves:
        if curve:
            ax.plot(curve["timestep"], curve["share"], marker=".", label=label)
    ax.set_xlabel("timestep")
    ax.set_ylabel("share of steps")
    ax.set_title("Uncertain at training and at test time")
    if any(c for _, c in curves):
        ax.legend(fontsize=8)
    ax = axes[1, 0]
    roll = report.get("rollouts")
    if roll:
        ax.scatter(roll["realised_bin"], roll["fed_bin"], s=6, alpha=0.3, color=UNCERTAIN_COLOR)
        share = np.asarray(report["global_return_bins"]["training_share"])
        ax2 = ax.twinx()
        ax2.bar(np.arange(share.size), share, color=OTHER_COLOR, alpha=0.3)
        ax.set_xlim(-0.5, share.size - 0.5)
        ax.set_ylim(-0.5, share.size - 0.5)
        ax2.set_ylabel("training share of the bin")
        ax.set_title(
            f"One-hot: fed vs realised bin ({100 * roll['share_fed_in_rare_bins']:.0f}% "
            f"fed in bins < {100 * RARE_BIN:g}% of training)"
        )
    else:
        ax.set_title("One-hot: no rollouts (pass --env)")
    ax.set_xlabel("bin of the realised return")
    ax.set_ylabel("bin fed")
    ax = axes[1, 1]
    labels = report.get("labels")
    if labels:
        q = labels["u_at_t0"]["quantiles"]
        ax.bar(
            ["t=0 q10", "t=0 q50", "t=0 q90"],
            [q["0.1"], q["0.5"], q["0.9"]],
            color=UNLABELLED_COLOR,
        )
        ax.bar(
            ["t>0 q50", "t>0 q90", "t>0 q99"],
            [labels["u_labelled_quantiles"][k] for k in ("0.5", "0.9", "0.99")],
            color=CERTAIN_COLOR,
        )
        ax.axhline(labels["eps"], color=EPS_COLOR, ls="--", label=f"eps = {labels['eps']:.3g}")
        ax.set_yscale("symlog", linthresh=1e-2)
        ax.legend(fontsize=8)
    ax.set_title("u at t = 0 (never labelled) and after")
    return save(fig, path)

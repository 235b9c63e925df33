"""Calibration of the return ensembles A and S, the K-member mixture against a single member,
with RMSE and Gaussian NLL (Fig. 8)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import torch
from scipy.stats import norm

from unrest.data.windows import WindowIndex, gather, history_index, pack
from unrest.engine.inference import inference, resolve_device
from unrest.evaluation.figures.style import (
    CERTAIN_COLOR,
    DPI,
    EPS_COLOR,
    GUIDE_COLOR,
    OTHER_COLOR,
    UNCERTAIN_COLOR,
    save,
)
from unrest.models.return_model import mixture_moments
from unrest.runs import load_return_model, read_data_document, run_config

PIT_LEVELS: tuple[float, ...] = tuple(round(0.1 * i, 1) for i in range(1, 10))


@dataclass(frozen=True, eq=False)
class ReturnPredictions:
    """Per-step predictions of one return ensemble (model A or S) and the targets R_t."""

    target: np.ndarray  # [M] discounted return-to-go
    ensemble_mean: np.ndarray  # [M] moment-matched mixture of the K members
    ensemble_var: np.ndarray
    single_mean: np.ndarray  # [M] member 0 alone
    single_var: np.ndarray
    n_members: int


def return_predictions(
    run_dir: Path,
    dataset: Any,
    *,
    max_steps: int | None = 20_000,
    seed: int = 0,
    device: str = "cpu",
    batch_size: int = 1024,
) -> tuple[dict[str, ReturnPredictions], np.ndarray]:
    """Predict R_t for steps of ``dataset`` with a run's ensembles A and S.

    ``dataset`` is an :class:`~unrest.data.episode.EpisodeDataset`, normalised with the run's
    statistics; pass the training data (what the labels were computed on) or held-out episodes
    of the same env. Each step is read from the window of ``returns.label_context`` steps that
    ends at it, as in the labelling stage. At most ``max_steps`` steps (a fixed random choice)
    are predicted. Returns ``{"a": ..., "s": ...}`` and the flat step indices used.
    """
    run_dir = Path(run_dir)
    config = run_config(run_dir)
    _, norm, _ = read_data_document(run_dir)
    packed = pack(dataset, norm)
    targets = packed.returns(config.returns.discount)
    windows, read_pos = history_index(packed, config.returns.label_context)
    steps = np.arange(packed.n_steps)
    if max_steps is not None and packed.n_steps > max_steps:
        rng = np.random.default_rng(seed)
        steps = np.sort(rng.choice(packed.n_steps, size=max_steps, replace=False))
    dev = resolve_device(device)
    out: dict[str, ReturnPredictions] = {}
    for name in ("a", "s"):
        model = load_return_model(run_dir / "returns", f"model_{name}", dev)
        parts: dict[str, list[np.ndarray]] = {k: [] for k in ("em", "ev", "sm", "sv")}
        with inference(model):
            for lo in range(0, steps.size, batch_size):
                rows = steps[lo : lo + batch_size]
                sub = WindowIndex(index=windows.index[rows], mask=windows.mask[rows])
                states = torch.from_numpy(gather(packed.states, sub)).to(dev)
                actions = torch.from_numpy(gather(packed.actions, sub)).to(dev)
                mean, var = model.predict(states, actions)  # [K, B, L]
                b = torch.arange(rows.size, device=dev)
                read = torch.from_numpy(read_pos[rows]).to(dev)
                mean, var = mean[:, b, read].double(), var[:, b, read].double()  # [K, B]
                em, ev = mixture_moments(mean, var)
                for key, value in (("em", em), ("ev", ev), ("sm", mean[0]), ("sv", var[0])):
                    parts[key].append(value.cpu().numpy())
        cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in parts.items()}
        out[name] = ReturnPredictions(
            target=targets[steps],
            ensemble_mean=cat["em"],
            ensemble_var=cat["ev"],
            single_mean=cat["sm"],
            single_var=cat["sv"],
            n_members=model.spec.n_members,
        )
    return out, steps


def calibration_metrics(
    target: np.ndarray, mean: np.ndarray, var: np.ndarray, levels: Sequence[float] = PIT_LEVELS
) -> dict[str, Any]:
    """RMSE of the mean, mean Gaussian NLL (with its constant), and PIT coverage.

    ``coverage[i]`` is the observed frequency of ``target <= q(levels[i])``, the predicted
    quantile at that level, i.e. of ``Phi((y - mu) / sd) <= level``: a calibrated model has
    coverage = level. ``calibration_error`` is the mean absolute gap over the levels.
    """
    y, mu = np.asarray(target, np.float64), np.asarray(mean, np.float64)
    v = np.maximum(np.asarray(var, np.float64), 1e-12)
    rmse = float(np.sqrt(np.mean((y - mu) ** 2)))
    nll = float(np.mean(0.5 * np.log(2 * np.pi * v) + (y - mu) ** 2 / (2 * v)))
    pit = norm.cdf((y - mu) / np.sqrt(v))
    coverage = [float(np.mean(pit <= p)) for p in levels]
    gap = float(np.mean(np.abs(np.asarray(coverage) - np.asarray(levels))))
    return {
        "rmse": rmse,
        "nll": nll,
        "levels": [float(p) for p in levels],
        "coverage": coverage,
        "calibration_error": gap,
        "mean_sd": float(np.mean(np.sqrt(v))),
    }


def plot_calibration(
    predictions: Mapping[str, ReturnPredictions],
    path: Path,
    *,
    n_points: int = 200,
    seed: int = 0,
    title: str | None = None,
) -> dict[str, dict[str, dict[str, Any]]]:
    """Return-distribution calibration, ensemble against a single member (paper Fig. 8).

    One row per model (A: p(R_t | tau_<t), S: p(R_t | tau_<t, s_t)). The first two panels are
    the paper's: ``n_points`` steps sorted by their true R_t (blue line), predicted means (red
    dots) and mean +- one predicted standard deviation (orange band), for the K-member mixture
    and for member 0 alone; the third is a reliability diagram (predicted quantile level
    against observed frequency, :func:`calibration_metrics`). The single model is member 0 of
    the same ensemble (trained on its own 60 % of windows), not a separately trained K = 1 run.
    Returns ``{model: {"ensemble": metrics, "single": metrics}}``.
    """
    names = {"a": "A: p(R_t | tau_<t)", "s": "S: p(R_t | tau_<t, s_t)"}
    models = [m for m in ("a", "s") if m in predictions]
    fig, axes = plt.subplots(
        len(models), 3, figsize=(15, 4.0 * len(models)), dpi=DPI, squeeze=False
    )
    rng = np.random.default_rng(seed)
    results: dict[str, dict[str, dict[str, Any]]] = {}
    for row, name in enumerate(models):
        p = predictions[name]
        pick = np.sort(rng.choice(p.target.size, size=min(n_points, p.target.size), replace=False))
        order = pick[np.argsort(p.target[pick], kind="stable")]
        x = np.arange(order.size)
        results[name] = {}
        rel = axes[row, 2]
        rel.plot([0, 1], [0, 1], color=GUIDE_COLOR, ls="--", lw=1.0, label="calibrated")
        for col, (variant, mean, var, label) in enumerate(
            (
                ("ensemble", p.ensemble_mean, p.ensemble_var, f"ensemble (K = {p.n_members})"),
                ("single", p.single_mean, p.single_var, "single model (member 0)"),
            )
        ):
            m = calibration_metrics(p.target, mean, var)
            results[name][variant] = m
            ax = axes[row, col]
            sd = np.sqrt(np.maximum(var[order], 0.0))
            ax.fill_between(
                x,
                mean[order] - sd,
                mean[order] + sd,
                color=UNCERTAIN_COLOR,
                alpha=0.35,
                lw=0,
                label="mean +- sd",
            )
            ax.scatter(x, mean[order], color=EPS_COLOR, s=6, zorder=3, label="predicted mean")
            ax.plot(x, p.target[order], color=CERTAIN_COLOR, lw=1.6, label="true R_t")
            ax.set_title(
                f"{label}, {names[name]}\nRMSE {m['rmse']:.3g}, NLL {m['nll']:.3g}", fontsize=9
            )
            ax.set_xlabel(f"{order.size} steps, sorted by true R_t")
            ax.set_ylabel("R_t")
            ax.legend(fontsize=7, loc="upper left")
            rel.plot(
                m["levels"],
                m["coverage"],
                marker="o",
                color=CERTAIN_COLOR if variant == "ensemble" else OTHER_COLOR,
                label=f"{variant}: RMSE {m['rmse']:.3g}, NLL {m['nll']:.3g}",
            )
        rel.set_xlim(0, 1)
        rel.set_ylim(0, 1)
        rel.set_aspect("equal")
        rel.set_xlabel("predicted quantile level")
        rel.set_ylabel("observed frequency R_t <= quantile")
        rel.set_title(f"Reliability, {names[name]}", fontsize=9)
        rel.legend(fontsize=7, loc="lower right")
    n = next(iter(predictions.values())).target.size if predictions else 0
    fig.suptitle(title or f"Calibration of the return ensembles ({n} steps)", fontsize=11)
    fig.tight_layout()
    save(fig, path)
    return results


def calibration_figure(
    run_dir: Path,
    dataset: Any,
    path: Path,
    *,
    max_steps: int | None = 20_000,
    device: str = "cpu",
    title: str | None = None,
) -> dict[str, Any]:
    """:func:`return_predictions` then :func:`plot_calibration`, for a fitted run."""
    predictions, steps = return_predictions(run_dir, dataset, max_steps=max_steps, device=device)
    metrics = plot_calibration(predictions, path, title=title)
    return {"n_steps": int(steps.size), **metrics}

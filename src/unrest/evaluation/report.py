"""The paper's diagnostic figures from fitted runs and results directories (``unrest report``).

Every figure function writes one PNG (matplotlib, Agg backend) and returns the numbers it drew,
so that a test or a closing note can quote them:

* :func:`plot_u_distribution` - the distribution of u_t over a dataset, eps marked (Fig. 7a);
* :func:`plot_label_episodes` - u_t along dataset episodes from the labels (Fig. 5, 7b-c);
* :func:`plot_rollout` / :func:`plot_uncertainty_rollouts` - u_psi along episodes the run's
  planner drives in an env, with a strip of rendered frames underneath (Fig. 5, 7d-e);
* :func:`plot_calibration` - calibration of the return ensembles, the K-member mixture against
  a single member, with RMSE and Gaussian NLL (Fig. 8);
* :func:`plot_segment_lengths` - certain / uncertain part lengths for a grid of eps and c
  (Fig. 9);
* :func:`plot_sensitivity` - a metric (the driving score) against H and eps (Fig. 10), read
  from the results table whose format :func:`read_sensitivity` documents.

:func:`build_report` finds what a directory holds and writes every figure it can into
``DIR/figures``, with a ``README.md`` listing the figures and the ones it had to skip, and a
``numbers.json`` of the drawn numbers.
"""

from __future__ import annotations

import csv
import fnmatch
import functools
import json
import logging
import math
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import gymnasium as gym
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes

from unrest.rollout import Step, lockstep
from unrest.runs import (
    is_finished,
    load_labels,
    load_return_model,
    read_data_document,
    run_config,
    run_eps,
)
from unrest.uncertainty.segment import spans_from_parts, uncertain_parts

log = logging.getLogger("unrest")

DPI = 120
CERTAIN_COLOR = "tab:blue"
UNCERTAIN_COLOR = "tab:orange"
EPS_COLOR = "tab:red"
PIT_LEVELS: tuple[float, ...] = tuple(round(0.1 * i, 1) for i in range(1, 10))


def _save(fig: Any, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def _labels_of(run_dir: Path) -> tuple[dict[str, np.ndarray], float]:
    """A fitted run's ``uncertainty/labels.npz`` arrays and its threshold eps."""
    return load_labels(run_dir), run_eps(run_dir)


# ---------------------------------------------------------------------------------------------
# Fig. 7a: the distribution of u over the dataset


def plot_u_distribution(
    u: np.ndarray,
    eps: float,
    path: Path,
    *,
    bins: int = 60,
    log_x: bool | None = None,
    log_count: bool = True,
    title: str | None = None,
) -> dict[str, Any]:
    """Histogram of u_t over a dataset with the threshold eps marked (paper Fig. 7a).

    ``log_x`` (default: when the positive u span more than three decades) bins on a log axis;
    values at or below the smallest positive u (exact zeros) are then counted in the first bin.
    Returns ``eps``, ``share_above`` (the fraction of steps with u > eps, the uncertain steps),
    ``n``, the bin ``counts`` and ``edges`` and a few quantiles of u.
    """
    u = np.asarray(u, dtype=np.float64).ravel()
    if u.size == 0:
        raise ValueError("no u values to draw")
    share = float(np.mean(u > eps))
    positive = u[u > 0]
    if log_x is None:
        log_x = positive.size > 0 and positive.max() / positive.min() > 1e3
    if log_x and positive.size > 0:
        low = float(positive.min())
        high = float(max(positive.max(), eps, low * 10))
        edges = np.geomspace(low, high * (1 + 1e-9), bins + 1)
        counts, _ = np.histogram(np.clip(u, low, None), bins=edges)
    else:
        log_x = False
        counts, edges = np.histogram(u, bins=bins, range=(0.0, float(max(u.max(), eps)) + 1e-12))
    fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=DPI)
    ax.stairs(
        counts, edges, fill=True, color=CERTAIN_COLOR, alpha=0.6, label=f"u_t ({u.size} steps)"
    )
    ax.axvline(
        eps, color=EPS_COLOR, ls="--", lw=1.5, label=f"eps = {eps:.3g}: {100 * share:.1f}% above"
    )
    if log_x:
        ax.set_xscale("log")
    if log_count:
        ax.set_yscale("log")
    ax.set_xlabel("u_t = KL(p_S || p_A)" + (" (log scale)" if log_x else ""))
    ax.set_ylabel("steps" + (" (log scale)" if log_count else ""))
    ax.set_title(title or "Distribution of u_t over the dataset")
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)
    quantiles = {str(q): float(np.quantile(u, q)) for q in (0.5, 0.9, 0.95, 0.99)}
    return {
        "eps": float(eps),
        "share_above": share,
        "n": int(u.size),
        "log_x": bool(log_x),
        "counts": counts.tolist(),
        "edges": edges.tolist(),
        "quantiles": quantiles,
    }


def u_distribution_figure(run_dir: Path, path: Path) -> dict[str, Any]:
    """:func:`plot_u_distribution` of a fitted run's labels and eps."""
    labels, eps = _labels_of(run_dir)
    return plot_u_distribution(
        labels["u"], eps, path, title=f"Distribution of u_t, {Path(run_dir).name}"
    )


# ---------------------------------------------------------------------------------------------
# Fig. 5 / 7b-c from the dataset labels


def _shade(ax: Axes, t: np.ndarray, mask: np.ndarray, label: str, color: str) -> None:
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


def plot_label_episodes(
    labels: Mapping[str, np.ndarray],
    eps: float,
    path: Path,
    episodes: Sequence[int] | None = None,
    n_episodes: int = 3,
) -> dict[str, Any]:
    """u_t along dataset episodes from a run's labels, eps and uncertain parts marked (Fig. 7b-c).

    By default the ``n_episodes`` episodes with the largest peak u_t are drawn, one panel each.
    Returns the episodes drawn and, per episode, its length, peak u and share of uncertain steps.
    """
    ep_ids = np.asarray(labels["episode_id"])
    u_all = np.asarray(labels["u"])
    if episodes is None:
        ids = np.unique(ep_ids)
        peaks = np.array([u_all[ep_ids == e].max() for e in ids])
        episodes = [int(e) for e in ids[np.argsort(-peaks, kind="stable")][:n_episodes]]
    fig, axes = plt.subplots(len(episodes), 1, figsize=(9, 2.4 * len(episodes) + 0.4), dpi=DPI)
    axes = np.atleast_1d(axes)
    drawn = []
    for ax, episode in zip(axes, episodes, strict=True):
        sel = ep_ids == episode
        u, t = u_all[sel], np.asarray(labels["timestep"])[sel]
        steps = np.asarray(labels["uncertain_step"])[sel].astype(bool)
        part = np.asarray(labels["in_uncertain_part"])[sel].astype(bool)
        ax.plot(t, u, color=CERTAIN_COLOR, lw=1.4, label="$u_t$")
        _shade(ax, t, part, "uncertain part", UNCERTAIN_COLOR)
        ax.scatter(t[steps], u[steps], color=EPS_COLOR, s=14, zorder=3, label="u_t > eps")
        ax.axhline(eps, color=EPS_COLOR, ls="--", lw=1.0, label=f"eps = {eps:.3g}")
        ax.set_ylabel("u_t")
        ax.set_title(f"dataset episode {episode}", fontsize=9)
        ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=7)
        drawn.append(
            {
                "episode": int(episode),
                "length": int(sel.sum()),
                "peak_u": float(u.max()),
                "share_uncertain_steps": float(steps.mean()),
                "share_in_uncertain_parts": float(part.mean()),
            }
        )
    axes[-1].set_xlabel("timestep")
    fig.suptitle("Uncertainty along dataset episodes", fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    return {"eps": float(eps), "episodes": drawn}


# ---------------------------------------------------------------------------------------------
# Fig. 5 / 7: rollouts of the planner with rendered frames


@dataclass
class RolloutTrace:
    """One episode driven by a run's planner: per-step planner info and (thumbnail) frames."""

    seed: int
    u: np.ndarray  # [T] u_psi(s_t), the planner's uncertainty estimate
    uncertain: np.ndarray  # [T] bool
    h: np.ndarray  # [T] int, the return span conditioned on (0: dummy token)
    rewards: np.ndarray  # [T]
    frames: list[np.ndarray] = field(default_factory=list)  # frame of s_t, one per step or none
    metrics: dict[str, Any] = field(default_factory=dict)  # numeric entries of the last info

    @property
    def length(self) -> int:
        return int(self.u.size)


def _thumbnail(frame: np.ndarray, size: int) -> np.ndarray:
    """Shrink by a whole factor (box filter, so thin lane marks survive) to at most ``size``."""
    factor = max(1, math.ceil(max(frame.shape[:2]) / size))
    if factor == 1:
        return np.ascontiguousarray(frame)
    from PIL import Image

    return np.asarray(Image.fromarray(np.ascontiguousarray(frame, dtype=np.uint8)).reduce(factor))


def _make_env(env: str | Callable[..., gym.Env], env_kwargs: Mapping[str, Any] | None) -> gym.Env:
    """``env`` with ``render_mode="rgb_array"``, or without it where the env does not render."""
    import unrest.envs

    kwargs = dict(env_kwargs or {})
    factory: Callable[..., gym.Env] = (
        env if callable(env) else functools.partial(unrest.envs.make, env)
    )
    if not callable(env):
        entry = gym.spec(env).entry_point
        cls = gym.envs.registration.load_env_creator(entry) if isinstance(entry, str) else entry
        if "rgb_array" not in getattr(cls, "metadata", {}).get("render_modes", ["rgb_array"]):
            return factory(**kwargs)
    return factory(render_mode="rgb_array", **kwargs)


class _Camera(gym.Wrapper):
    """Renders the frame of every state a policy acts on (after the reset, and after each step
    that neither ends the episode nor reaches ``max_steps``), and ends the episode after
    ``max_steps`` steps (``cut``: the env had not ended it)."""

    def __init__(self, env: gym.Env, max_steps: int, frame_size: int) -> None:
        super().__init__(env)
        self.max_steps, self.frame_size = max_steps, frame_size
        self.frames: list[np.ndarray] = []
        self.renders, self.cut, self.t = True, False, 0

    def reset(self, **kwargs: Any) -> Any:
        out = self.env.reset(**kwargs)
        self.t = 0
        self._film()
        return out

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        if not (terminated or truncated):
            if self.t >= self.max_steps:
                self.cut = truncated = True
            else:
                self._film()
        return obs, reward, terminated, truncated, info

    def _film(self) -> None:
        if not self.renders:
            return
        try:
            frame = self.env.render()
        except NotImplementedError:  # gym.Env's default: this env draws nothing
            self.renders = False
            return
        if isinstance(frame, np.ndarray) and frame.ndim == 3:
            self.frames.append(_thumbnail(frame, self.frame_size))


def rollout_trace(
    planner: Any,
    env: gym.Env,
    seed: int,
    *,
    max_steps: int = 1000,
    frame_size: int = 200,
) -> RolloutTrace:
    """Drive ``env`` (made with ``render_mode="rgb_array"``) with ``planner`` for one episode.

    ``planner`` is a :class:`unrest.planning.planner.Planner`; its batch of one rolls out
    through ``unrest.rollout.lockstep``, and its ``info`` gives ``u``, ``uncertain`` and ``h``.
    Each step's frame is rendered before acting, so frame t shows s_t, the state u_t is judged
    on; frames are downsampled to at most ``frame_size`` pixels a side. An env whose
    ``render`` returns nothing gives no frames.
    """
    camera = _Camera(env, max_steps, frame_size)
    steps: list[Step] = []
    lockstep([camera], planner.batch, [0], seed, steps.append)
    last = steps[-1]
    metrics: dict[str, Any] = {}
    if not camera.cut:
        metrics = {
            k: float(v)
            for k, v in last.info.items()
            if isinstance(v, bool | int | float | np.number) and not k.startswith("_")
        }
    frames = camera.frames if len(camera.frames) == len(steps) else []
    # (a renderer that skipped some steps cannot be aligned with u_t)
    return RolloutTrace(
        seed=int(seed),
        u=np.asarray([float(s.policy_info.get("u", 0.0)) for s in steps]),
        uncertain=np.asarray(
            [bool(s.policy_info.get("uncertain", False)) for s in steps], dtype=bool
        ),
        h=np.asarray([int(s.policy_info.get("h", 0)) for s in steps], dtype=np.int64),
        rewards=np.asarray([s.reward for s in steps]),
        frames=frames,
        metrics=metrics,
    )


def choose_frame_steps(uncertain: np.ndarray, u: np.ndarray, n_frames: int = 5) -> list[int]:
    """Timesteps for the strip of frames: spread over the main uncertain stretch.

    The stretch is the run of uncertain steps (gaps under 5 steps bridged) with the most
    uncertain steps (ties: the larger peak of u), from its first to its last uncertain step,
    widened on each side by its length and at least 3 ``n_frames`` steps (the lead-up
    matters); without one, the whole episode.
    """
    t = len(u)
    if t == 0:
        return []
    uncertain = np.asarray(uncertain, dtype=bool)
    u = np.asarray(u, dtype=np.float64)
    if uncertain.any():
        starts, lengths = _runs(uncertain_parts(uncertain, 5))

        def weight(run: int) -> tuple[int, float]:
            span = slice(starts[run], starts[run] + lengths[run])
            return int(uncertain[span].sum()), float(u[span][uncertain[span]].max())

        best = max(range(len(starts)), key=weight)
        lo = int(starts[best])
        hi = lo + int(np.flatnonzero(uncertain[lo : lo + lengths[best]]).max())
        pad = max(hi - lo + 1, 3 * n_frames)
        lo, hi = max(0, lo - pad), min(t - 1, hi + pad)
    else:
        lo, hi = 0, t - 1
    steps = np.unique(np.round(np.linspace(lo, hi, min(n_frames, hi - lo + 1))).astype(int))
    return [int(s) for s in steps]


def plot_rollout(
    trace: RolloutTrace,
    path: Path,
    *,
    eps: float | None = None,
    frame_steps: Sequence[int] | None = None,
    n_frames: int = 5,
    title: str | None = None,
) -> dict[str, Any]:
    """u_t along one planner rollout, uncertain steps shaded, frames underneath (Fig. 5, 7d-e).

    The curve is the planner's test-time estimate u_psi(s_t); the return span h_t it
    conditions on is drawn on the right axis. ``frame_steps`` default to
    :func:`choose_frame_steps`; each frame is captioned with its timestep (red when uncertain).
    Returns the episode's seed, length, return, share of uncertain steps, the frame timesteps
    and the env's final metrics.
    """
    steps = list(frame_steps) if frame_steps is not None else None
    if steps is None:
        steps = choose_frame_steps(trace.uncertain, trace.u, n_frames)
    steps = [s for s in steps if 0 <= s < trace.length]
    with_frames = bool(trace.frames) and bool(steps)
    n_cols = max(len(steps), 1)
    width = max(9.0, 2.0 * n_cols)
    strip = 0.0
    if with_frames:
        h, w = trace.frames[0].shape[:2]
        strip = min(width / n_cols * h / w, 4.0) + 0.3  # the frames' own aspect, plus a caption
    fig = plt.figure(figsize=(width, 3.4 + strip), dpi=DPI)
    grid = fig.add_gridspec(
        2 if with_frames else 1, n_cols, height_ratios=[3.4, strip] if with_frames else [1]
    )
    ax = fig.add_subplot(grid[0, :])
    t = np.arange(trace.length)
    ax.plot(t, trace.u, color=CERTAIN_COLOR, lw=1.4, label="$u_\\psi(s_t)$")
    _shade(ax, t, trace.uncertain, "uncertain", UNCERTAIN_COLOR)
    if eps is not None:
        ax.axhline(eps, color=EPS_COLOR, ls="--", lw=1.0, label=f"eps = {eps:.3g}")
    for s in steps:
        ax.axvline(s, color="0.3", ls=":", lw=0.8)
    ax.set_xlim(-0.5, max(trace.length - 0.5, 0.5))
    ax.set_xlabel("timestep")
    ax.set_ylabel("u_t")
    twin = ax.twinx()
    twin.step(t, trace.h, where="mid", color="0.55", lw=0.8, label="return span h_t")
    twin.set_ylabel("h_t", color="0.45")
    lines, names = ax.get_legend_handles_labels()
    more, more_names = twin.get_legend_handles_labels()
    ax.legend(
        lines + more,
        names + more_names,
        loc="lower right",
        bbox_to_anchor=(1.0, 1.0),
        ncol=4,
        fontsize=7,
        frameon=False,
        borderaxespad=0.2,
    )
    ret = float(trace.rewards.sum())
    ax.set_title(
        title or f"Planner rollout, seed {trace.seed}: {trace.length} steps, return {ret:.2f}",
        fontsize=10,
        loc="left",
    )
    if with_frames:
        for i, s in enumerate(steps):
            fax = fig.add_subplot(grid[1, i])
            fax.imshow(trace.frames[s])
            fax.set_xticks([])
            fax.set_yticks([])
            hot = bool(trace.uncertain[s])
            fax.set_title(
                f"t = {s}" + (" (uncertain)" if hot else ""),
                fontsize=9,
                color=EPS_COLOR if hot else "black",
            )
            for spine in fax.spines.values():
                spine.set_edgecolor(EPS_COLOR if hot else "0.5")
                spine.set_linewidth(2.0 if hot else 0.8)
    fig.tight_layout()
    _save(fig, path)
    return {
        "seed": trace.seed,
        "length": trace.length,
        "return": ret,
        "share_uncertain": float(trace.uncertain.mean()) if trace.length else 0.0,
        "peak_u": float(trace.u.max()) if trace.length else 0.0,
        "frame_steps": steps if with_frames else [],
        "metrics": trace.metrics,
    }


def plot_uncertainty_rollouts(
    run_dir: Path,
    env: str | Callable[..., gym.Env],
    seeds: Sequence[int],
    out_dir: Path,
    *,
    env_kwargs: Mapping[str, Any] | None = None,
    frame_steps: Sequence[int] | None = None,
    n_frames: int = 5,
    max_steps: int = 1000,
    device: str = "cpu",
    prefix: str = "rollout",
) -> list[dict[str, Any]]:
    """Roll a fitted UNREST run's planner in ``env`` for each seed; one PNG per episode.

    ``env`` is a registered env id (made with ``unrest.envs.make``) or a factory called as
    ``env(render_mode="rgb_array", **env_kwargs)``. Files are ``out_dir/{prefix}_seed{S}.png``;
    each result of :func:`plot_rollout` gains its ``path``.
    """
    from unrest.planning import load_planner

    planner = load_planner(run_dir, device=device)
    try:
        _, eps = _labels_of(run_dir)
    except Exception:  # labels are optional here: the planner alone draws the curve
        eps = None
    results = []
    for seed in seeds:
        made = _make_env(env, env_kwargs)
        try:
            trace = rollout_trace(planner, made, int(seed), max_steps=max_steps)
        finally:
            made.close()
        path = Path(out_dir) / f"{prefix}_seed{seed}.png"
        result = plot_rollout(trace, path, eps=eps, frame_steps=frame_steps, n_frames=n_frames)
        results.append({**result, "path": str(path)})
    return results


# ---------------------------------------------------------------------------------------------
# Fig. 8: calibration of the return ensembles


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
    import torch

    from unrest.data.windows import WindowIndex, gather, history_index, pack
    from unrest.engine.inference import inference, resolve_device
    from unrest.models.return_model import mixture_moments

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
    from scipy.stats import norm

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
        rel.plot([0, 1], [0, 1], color="0.5", ls="--", lw=1.0, label="calibrated")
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
                color=CERTAIN_COLOR if variant == "ensemble" else "tab:gray",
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
    _save(fig, path)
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


# ---------------------------------------------------------------------------------------------
# Fig. 9: segment lengths


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start indices and lengths of the maximal runs of True in ``mask``."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    edges = np.flatnonzero(np.diff(m.astype(np.int8)))
    return edges[::2], edges[1::2] - edges[::2]


def part_lengths(
    u: np.ndarray, eps: float, c: int, horizon: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Lengths of the certain and the uncertain parts of one episode (u_t [T]).

    Uncertain parts are the maximal runs of steps in parts (``uncertain_parts``; a part that
    opens right where the previous one closed is counted with it). Certain parts are the
    maximal certain runs, cut into chunks of at most ``horizon`` steps when given (the chunks
    the policy is conditioned on, ``spans_from_parts``). The lengths sum to T.
    """
    parts = uncertain_parts(np.asarray(u) > eps, c)
    _, uncertain = _runs(parts)
    if horizon is None:
        _, certain = _runs(~parts)
    else:
        span = spans_from_parts(parts, horizon)
        prev = np.concatenate([[0], span[:-1]])
        starts = (span > 0) & (prev <= 1)
        certain = span[starts]
    return certain.astype(np.int64), uncertain.astype(np.int64)


def segment_lengths(
    labels: Mapping[str, np.ndarray],
    eps_values: Sequence[float],
    c_values: Sequence[int],
    horizon: int | None = None,
) -> list[dict[str, Any]]:
    """:func:`part_lengths` over every episode of a run's labels for each (eps, c)."""
    u_all = np.asarray(labels["u"])
    ep_ids = np.asarray(labels["episode_id"])
    bounds = np.flatnonzero(np.diff(ep_ids, prepend=ep_ids[0] - 1))
    episodes = np.split(u_all, bounds[1:])
    out = []
    for c in c_values:
        for eps in eps_values:
            certain, uncertain = [], []
            for u in episodes:
                a, b = part_lengths(u, eps, int(c), horizon)
                certain.append(a)
                uncertain.append(b)
            out.append(
                {
                    "eps": float(eps),
                    "c": int(c),
                    "certain": np.concatenate(certain),
                    "uncertain": np.concatenate(uncertain),
                    "n_steps": int(u_all.size),
                }
            )
    return out


def _length_summary(x: np.ndarray) -> dict[str, Any]:
    if x.size == 0:
        return {"count": 0}
    return {
        "count": int(x.size),
        "mean": float(x.mean()),
        "median": float(np.median(x)),
        "min": int(x.min()),
        "max": int(x.max()),
        "steps": int(x.sum()),
    }


def plot_segment_lengths(
    labels: Mapping[str, np.ndarray],
    path: Path,
    *,
    eps_quantiles: Sequence[float] = (0.8, 0.9, 0.95, 0.99),
    eps_values: Sequence[float] | None = None,
    c_values: Sequence[int] = (5, 10, 20),
    horizon: int | None = None,
    mark_horizon: int | None = None,
    run_eps: float | None = None,
) -> list[dict[str, Any]]:
    """Histograms of certain and uncertain part lengths on a grid of eps and c (paper Fig. 9).

    Rows are values of c, columns thresholds: ``eps_values`` if given, else the
    ``eps_quantiles`` of the labels' u (each column names both). ``horizon`` cuts certain parts
    into chunks of at most H steps (None: whole certain runs); ``mark_horizon`` only draws a
    line at H; ``run_eps`` names the column of the run's own threshold. Returns one entry per
    (eps, c) with the ``certain`` and ``uncertain`` length arrays (they sum to the number of
    steps) and ``summary`` statistics of each.
    """
    u_all = np.asarray(labels["u"])
    if eps_values is None:
        eps_list = [float(np.quantile(u_all, q)) for q in eps_quantiles]
        eps_names = [
            f"eps = {e:.3g} (q{100 * q:g})" for e, q in zip(eps_list, eps_quantiles, strict=True)
        ]
    else:
        eps_list = [float(e) for e in eps_values]
        eps_names = [
            f"eps = {e:.3g} ({100 * float(np.mean(u_all > e)):.1f}% above)" for e in eps_list
        ]
    if run_eps is not None:
        eps_names = [
            n + (", run's" if math.isclose(e, run_eps, rel_tol=1e-9) else "")
            for n, e in zip(eps_names, eps_list, strict=True)
        ]
    table = segment_lengths(labels, eps_list, c_values, horizon)
    rows, cols = len(c_values), len(eps_list)
    fig, axes = plt.subplots(
        rows, cols, figsize=(3.3 * cols, 2.6 * rows + 0.5), dpi=DPI, squeeze=False, sharex=True
    )
    longest = max(
        [int(e["certain"].max(initial=1)) for e in table]
        + [int(e["uncertain"].max(initial=1)) for e in table]
    )
    width = max(1, math.ceil(longest / 40))
    edges = np.arange(0.5, longest + width + 0.5, width)
    for i, entry in enumerate(table):
        r, k = divmod(i, cols)
        ax = axes[r, k]
        entry["summary"] = {
            "certain": _length_summary(entry["certain"]),
            "uncertain": _length_summary(entry["uncertain"]),
        }
        for key, color in (("certain", CERTAIN_COLOR), ("uncertain", UNCERTAIN_COLOR)):
            values = entry[key]
            if values.size:
                ax.hist(
                    values,
                    bins=edges,
                    histtype="stepfilled",
                    alpha=0.45,
                    color=color,
                    label=f"{key} ({values.size})",
                )
        ax.axvline(entry["c"], color=EPS_COLOR, ls="--", lw=0.9, label=f"c = {entry['c']}")
        if mark_horizon is not None:
            ax.axvline(mark_horizon, color="0.4", ls=":", lw=0.9, label=f"H = {mark_horizon}")
        ax.set_title(f"{eps_names[k]}, c = {entry['c']}", fontsize=8)
        ax.legend(fontsize=6, loc="upper right")
        if k == 0:
            ax.set_ylabel("parts")
        if r == rows - 1:
            ax.set_xlabel("part length (steps)")
    cut = f"certain parts cut at H = {horizon}" if horizon else "certain parts not cut at H"
    fig.suptitle(f"Segment lengths for several eps and c ({cut})", fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    return table


def segment_lengths_figure(run_dir: Path, path: Path) -> list[dict[str, Any]]:
    """:func:`plot_segment_lengths` for a run: its own eps added to the quantile grid, its c
    among the c values (with c / 2 and 2 c); certain parts are whole runs, its H marked."""
    labels, eps = _labels_of(run_dir)
    seg = run_config(run_dir).segmentation
    c = int(seg.min_uncertain)
    c_values = sorted({max(1, c // 2), c, 2 * c})
    u = labels["u"]
    eps_values = sorted({eps, *(float(np.quantile(u, q)) for q in (0.8, 0.95, 0.99))})
    return plot_segment_lengths(
        labels,
        path,
        eps_values=eps_values,
        c_values=c_values,
        mark_horizon=int(seg.horizon),
        run_eps=eps,
    )


# ---------------------------------------------------------------------------------------------
# Fig. 10: sensitivity to H and eps


SENSITIVITY_COLUMNS = ("param", "value", "metric", "mean", "std", "n", "scenario")


def read_sensitivity(path: Path) -> list[dict[str, Any]]:
    """Read the sensitivity results table the experiment runner writes.

    Format (``sensitivity.json``): a JSON list of rows, or an object whose ``"rows"`` key holds
    that list; or ``sensitivity.csv`` with a header naming the same columns. One row per
    (parameter value, metric, scenario)::

        {"param": "H", "value": 100, "metric": "driving_score",
         "mean": 62.9, "std": 4.0, "n": 3, "scenario": "new town"}

    * ``param``: the swept hyper-parameter, e.g. ``"H"`` or ``"eps"`` (any name works);
    * ``value``: its number for this row;
    * ``metric``: e.g. ``driving_score``, ``success_rate``, ``route_completion`` ...;
    * ``mean``, ``std``: over seeds; or instead ``values``: the per-seed numbers (mean and
      population std are then computed here);
    * optional ``n`` (seeds), ``scenario`` (one line per scenario, e.g. "training town" and
      "new town"; default "all").

    Returns the rows normalised to those keys (``std`` 0 when missing).
    """
    path = Path(path)
    raw: list[dict[str, Any]]
    if path.suffix.lower() == ".csv":
        with path.open(newline="") as f:
            raw = list(csv.DictReader(f))
    else:
        doc = json.loads(path.read_text())
        raw = doc["rows"] if isinstance(doc, dict) else doc
    rows = []
    for i, r in enumerate(raw):
        try:
            if r.get("values") not in (None, ""):
                values = r["values"]
                if isinstance(values, str):
                    values = json.loads(values)
                arr = np.asarray(values, dtype=np.float64)
                mean, std, n = float(arr.mean()), float(arr.std()), int(arr.size)
            else:
                mean = float(r["mean"])
                std = float(r["std"]) if r.get("std") not in (None, "") else 0.0
                n = int(float(r["n"])) if r.get("n") not in (None, "") else 0
            rows.append(
                {
                    "param": str(r["param"]),
                    "value": float(r["value"]),
                    "metric": str(r["metric"]),
                    "mean": mean,
                    "std": std,
                    "n": n,
                    "scenario": str(r.get("scenario") or "all"),
                }
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: row {i}: {e!r} (needs param, value, metric, mean)") from e
    return rows


def plot_sensitivity(
    rows: Sequence[Mapping[str, Any]] | Path,
    path: Path,
    *,
    metrics: Sequence[str] | None = None,
    params: Sequence[str] | None = None,
) -> dict[str, dict[str, dict[str, dict[str, list[float]]]]]:
    """A metric against each swept hyper-parameter, mean +- std over seeds (paper Fig. 10).

    ``rows`` as :func:`read_sensitivity` returns them, or the path of such a file. One panel per
    (metric, param): rows are metrics, columns params (order of first appearance unless given),
    one line with error bars per scenario; the x axis is logarithmic when the values span more
    than a factor of 20. Returns ``{metric: {param: {scenario: {"value", "mean", "std"}}}}``.
    """
    if isinstance(rows, str | Path):
        rows = read_sensitivity(Path(rows))
    if not rows:
        raise ValueError("no sensitivity rows to draw")
    metric_list = list(metrics) if metrics else list(dict.fromkeys(r["metric"] for r in rows))
    param_list = list(params) if params else list(dict.fromkeys(r["param"] for r in rows))
    fig, axes = plt.subplots(
        len(metric_list),
        len(param_list),
        figsize=(4.8 * len(param_list), 3.4 * len(metric_list)),
        dpi=DPI,
        squeeze=False,
    )
    out: dict[str, dict[str, dict[str, dict[str, list[float]]]]] = {}
    for i, metric in enumerate(metric_list):
        out[metric] = {}
        for j, param in enumerate(param_list):
            ax = axes[i, j]
            sel = [r for r in rows if r["metric"] == metric and r["param"] == param]
            out[metric][param] = {}
            for scenario in dict.fromkeys(str(r.get("scenario", "all")) for r in sel):
                pts = sorted(
                    (r for r in sel if str(r.get("scenario", "all")) == scenario),
                    key=lambda r: float(r["value"]),
                )
                x = [float(r["value"]) for r in pts]
                y = [float(r["mean"]) for r in pts]
                e = [float(r.get("std", 0.0) or 0.0) for r in pts]
                out[metric][param][scenario] = {"value": x, "mean": y, "std": e}
                ax.errorbar(x, y, yerr=e, marker="o", capsize=3, lw=1.4, label=scenario)
            xs = [float(r["value"]) for r in sel]
            if xs and min(xs) > 0 and max(xs) / min(xs) > 20:
                ax.set_xscale("log")
            ax.set_xlabel(param)
            ax.set_ylabel(metric.replace("_", " "))
            ax.set_title(f"{metric.replace('_', ' ')} against {param}", fontsize=9)
            ax.grid(alpha=0.3)
            if sel:
                ax.legend(fontsize=7)
            else:
                ax.text(0.5, 0.5, "no rows", ha="center", va="center", transform=ax.transAxes)
    fig.suptitle("Sensitivity to the hyper-parameters (mean +- std over seeds)", fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    return out


# ---------------------------------------------------------------------------------------------
# build_report


_DATASET_SUFFIXES = (".npz", ".hdf5", ".h5")


def _dataset_candidates(directory: Path, run_dir: Path) -> list[Path]:
    """Dataset files near a run: in the report directory and its ``data/``, and in ``data/`` of
    the run directory and of its two parents (``OUT/runs/NAME`` finds ``OUT/data``)."""
    places = [directory / "data", directory, run_dir / "data"]
    places += [parent / "data" for parent in list(run_dir.parents)[:2]]
    seen: list[Path] = []
    for place in places:
        if not place.is_dir():
            continue
        for p in sorted(place.iterdir()):
            is_file = p.is_file() and p.suffix.lower() in _DATASET_SUFFIXES
            is_minari = p.is_dir() and (p / "data").is_dir()
            if (is_file or is_minari) and p.resolve() not in seen:
                seen.append(p.resolve())
    return seen


def find_dataset(run_dir: Path, directory: Path, cache: dict[Path, Any] | None = None) -> Any:
    """The dataset a run was fitted on, searched near it; None when none matches.

    A candidate matches when its size and normalisation statistics equal the run's
    ``data.json`` (a fitted run stores the dataset's name, not its path).
    """
    from unrest.data.io import load_dataset

    doc, _, _ = read_data_document(run_dir)
    cache = {} if cache is None else cache
    for candidate in _dataset_candidates(directory, run_dir):
        try:
            if candidate not in cache:
                cache[candidate] = load_dataset(candidate)
            ds = cache[candidate]
        except Exception:  # not a dataset after all: an unrelated .npz
            cache[candidate] = None
            continue
        if ds is None or len(ds) != doc["n_transitions"] or ds.obs_dim != doc["obs_dim"]:
            continue
        norm = ds.norm_stats().to_json()
        if all(
            np.allclose(np.asarray(norm[k]), np.asarray(doc["norm"][k]), rtol=1e-5, atol=1e-6)
            for k in doc["norm"]
        ):
            return ds
    return None


def infer_env_id(run_dir: Path) -> str | None:
    """The registered env whose id the run's dataset is named after (``unrest_Town-v0``)."""
    import unrest.envs

    name = str(read_data_document(run_dir)[0].get("name", ""))
    for env_id in unrest.envs.env_ids():
        if name in (env_id, env_id.replace("/", "_")):
            return env_id
    return None


def _find_runs(directory: Path, pattern: str | None = None) -> list[Path]:
    """The run itself, or the runs under ``directory/runs`` whose path relative to it matches
    ``pattern`` (fnmatch, e.g. ``unrest/*``; None: all)."""
    if (directory / "run.json").is_file():
        return [directory]
    runs = sorted(p.parent for p in directory.glob("runs/**/run.json"))
    if pattern is None:
        return runs
    return [
        r for r in runs if fnmatch.fnmatch(r.relative_to(directory / "runs").as_posix(), pattern)
    ]


def _slug(directory: Path, run_dir: Path) -> str:
    if run_dir == directory:
        return ""
    rel = (
        run_dir.relative_to(directory / "runs")
        if (directory / "runs") in run_dir.parents
        else run_dir.name
    )
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(rel)) + "_"


def _jsonable(x: Any) -> Any:
    """JSON-ready numbers for ``numbers.json``; long arrays (histograms) become a note."""
    if isinstance(x, np.ndarray):
        x = x.tolist()
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x] if len(x) <= 24 else f"<{len(x)} values>"
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def build_report(
    directory: Path,
    *,
    dataset: Any = None,
    env_id: str | Callable[..., gym.Env] | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    episode_seeds: Iterable[int] = (0,),
    rollouts: bool = True,
    detail_runs: int | None = 1,
    max_steps: int = 1000,
    device: str = "cpu",
    runs: str | None = None,
) -> list[Path]:
    """Write every figure ``directory`` has the inputs for into ``directory / "figures"``.

    ``directory`` is one fitted run (holding ``run.json``) or a results directory with run
    directories under ``runs/`` (any depth) and optionally ``sensitivity.json`` (or ``.csv``,
    :func:`read_sensitivity`). For every UNREST run with finished uncertainty labels: the u
    distribution (Fig. 7a), u along dataset episodes (Fig. 7b-c) and segment lengths (Fig. 9);
    for the first ``detail_runs`` of them (None: all) also the calibration (Fig. 8, needs the
    training dataset: ``dataset``, else a matching file found near the run, see
    :func:`find_dataset`) and, when ``rollouts``, planner rollouts for ``episode_seeds`` in
    ``env_id`` (default: the env the dataset is named after) with rendered frames (Fig. 5, 7).
    ``runs`` (fnmatch on the path under ``runs/``, e.g. ``unrest/*``) keeps the figures to the
    matching runs. Missing inputs skip a figure with a one-line note in ``figures/README.md``;
    the numbers drawn go to ``figures/numbers.json``. Returns the paths of the PNGs written.
    """
    directory = Path(directory)
    out = directory / "figures"
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    notes: list[str] = []
    numbers: dict[str, Any] = {}
    pattern = runs
    runs_found = _find_runs(directory, pattern)
    if not runs_found:
        where = f" matching {pattern!r}" if pattern else ""
        notes.append(f"no fitted run (run.json){where} in {directory} or under its runs/")
    seeds = list(episode_seeds)
    cache: dict[Path, Any] = {}
    detailed = 0

    def attempt(key: str, filename: str, draw: Callable[[Path], Any]) -> None:
        path = out / filename
        try:
            numbers[key] = _jsonable(draw(path))
        except Exception as e:  # one figure's failure must not lose the others
            log.warning("report: %s failed: %s", filename, e)
            notes.append(f"{filename}: skipped, it failed: {type(e).__name__}: {e}")
            return
        written.append(path)

    for run_dir in runs_found:
        slug = _slug(directory, run_dir)
        name = slug.rstrip("_") or run_dir.name
        try:
            method = run_config(run_dir).method
        except Exception as e:
            notes.append(f"{name}: skipped, cannot read run.json: {e}")
            continue
        if (run_dir / "diagnose.json").is_file():
            from unrest.evaluation.diagnose import plot_diagnostics

            diag = json.loads((run_dir / "diagnose.json").read_text())
            attempt(
                f"{name}/diagnostics",
                f"{slug}diagnostics.png",
                functools.partial(plot_diagnostics, diag),
            )
        if method != "unrest":
            notes.append(f"{name}: a {method} run, no uncertainty figures")
            continue
        if not is_finished(run_dir, "uncertainty"):
            notes.append(f"{name}: uncertainty stage unfinished, no uncertainty figures")
            continue
        labels, eps = _labels_of(run_dir)
        attempt(
            f"{name}/u_distribution",
            f"{slug}u_distribution.png",
            functools.partial(u_distribution_figure, run_dir),
        )
        attempt(
            f"{name}/dataset_episodes",
            f"{slug}uncertainty_dataset_episodes.png",
            functools.partial(plot_label_episodes, labels, eps),
        )
        attempt(
            f"{name}/segment_lengths",
            f"{slug}segment_lengths.png",
            functools.partial(segment_lengths_figure, run_dir),
        )
        if detail_runs is not None and detailed >= detail_runs:
            continue
        detailed += 1
        data = dataset if dataset is not None else find_dataset(run_dir, directory, cache)
        if data is None:
            notes.append(
                f"{slug}calibration.png: skipped, the run's dataset was not found near it "
                "(pass dataset= to build_report)"
            )
        else:
            attempt(
                f"{name}/calibration",
                f"{slug}calibration.png",
                functools.partial(calibration_figure, run_dir, data, device=device),
            )
        if not rollouts:
            notes.append(f"{slug}rollout_seed*.png: rollouts turned off")
            continue
        env = env_id if env_id is not None else infer_env_id(run_dir)
        if env is None:
            notes.append(
                f"{slug}rollout_seed*.png: skipped, no env id known for this run "
                "(pass env_id= to build_report)"
            )
            continue
        if not seeds:
            continue
        try:
            results = plot_uncertainty_rollouts(
                run_dir,
                env,
                seeds,
                out,
                env_kwargs=env_kwargs,
                max_steps=max_steps,
                device=device,
                prefix=f"{slug}rollout",
            )
        except Exception as e:
            log.warning("report: rollouts of %s failed: %s", name, e)
            notes.append(f"{slug}rollout_seed*.png: skipped, it failed: {type(e).__name__}: {e}")
            continue
        for r in results:
            written.append(Path(r["path"]))
            numbers[f"{name}/rollout_seed{r['seed']}"] = _jsonable(
                {k: v for k, v in r.items() if k != "path"}
            )
            if not r["frame_steps"]:
                notes.append(f"{Path(r['path']).name}: the env rendered no frames, curve only")

    sensitivity = next(
        (p for p in (directory / "sensitivity.json", directory / "sensitivity.csv") if p.is_file()),
        None,
    )
    if sensitivity is None:
        if not (directory / "run.json").is_file():
            notes.append("sensitivity.png: skipped, no sensitivity.json or sensitivity.csv here")
    else:
        attempt("sensitivity", "sensitivity.png", lambda p: plot_sensitivity(sensitivity, p))

    lines = ["# Figures", "", f"Written by `unrest report {directory}`.", ""]
    lines += [f"- `{p.name}`" for p in written] or ["- (none)"]
    if notes:
        lines += ["", "## Skipped", ""] + [f"- {n}" for n in notes]
    (out / "README.md").write_text("\n".join(lines) + "\n")
    (out / "numbers.json").write_text(json.dumps(numbers, indent=1, default=str) + "\n")
    return written

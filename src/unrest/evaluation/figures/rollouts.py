"""Rollouts of a run's planner in an env: u_psi(s_t) along the episode with a strip of rendered
frames underneath (Fig. 5, 7d-e)."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import matplotlib.pyplot as plt
import numpy as np

import unrest.envs
from unrest.evaluation.figures.dataset import run_labels, true_runs
from unrest.evaluation.figures.style import (
    CERTAIN_COLOR,
    DPI,
    EPS_COLOR,
    GUIDE_COLOR,
    UNCERTAIN_COLOR,
    save,
    shade,
)
from unrest.methods import load_planner
from unrest.rollout import Step, lockstep
from unrest.uncertainty.segment import uncertain_parts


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
        starts, lengths = true_runs(uncertain_parts(uncertain, 5))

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
    shade(ax, t, trace.uncertain, "uncertain", UNCERTAIN_COLOR)
    if eps is not None:
        ax.axhline(eps, color=EPS_COLOR, ls="--", lw=1.0, label=f"eps = {eps:.3g}")
    for s in steps:
        ax.axvline(s, color=GUIDE_COLOR, ls=":", lw=0.8)
    ax.set_xlim(-0.5, max(trace.length - 0.5, 0.5))
    ax.set_xlabel("timestep")
    ax.set_ylabel("u_t")
    twin = ax.twinx()
    twin.step(t, trace.h, where="mid", color=GUIDE_COLOR, lw=0.8, label="return span h_t")
    twin.set_ylabel("h_t", color=GUIDE_COLOR)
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
                spine.set_edgecolor(EPS_COLOR if hot else GUIDE_COLOR)
                spine.set_linewidth(2.0 if hot else 0.8)
    fig.tight_layout()
    save(fig, path)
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
    planner = load_planner(run_dir, device=device)
    try:
        _, eps = run_labels(run_dir)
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

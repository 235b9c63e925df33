"""Returns and context windows as pure functions over flat, packed episode arrays.

A dataset is packed into one array per feature, episodes back to back, plus each step's
episode bounds; a window of ``context`` steps starting at flat index ``i`` is then a single
fancy-indexing gather, with a padding mask where the window runs past its episode's end.
Padding is on the right, so with causal attention no valid token ever sees a padded one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from unrest.data.episode import EpisodeDataset, NormStats


def returns_to_go(rewards: np.ndarray, discount: float) -> np.ndarray:
    """R_t = sum_{k >= t} discount^(k - t) r_k for one episode.  # rewards: [T] -> [T]"""
    rewards = np.asarray(rewards, dtype=np.float64)
    # The reverse linear recurrence R_t = r_t + g R_{t+1} as an IIR filter: exact, O(T), no
    # Python loop, and stable for g = 1 (unlike a closed form with g^-t).
    return np.asarray(lfilter([1.0], [1.0, -discount], rewards[::-1])[::-1], dtype=np.float64)


def truncated_returns(rewards: np.ndarray, spans: np.ndarray) -> np.ndarray:
    """R^h_t = r_t + ... + r_{t + h_t - 1}, cut at the episode's end; h_t = 0 gives 0.

    rewards: [T]; spans: [T] non-negative ints -> [T] float64.
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    spans = np.asarray(spans, dtype=np.int64)
    if np.any(spans < 0):
        raise ValueError("spans must be non-negative")
    cumsum = np.concatenate([[0.0], np.cumsum(rewards)])
    t = np.arange(len(rewards))
    end = np.minimum(t + spans, len(rewards))
    return cumsum[end] - cumsum[t]


@dataclass(frozen=True, eq=False)
class PackedDataset:
    """All episodes of a dataset back to back, normalised for the models.

    Per-step arrays share the flat index ``i`` over all steps of all episodes.
    """

    states: np.ndarray  # [N, obs_dim] float32, normalised with ``norm``
    actions: np.ndarray  # [N, act_model_dim] float32: Box scaled to [-1, 1]; Discrete one-hot
    action_targets: np.ndarray  # [N, act_dim] float32 in [-1, 1] (Box) or [N] int64 (Discrete)
    rewards: np.ndarray  # [N] float32, raw
    episode_id: np.ndarray  # [N] int64
    episode_start: np.ndarray  # [N] int64, flat index of the first step of the step's episode
    episode_end: np.ndarray  # [N] int64, one past the flat index of its episode's last step
    norm: NormStats

    @property
    def n_steps(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def timestep(self) -> np.ndarray:
        """[N] int64: step index inside its episode."""
        return np.arange(self.n_steps) - self.episode_start

    def per_episode(self, values: np.ndarray) -> list[np.ndarray]:
        """Split a flat per-step array [N, ...] back into episodes."""
        starts = np.flatnonzero(np.diff(self.episode_id, prepend=-1))
        return np.split(values, starts[1:])

    def returns(self, discount: float) -> np.ndarray:
        """[N] float64: discounted return-to-go of every step."""
        return np.concatenate([returns_to_go(r, discount) for r in self.per_episode(self.rewards)])

    def window_returns(self, window: int) -> np.ndarray:
        """[N] float64: the sum of the next ``window`` rewards of every step, cut at its
        episode's end (the authors' "return" with window = 100)."""
        cumsum = np.concatenate([[0.0], np.cumsum(self.rewards, dtype=np.float64)])
        t = np.arange(self.n_steps)
        return cumsum[np.minimum(t + window, self.episode_end)] - cumsum[t]


def scale_actions(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Map Box actions from [low, high] to [-1, 1] (the range of the tanh head)."""
    return (2.0 * (actions - low) / (high - low) - 1.0).astype(np.float32)


def unscale_actions(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Inverse of :func:`scale_actions`."""
    return (low + (np.asarray(actions, dtype=np.float64) + 1.0) * 0.5 * (high - low)).astype(
        np.float32
    )


def pack(dataset: EpisodeDataset, norm: NormStats | None = None) -> PackedDataset:
    norm = norm or dataset.norm_stats()
    spec = dataset.action_spec
    lengths = np.array([len(ep) for ep in dataset.episodes], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    episode_id = np.repeat(np.arange(len(lengths)), lengths)
    states = norm.normalize(np.concatenate([ep.states for ep in dataset.episodes]))
    raw_actions = np.concatenate([ep.actions for ep in dataset.episodes])
    targets: np.ndarray
    if spec.is_discrete:
        targets = raw_actions.astype(np.int64).reshape(-1)
        actions = np.eye(spec.n, dtype=np.float32)[targets]
    else:
        low, high = np.asarray(spec.low), np.asarray(spec.high)
        targets = scale_actions(raw_actions.reshape(len(raw_actions), -1), low, high)
        actions = targets
    return PackedDataset(
        states=states,
        actions=actions,
        action_targets=targets,
        rewards=np.concatenate([ep.rewards for ep in dataset.episodes]).astype(np.float32),
        episode_id=episode_id,
        episode_start=starts[episode_id],
        episode_end=(starts + lengths)[episode_id],
        norm=norm,
    )


@dataclass(frozen=True, eq=False)
class WindowIndex:
    """Where a batch of windows lies in the flat arrays."""

    index: np.ndarray  # [B, L] int64 flat step index, clamped inside the episode where padded
    mask: np.ndarray  # [B, L] bool, True on real steps


def window_index(packed: PackedDataset, starts: np.ndarray, context: int) -> WindowIndex:
    """Windows of ``context`` steps starting at flat indices ``starts``, right-padded."""
    starts = np.asarray(starts, dtype=np.int64)
    offsets = np.arange(context, dtype=np.int64)
    raw = starts[:, None] + offsets[None, :]
    end = packed.episode_end[starts][:, None]
    mask = raw < end
    return WindowIndex(index=np.minimum(raw, end - 1), mask=mask)


def history_index(packed: PackedDataset, context: int) -> tuple[WindowIndex, np.ndarray]:
    """For every step t, the window of up to ``context`` steps that ends at t.

    Returns the windows ([N, context]) and, per step, the position inside its window that
    holds step t (``min(t, context - 1)``), so that a causal model read there has seen
    exactly the history step t is entitled to.
    """
    t = np.arange(packed.n_steps, dtype=np.int64)
    starts = np.maximum(packed.episode_start, t - context + 1)
    return window_index(packed, starts, context), t - starts


QUANTILE_LEVELS = np.linspace(0.0, 1.0, 21)


def timestep_quantiles(values: np.ndarray, timestep: np.ndarray) -> np.ndarray:
    """[T_max + 1, 21] table: the quantiles (levels 0, 0.05, ..., 1) of ``values`` [N] over the
    steps at each timestep 0..T_max; a timestep few episodes reach pools with the ones before
    it until at least 10 steps (or all that remain) are in its row."""
    order = np.argsort(timestep, kind="stable")
    t_sorted, v_sorted = timestep[order], values[order]
    t_max = int(timestep.max())
    starts = np.searchsorted(t_sorted, np.arange(t_max + 1), side="left")
    ends = np.searchsorted(t_sorted, np.arange(t_max + 1), side="right")
    table = np.empty((t_max + 1, QUANTILE_LEVELS.size), dtype=np.float64)
    for t in range(t_max + 1):
        lo = starts[t]
        while ends[t] - lo < 10 and lo > 0:
            lo = starts[t_sorted[lo - 1]]
        table[t] = np.quantile(v_sorted[lo : ends[t]], QUANTILE_LEVELS)
    return table


def gather(values: np.ndarray, windows: WindowIndex) -> np.ndarray:
    """values [N, ...] -> [B, L, ...], padded steps zeroed."""
    out = values[windows.index]
    mask = windows.mask.reshape(windows.mask.shape + (1,) * (out.ndim - 2))
    return np.where(mask, out, np.zeros((), dtype=out.dtype))

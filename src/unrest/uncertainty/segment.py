"""Segmentation into certain and uncertain parts, and the labels (h_t, R^h_t), docs/method.md §2.

A certain part starts at a certain step and runs until the next uncertain step. An uncertain
part starts at an uncertain step and ends only after c - 1 consecutive certain steps, so it is
at least c long (unless the episode ends first). Certain parts are cut into chunks of at most
H steps; in each chunk h_t counts down to 1 and R^h_t = r_t + ... + r_{t+h_t-1}. In uncertain
parts h_t = 0 (the dummy token) and R^h_t = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from unrest.config import SegmentationConfig
from unrest.data.windows import PackedDataset, truncated_returns


@dataclass(frozen=True, eq=False)
class Segmentation:
    """Per-step labels of one episode."""

    uncertain_step: np.ndarray  # [T] bool, u_t > eps
    in_uncertain_part: np.ndarray  # [T] bool
    span: np.ndarray  # [T] int64 h_t, 0 in uncertain parts
    truncated_return: np.ndarray  # [T] float64 R^h_t, 0 in uncertain parts


def uncertain_parts(uncertain_step: np.ndarray, min_uncertain: int) -> np.ndarray:
    """[T] bool -> [T] bool: the steps that belong to uncertain parts.

    Scanning forward, a part opens at an uncertain step and closes once ``c - 1`` certain steps
    in a row have been included: the part holds the opening step, every step up to the last
    uncertain one, and the c - 1 certain steps after it. This is a run-length computation: a
    step is in a part iff some uncertain step lies at most c - 1 steps before it.
    """
    t = len(uncertain_step)
    idx = np.flatnonzero(uncertain_step)
    if idx.size == 0:
        return np.zeros(t, dtype=bool)
    # Distance back to the most recent uncertain step (inclusive), via a running maximum.
    last = np.full(t, -1, dtype=np.int64)
    last[idx] = idx
    last = np.maximum.accumulate(last)
    steps = np.arange(t)
    return (last >= 0) & (steps - last <= min_uncertain - 1)


def spans_from_parts(in_uncertain: np.ndarray, horizon: int) -> np.ndarray:
    """Countdown h_t inside certain parts, chunked by H; 0 in uncertain parts.  # [T] -> [T]"""
    t = len(in_uncertain)
    span = np.zeros(t, dtype=np.int64)
    certain = ~in_uncertain
    if not certain.any():
        return span
    # Every certain step learns where its maximal run of certain steps starts and ends, by a
    # running max of run-start indices forward and a running min of run-end indices backward.
    steps = np.arange(t)
    is_start = certain & ~np.concatenate([[False], certain[:-1]])
    is_last = certain & ~np.concatenate([certain[1:], [False]])
    run_start = np.maximum.accumulate(np.where(is_start, steps, 0))
    run_end = np.minimum.accumulate(np.where(is_last, steps + 1, t)[::-1])[::-1]
    pos = np.flatnonzero(certain)
    offset = pos - run_start[pos]  # steps since the run started
    length = run_end[pos] - run_start[pos]
    # Chunks are laid from the start of the run: [0, H), [H, 2H), ...; the last one is shorter.
    chunk_end = np.minimum((offset // horizon + 1) * horizon, length)
    span[pos] = chunk_end - offset
    return span


def segment_episode(
    uncertainty: np.ndarray, rewards: np.ndarray, eps: float, min_uncertain: int, horizon: int
) -> Segmentation:
    """Segment one episode given its u_t [T] and rewards [T]."""
    uncertain_step = np.asarray(uncertainty) > eps
    parts = uncertain_parts(uncertain_step, min_uncertain)
    span = spans_from_parts(parts, horizon)
    return Segmentation(
        uncertain_step=uncertain_step,
        in_uncertain_part=parts,
        span=span,
        truncated_return=truncated_returns(rewards, span),
    )


def fixed_horizon_episode(rewards: np.ndarray, horizon: int) -> Segmentation:
    """The fixed-horizon ablation: every H steps a new chunk, no uncertainty."""
    t = len(rewards)
    none = np.zeros(t, dtype=bool)
    span = spans_from_parts(none, horizon)
    return Segmentation(none, none, span, truncated_returns(rewards, span))


def segment_dataset(
    packed: PackedDataset, u: np.ndarray, eps: float, seg: SegmentationConfig
) -> dict[str, np.ndarray]:
    """Segment every episode of ``packed`` given u_t [N]: the labels of each step, [N] each."""
    parts: dict[str, list[np.ndarray]] = {
        "uncertain_step": [],
        "in_uncertain_part": [],
        "span": [],
        "truncated_return": [],
    }
    for u_ep, r_ep in zip(packed.per_episode(u), packed.per_episode(packed.rewards), strict=True):
        if seg.mode == "fixed":
            s = fixed_horizon_episode(r_ep, seg.horizon)
        else:
            s = segment_episode(u_ep, r_ep, eps, seg.min_uncertain, seg.horizon)
        for key in parts:
            parts[key].append(getattr(s, key))
    return {k: np.concatenate(v) for k, v in parts.items()}


def span_statistics(
    span: np.ndarray, truncated_return: np.ndarray, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std [H + 1] of R^h over the certain steps at each span h (index 0: the dummy,
    mean 0, std 1), for the policy to standardise R^h per span.

    A span no step has borrows the statistics of the nearest span that has some; every std is
    at least a tenth of the pooled std of R^h, so that a span whose R^h barely varies (one
    outcome in the data) does not blow a small test-time difference up.
    """
    span = np.asarray(span, dtype=np.int64)
    values = np.asarray(truncated_return, dtype=np.float64)
    certain = span > 0
    mean, std = np.zeros(horizon + 1), np.ones(horizon + 1)
    if not certain.any():
        return mean, std
    floor = max(0.1 * float(values[certain].std()), 1e-6)
    count = np.bincount(span[certain], minlength=horizon + 1).astype(np.float64)
    total = np.bincount(span[certain], weights=values[certain], minlength=horizon + 1)
    square = np.bincount(span[certain], weights=values[certain] ** 2, minlength=horizon + 1)
    seen = np.flatnonzero(count[1:] > 0) + 1
    m = total[seen] / count[seen]
    s = np.sqrt(np.maximum(square[seen] / count[seen] - m**2, 0.0))
    nearest = nearest_seen_span(seen, horizon)
    mean[1:], std[1:] = m[nearest], np.maximum(s[nearest], floor)
    return mean, std


def nearest_seen_span(seen: np.ndarray, horizon: int) -> np.ndarray:
    """[H] for each span 1..H, the index in ``seen`` (sorted spans that have steps) of the
    nearest one (ties: the shorter), so a span no step has borrows from it."""
    h = np.arange(1, horizon + 1)
    return np.abs(h[:, None] - np.asarray(seen)[None, :]).argmin(axis=1)


def typical_reset_span(span: np.ndarray, horizon: int, share: float = 0.1) -> int:
    """The longest span that ``share`` of the certain chunks reach (0 if there is none).

    A chunk starts where the countdown does not continue the previous step's (h_t != h_{t-1} - 1)
    and its length is its first h. The planner resets to this span instead of H when certain
    parts in the data are shorter than H, so it never asks for a span the policy did not see.
    """
    span = np.asarray(span, dtype=np.int64)
    prev = np.concatenate([[0], span[:-1]])
    starts = (span > 0) & (span != prev - 1)
    lengths = np.sort(span[starts])[::-1]
    if lengths.size == 0:
        return 0
    return int(min(horizon, lengths[max(int(np.ceil(share * lengths.size)) - 1, 0)]))


def hold_coverage(
    flags: np.ndarray, in_part: np.ndarray, episode_id: np.ndarray, holds: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per hold h [len(holds)]: the share of training steps in uncertain parts that a planner
    holding the dummy token h steps after each flag would cover, and the share of certain
    steps it would cover too.

    The hold is the segmentation's own rule applied to test-time flags: a step is covered iff
    some flag lies at most h - 1 steps before it in its episode (``uncertain_parts``).
    flags, in_part, episode_id: [N] over the flat steps of whole episodes.
    """
    starts = np.flatnonzero(np.diff(episode_id, prepend=episode_id[0] - 1))
    episodes = np.split(np.arange(len(flags)), starts[1:])
    parts, certain = np.empty(len(holds)), np.empty(len(holds))
    for i, h in enumerate(holds):
        covered = np.concatenate([uncertain_parts(flags[e], int(h)) for e in episodes])
        parts[i] = covered[in_part].mean() if in_part.any() else 1.0
        certain[i] = covered[~in_part].mean() if (~in_part).any() else 0.0
    return parts, certain

"""Segmentation into certain / uncertain parts, against a loop written from docs/method.md §2."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from unrest.uncertainty.segment import (
    fixed_horizon_episode,
    segment_episode,
    spans_from_parts,
    uncertain_parts,
)


def reference_segmentation(
    u: list[float], rewards: list[float], eps: float, c: int, horizon: int
) -> tuple[list[bool], list[bool], list[int], list[float]]:
    """docs/method.md §2, step by step.

    Scan forward. An uncertain part opens at an uncertain step (u_t > eps) and closes after
    c - 1 consecutive certain steps (which belong to it). A certain part starts at a certain
    step outside an uncertain part and runs until the next uncertain step; it is cut into
    chunks of at most H steps from its start, each counting down ..., 2, 1.
    """
    n = len(u)
    uncertain_step = [x > eps for x in u]
    in_part = [False] * n
    open_part, certain_run = False, 0
    for t in range(n):
        if uncertain_step[t]:
            in_part[t] = True
            certain_run = 0
            open_part = c > 1  # with c = 1 the part closes at once
        elif open_part:
            in_part[t] = True
            certain_run += 1
            if certain_run == c - 1:
                open_part = False
    # certain parts: maximal runs of steps outside uncertain parts
    span = [0] * n
    t = 0
    while t < n:
        if in_part[t]:
            t += 1
            continue
        end = t
        while end < n and not in_part[end]:
            end += 1
        for chunk_start in range(t, end, horizon):
            chunk_end = min(chunk_start + horizon, end)
            for k in range(chunk_start, chunk_end):
                span[k] = chunk_end - k
        t = end
    truncated = [sum(rewards[t : t + span[t]]) for t in range(n)]
    return uncertain_step, in_part, span, truncated


episodes = st.integers(min_value=1, max_value=80).flatmap(
    lambda n: st.tuples(
        st.lists(st.floats(0.0, 5.0, allow_nan=False), min_size=n, max_size=n),
        st.lists(st.floats(-10.0, 10.0, allow_nan=False), min_size=n, max_size=n),
    )
)


@settings(max_examples=300, deadline=None)
@given(
    episode=episodes,
    eps=st.floats(0.0, 5.0, allow_nan=False),
    c=st.integers(1, 25),
    horizon=st.integers(1, 30),
)
def test_segment_episode_matches_reference(episode, eps: float, c: int, horizon: int) -> None:
    u, rewards = episode
    seg = segment_episode(np.array(u), np.array(rewards), eps, c, horizon)
    ref_step, ref_part, ref_span, ref_trunc = reference_segmentation(u, rewards, eps, c, horizon)
    np.testing.assert_array_equal(seg.uncertain_step, ref_step)
    np.testing.assert_array_equal(seg.in_uncertain_part, ref_part)
    np.testing.assert_array_equal(seg.span, ref_span)
    np.testing.assert_allclose(seg.truncated_return, ref_trunc, atol=1e-9)
    # the building blocks on their own
    np.testing.assert_array_equal(uncertain_parts(np.array(ref_step, bool), c), ref_part)
    np.testing.assert_array_equal(spans_from_parts(np.array(ref_part, bool), horizon), ref_span)


@settings(max_examples=300, deadline=None)
@given(
    flags=st.lists(st.booleans(), min_size=1, max_size=120),
    c=st.integers(1, 25),
    horizon=st.integers(1, 30),
    seed=st.integers(0, 2**16),
)
def test_segmentation_invariants(flags: list[bool], c: int, horizon: int, seed: int) -> None:
    rewards = np.random.default_rng(seed).normal(size=len(flags))
    u = np.where(flags, 2.0, 0.0)
    seg = segment_episode(u, rewards, 1.0, c, horizon)
    n = len(flags)
    part, span, step = seg.in_uncertain_part, seg.span, seg.uncertain_step
    np.testing.assert_array_equal(step, flags)
    # every uncertain step lies in an uncertain part
    assert np.all(part[step])
    # uncertain parts: at least c long unless the episode ends; they open at an uncertain
    # step and their last c - 1 steps are certain (again unless the episode ends)
    t = 0
    while t < n:
        if not part[t]:
            t += 1
            continue
        end = t
        while end < n and part[end]:
            end += 1
        assert step[t], "an uncertain part opens at an uncertain step"
        if end < n:
            assert end - t >= c
            assert not np.any(step[end - (c - 1) : end])
            assert np.flatnonzero(step[t:end]).max() + t == end - c
        t = end
    # h = 0 exactly in uncertain parts; in certain parts 1 <= h <= H
    np.testing.assert_array_equal(span == 0, part)
    assert np.all(span <= horizon)
    # inside a certain part h counts down by one; a chunk starts after h = 1 or a part boundary
    for t in range(1, n):
        if not part[t] and not part[t - 1]:
            assert span[t] == span[t - 1] - 1 or (span[t - 1] == 1 and span[t] >= 1)
    for t in range(n):
        if span[t] > 1:
            assert t + 1 < n and span[t + 1] == span[t] - 1
        if span[t] == 1 and t + 1 < n and not part[t + 1]:
            assert span[t + 1] >= 1  # a new chunk of the same certain part
    # R^h_t is the sum of the next h_t rewards, 0 in uncertain parts
    for t in range(n):
        assert seg.truncated_return[t] == pytest.approx(rewards[t : t + span[t]].sum(), abs=1e-9)
    assert np.all(seg.truncated_return[part] == 0.0)


def test_segmentation_worked_example() -> None:
    # steps:     0  1  2  3  4  5  6  7  8  9 10 11
    flags = [0, 1, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0]
    u = np.array(flags, float) * 4.0
    rewards = np.arange(12, dtype=float)
    seg = segment_episode(u, rewards, eps=3.0, min_uncertain=3, horizon=3)
    assert seg.in_uncertain_part.astype(int).tolist() == [0, 1, 1, 1, 0, 1, 1, 1, 0, 0, 0, 0]
    assert seg.span.tolist() == [1, 0, 0, 0, 1, 0, 0, 0, 3, 2, 1, 1]
    assert seg.truncated_return.tolist() == [0, 0, 0, 0, 4, 0, 0, 0, 8 + 9 + 10, 9 + 10, 10, 11]
    # u_t == eps is certain: "uncertain when u_t > eps"
    assert not segment_episode(np.array([3.0]), np.zeros(1), 3.0, 2, 5).uncertain_step[0]
    # an uncertain step inside a part extends it
    parts = uncertain_parts(np.array([1, 0, 1, 0, 0, 0, 0], bool), 3)
    assert parts.astype(int).tolist() == [1, 1, 1, 1, 1, 0, 0]
    # the part is cut by the episode's end
    assert uncertain_parts(np.array([0, 0, 1, 0], bool), 5).astype(int).tolist() == [0, 0, 1, 1]


def test_fixed_horizon_segmentation() -> None:
    rewards = np.ones(7)
    seg = fixed_horizon_episode(rewards, 3)
    assert seg.span.tolist() == [3, 2, 1, 3, 2, 1, 1]
    assert seg.truncated_return.tolist() == [3, 2, 1, 3, 2, 1, 1]
    assert not seg.in_uncertain_part.any() and not seg.uncertain_step.any()
    assert spans_from_parts(np.ones(4, bool), 2).tolist() == [0, 0, 0, 0]

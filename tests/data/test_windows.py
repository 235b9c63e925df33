"""Returns, context windows and packing, against plain Python loops."""

from __future__ import annotations

import numpy as np
import pytest

from unrest.data.episode import EpisodeDataset
from unrest.data.windows import (
    gather,
    history_index,
    pack,
    returns_to_go,
    scale_actions,
    truncated_returns,
    unscale_actions,
    window_index,
)
from unrest.methods.batches import random_windows, truncated_targets


def loop_returns(rewards: np.ndarray, discount: float) -> np.ndarray:
    out = np.zeros(len(rewards))
    for t in range(len(rewards)):
        out[t] = sum(discount ** (k - t) * float(rewards[k]) for k in range(t, len(rewards)))
    return out


def loop_truncated(rewards: np.ndarray, spans: np.ndarray) -> np.ndarray:
    out = np.zeros(len(rewards))
    for t in range(len(rewards)):
        for k in range(t, min(t + int(spans[t]), len(rewards))):
            out[t] += float(rewards[k])
    return out


@pytest.mark.parametrize("discount", [0.0, 0.5, 0.95, 0.99, 1.0])
@pytest.mark.parametrize("length", [1, 2, 17, 60])
def test_returns_to_go_against_loop(discount: float, length: int) -> None:
    rewards = np.random.default_rng(length).normal(size=length).astype(np.float32)
    got = returns_to_go(rewards, discount)
    assert got.shape == (length,) and got.dtype == np.float64
    np.testing.assert_allclose(got, loop_returns(rewards, discount), rtol=1e-10, atol=1e-10)


def test_returns_to_go_undiscounted_is_reverse_cumsum() -> None:
    r = np.array([1.0, -2.0, 3.0, 0.5])
    np.testing.assert_allclose(returns_to_go(r, 1.0), [2.5, 1.5, 3.5, 0.5])


def test_truncated_returns_against_loop() -> None:
    rng = np.random.default_rng(3)
    for length in (1, 5, 30):
        rewards = rng.normal(size=length)
        # spans incl. 0 and reaching past the episode's end
        spans = rng.integers(0, length + 5, size=length)
        spans[-1] = length + 10
        spans[0] = 0
        got = truncated_returns(rewards, spans)
        np.testing.assert_allclose(got, loop_truncated(rewards, spans), atol=1e-10)
        assert got[0] == 0.0
        if length > 1:  # the last step's span runs past the end: just r_T
            assert got[-1] == pytest.approx(rewards[-1])
    with pytest.raises(ValueError):
        truncated_returns(np.ones(3), np.array([1, -1, 0]))


def _loop_window(packed, start: int, context: int):
    end = int(packed.episode_end[start])
    index, mask = [], []
    for k in range(context):
        i = start + k
        mask.append(i < end)
        index.append(min(i, end - 1))
    return index, mask


def test_window_index_and_gather_against_loop(box_dataset: EpisodeDataset) -> None:
    packed = pack(box_dataset)
    context = 5
    starts = np.arange(packed.n_steps)
    w = window_index(packed, starts, context)
    states = gather(packed.states, w)
    rewards = gather(packed.rewards, w)
    assert w.index.shape == w.mask.shape == (packed.n_steps, context)
    assert states.shape == (packed.n_steps, context, 3)
    for b, start in enumerate(starts):
        index, mask = _loop_window(packed, int(start), context)
        assert list(w.index[b]) == index
        assert list(w.mask[b]) == mask
        for k in range(context):
            ep = packed.episode_id[start]
            # never crosses into the next episode
            assert packed.episode_id[w.index[b, k]] == ep
            if mask[k]:
                np.testing.assert_array_equal(states[b, k], packed.states[start + k])
                assert rewards[b, k] == packed.rewards[start + k]
            else:
                assert np.all(states[b, k] == 0) and rewards[b, k] == 0
    # the mask is a prefix: padding is on the right only
    assert np.all(np.diff(w.mask.astype(int), axis=1) <= 0)


def test_history_index_against_loop(box_dataset: EpisodeDataset) -> None:
    packed = pack(box_dataset)
    for context in (1, 3, 10):
        w, read = history_index(packed, context)
        states = gather(packed.states, w)
        for t in range(packed.n_steps):
            ep_start = int(packed.episode_start[t])
            start = max(ep_start, t - context + 1)
            assert w.index[t, 0] == start
            assert read[t] == min(t - ep_start, context - 1)
            # the window holds steps start..t in order, and step t at the read position
            for k, step in enumerate(range(start, t + 1)):
                assert w.mask[t, k]
                np.testing.assert_array_equal(states[t, k], packed.states[step])
            assert w.index[t, read[t]] == t
            index, mask = _loop_window(packed, start, context)
            assert list(w.index[t]) == index and list(w.mask[t]) == mask


def test_pack_flat_layout(box_dataset: EpisodeDataset) -> None:
    packed = pack(box_dataset)
    lengths = [len(ep) for ep in box_dataset.episodes]
    assert packed.n_steps == sum(lengths) == len(box_dataset)
    flat = 0
    for e, ep in enumerate(box_dataset.episodes):
        for k in range(len(ep)):
            assert packed.episode_id[flat] == e
            assert packed.episode_start[flat] == flat - k
            assert packed.episode_end[flat] == flat - k + len(ep)
            assert packed.timestep[flat] == k
            assert packed.rewards[flat] == ep.rewards[k]
            np.testing.assert_allclose(
                packed.states[flat],
                (ep.states[k] - packed.norm.obs_mean) / packed.norm.obs_std,
                rtol=1e-5,
                atol=1e-5,
            )
            flat += 1
    # normalised states: zero mean, unit std per feature
    np.testing.assert_allclose(packed.states.mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(packed.states.std(0), 1, atol=1e-4)
    # per-episode returns
    rets = packed.per_episode(packed.returns(0.9))
    for ep, r in zip(box_dataset.episodes, rets, strict=True):
        np.testing.assert_allclose(r, loop_returns(ep.rewards, 0.9), rtol=1e-6, atol=1e-6)


def test_pack_scales_box_actions(box_dataset: EpisodeDataset) -> None:
    packed = pack(box_dataset)
    raw = np.concatenate([ep.actions for ep in box_dataset.episodes])
    low, high = np.array([-2.0, 0.0]), np.array([2.0, 4.0])
    expected = 2 * (raw - low) / (high - low) - 1
    np.testing.assert_allclose(packed.actions, expected, atol=1e-6)
    np.testing.assert_allclose(packed.action_targets, expected, atol=1e-6)
    assert packed.actions.dtype == np.float32
    assert packed.actions.min() >= -1 and packed.actions.max() <= 1
    # the bounds map to -1 and 1, and unscale inverts
    np.testing.assert_allclose(scale_actions(np.stack([low, high]), low, high), [[-1, -1], [1, 1]])
    np.testing.assert_allclose(unscale_actions(packed.actions, low, high), raw, atol=1e-5)


def test_pack_one_hots_discrete(discrete_dataset: EpisodeDataset) -> None:
    packed = pack(discrete_dataset)
    raw = np.concatenate([ep.actions for ep in discrete_dataset.episodes])
    assert packed.actions.shape == (len(raw), 3)
    assert packed.action_targets.dtype == np.int64
    np.testing.assert_array_equal(packed.action_targets, raw)
    for i, a in enumerate(raw):
        row = np.zeros(3, np.float32)
        row[a] = 1.0
        np.testing.assert_array_equal(packed.actions[i], row)


def test_truncated_targets_stay_inside_the_episode(box_dataset: EpisodeDataset) -> None:
    packed = pack(box_dataset)
    rng = np.random.default_rng(0)
    index = rng.integers(0, packed.n_steps, size=200)
    spans = rng.integers(1, 15, size=200)
    got = truncated_targets(packed, index, spans)
    for i, h, value in zip(index, spans, got, strict=True):
        end = min(i + h, packed.episode_end[i])
        assert value == pytest.approx(float(packed.rewards[i:end].astype(np.float64).sum()))
    w = random_windows(packed, np.random.default_rng(1), batch=64, context=4)
    assert w.index.shape == (64, 4)
    assert np.all(packed.episode_id[w.index] == packed.episode_id[w.index[:, :1]])

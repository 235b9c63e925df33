"""Interval estimates: the stratified bootstrap and paired differences behave as they should."""

from __future__ import annotations

import numpy as np
import pytest

from unrest.evaluation.statistics import episode_scores, interval, paired_matrix, score_matrix


def test_the_interval_covers_the_mean_at_about_its_level() -> None:
    rng = np.random.default_rng(0)
    hits = 0
    for trial in range(60):
        scores = rng.normal(1.0, 2.0, size=(40, 3))
        estimate = interval(scores, seed=trial, reps=400)
        assert estimate.low < estimate.mean < estimate.high
        hits += estimate.low <= 1.0 <= estimate.high
    assert 0.85 <= hits / 60 <= 1.0


def test_strata_are_kept_apart() -> None:
    # Seed 0 always scores 0 and seed 1 always 10: resampling episodes within each seed never
    # moves the mean, where pooling the seeds would.
    scores = np.stack([np.zeros(30), np.full(30, 10.0)], axis=1)
    estimate = interval(scores, reps=300)
    assert (estimate.mean, estimate.low, estimate.high) == pytest.approx((5.0, 5.0, 5.0))


def test_pairing_cancels_what_the_routes_share() -> None:
    rng = np.random.default_rng(1)
    route = rng.normal(0.0, 10.0, size=(50, 3))  # hard and easy routes, shared by both methods
    a = {s: {e: route[e, s] + 1.0 + rng.normal(0, 0.3) for e in range(50)} for s in range(3)}
    b = {s: {e: route[e, s] for e in range(50)} for s in range(3)}
    paired = interval(paired_matrix(a, b), reps=500)
    unpaired_a, unpaired_b = (
        interval(score_matrix(a), reps=500),
        interval(score_matrix(b), reps=500),
    )
    assert paired.excludes_zero and paired.low < 1.0 < paired.high
    assert paired.high - paired.low < 0.2 * (unpaired_a.high - unpaired_a.low)
    assert unpaired_a.low < unpaired_b.high  # unpaired, the two methods' CIs overlap


def test_episode_scores_keep_the_pairs_and_drop_failures() -> None:
    rows = [
        {"entry": "A", "train_seed": 1, "episode": 0, "x": 2.0},
        {"entry": "A", "train_seed": 1, "episode": 1, "x": 4.0, "failed": True},
        {"entry": "B", "train_seed": 1, "episode": 0, "x": 1.0},
        {"entry": "B", "train_seed": 1, "episode": 1, "x": 3.0},
    ]
    a, b = episode_scores(rows, "x", entry="A"), episode_scores(rows, "x", entry="B")
    assert a == {1: {("", 0): 2.0}} and b == {1: {("", 0): 1.0, ("", 1): 3.0}}
    np.testing.assert_array_equal(paired_matrix(a, b), [[1.0]])


def test_episode_scores_keep_each_weathers_episodes_apart() -> None:
    # A scenario's weathers each count their episodes from 0 (one results file per weather).
    rows = [
        {"entry": e, "train_seed": 1, "weather": w, "episode": i, "x": x + (e == "A")}
        for e in ("A", "B")
        for w, x0 in (("WetNoon", 0.0), ("ClearSunset", 10.0))
        for i, x in enumerate((x0, x0 + 1.0))
    ]
    a, b = episode_scores(rows, "x", entry="A"), episode_scores(rows, "x", entry="B")
    assert sorted(b[1].values()) == [0.0, 1.0, 10.0, 11.0]
    assert score_matrix(a).shape == (4, 1)
    np.testing.assert_array_equal(paired_matrix(a, b), np.ones((4, 1)))


def test_an_interval_is_the_same_for_the_same_seed_and_leaves_numpy_as_it_was() -> None:
    # rliable resamples from numpy's global generator, whatever random_state it is given.
    scores = np.random.default_rng(0).normal(size=(10, 2))
    np.random.seed(7)
    before = np.random.get_state()[1].copy()
    assert interval(scores, seed=3) == interval(scores, seed=3)
    assert interval(scores, seed=3) != interval(scores, seed=4)
    assert np.array_equal(np.random.get_state()[1], before)

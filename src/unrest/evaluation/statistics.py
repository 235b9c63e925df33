"""Interval estimates for per-episode results: stratified bootstrap CIs and paired differences.

Every estimate reads a score matrix ``[episodes, seeds]``: the training seeds are the strata
and the evaluation episodes of a seed are resampled with replacement within it (rliable's
``StratifiedBootstrap``, Agarwal et al. 2021, https://arxiv.org/abs/2108.13264, with its
"runs" axis holding our episodes and its "tasks" axis our seeds). A paired difference
subtracts two methods' scores on the same (seed, episode) first, so the spread the routes
share cancels: every method of a benchmark drives the same routes, seeds and traffic.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

LEVEL = 0.95
REPS = 2000


@dataclass(frozen=True)
class Interval:
    """A mean and its CI; ``n`` is episodes x seeds."""

    mean: float
    low: float
    high: float
    n: int

    @property
    def excludes_zero(self) -> bool:
        return self.low > 0.0 or self.high < 0.0

    def cell(self, digits: int = 2) -> str:
        return f"{self.mean:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"


@contextlib.contextmanager
def seeded_numpy(seed: int) -> Iterator[None]:
    """numpy's global generator seeded for the block, and restored after it. rliable's
    ``StratifiedBootstrap.update_indices`` draws its resamples from ``np.random.choice``, not
    from the ``random_state`` it is given (rliable 1.2 with arch 7), so only the global
    generator makes its intervals reproducible."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def interval(scores: np.ndarray, seed: int = 0, reps: int = REPS) -> Interval:
    """Mean of ``scores`` [episodes, seeds] and its stratified bootstrap CI."""
    from rliable import library as rly

    scores = np.asarray(scores, dtype=np.float64)
    if scores.size == 0:
        raise ValueError("no scores to estimate from")
    with seeded_numpy(seed):
        point, ci = rly.get_interval_estimates(
            {"m": scores},
            lambda x: np.array([x.mean()]),
            reps=reps,
            confidence_interval_size=LEVEL,
            random_state=np.random.RandomState(seed),
        )
    return Interval(float(point["m"][0]), float(ci["m"][0, 0]), float(ci["m"][1, 0]), scores.size)


# An episode of a benchmark is its weather and its index in that weather's results file: each
# weather's file counts its episodes from 0, so the index alone would merge a scenario's
# weathers (and keep only the last one read).
EpisodeKey = tuple[str, int]


def score_matrix(scores: Mapping[int, Mapping[Any, float]]) -> np.ndarray:
    """{seed: {episode: score}} -> [episodes, seeds], keeping the episodes every seed has (so
    the strata are equal-sized, as the bootstrap needs; a failed episode drops out)."""
    seeds = sorted(scores)
    if not seeds:
        return np.zeros((0, 0))
    n = min(len(scores[s]) for s in seeds)
    return np.array([[scores[s][e] for e in sorted(scores[s])[:n]] for s in seeds]).T


def paired_matrix(
    a: Mapping[int, Mapping[Any, float]], b: Mapping[int, Mapping[Any, float]]
) -> np.ndarray:
    """[episodes, seeds] of a - b over the (seed, episode) pairs both have."""
    both = {
        s: {e: a[s][e] - b[s][e] for e in sorted(set(a[s]) & set(b[s]))}
        for s in sorted(set(a) & set(b))
    }
    return score_matrix({s: d for s, d in both.items() if d})


def episode_scores(
    rows: Iterable[Mapping[str, Any]], key: str, scale: float = 1.0, **where: Any
) -> dict[int, dict[EpisodeKey, float]]:
    """{train_seed: {(weather, episode): scale * row[key]}} of the rows matching ``where``
    (e.g. ``entry="UNREST", scenario="train_town"``), failed episodes left out."""
    out: dict[int, dict[EpisodeKey, float]] = {}
    for r in rows:
        if r.get("failed") or any(r.get(k) != v for k, v in where.items()):
            continue
        value = r.get(key)
        if isinstance(value, bool | int | float):
            episodes = out.setdefault(int(r["train_seed"]), {})
            episode = (str(r.get("weather", "")), int(r.get("episode", len(episodes))))
            episodes[episode] = scale * float(value)
    return out

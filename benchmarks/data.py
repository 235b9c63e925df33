"""Synthetic state sets for the nearest-neighbour benchmark.

``uniform``: i.i.d. uniform points, the hardest case for any index (no structure at all).
``driving``: a Gaussian mixture shaped like driving states (docs/method.md §8): a few dozen modes
(situations: cruising, following, stopping at a light...), each spread along a handful of
directions (speeds, gaps and the smooth curve of the next waypoints move together), plus
"absent object" dimensions pinned at their default maximum in part of the modes, then
standardised per dimension as the planner's normalised states are.
``town``: real observations of ``unrest/Town-v0`` from a dataset file (``unrest collect``),
normalised with the dataset's statistics as the planner's are; the queries come from
episodes held out of the index (the planner meets states it has not stored).
"""

from __future__ import annotations

import functools

import numpy as np


def uniform_states(n: int, d: int, rng: np.random.Generator) -> np.ndarray:
    return rng.random((n, d), dtype=np.float32)


def _draw(n: int, d: int, rng: np.random.Generator, modes: int, rank: int) -> np.ndarray:
    # Fixed mixture parameters (seeded apart from the sample), so queries drawn later come
    # from the same distribution as the indexed states.
    prm = np.random.default_rng(12345)
    centres = prm.normal(scale=3.0, size=(modes, d))
    bases = prm.normal(size=(modes, rank, d)) * prm.uniform(0.3, 1.5, size=(modes, rank, 1))
    absent = prm.random((modes, d)) < 0.25  # objects absent in this situation
    weights = prm.dirichlet(np.ones(modes) * 2.0)
    comp = rng.choice(modes, size=n, p=weights)
    latent = rng.normal(size=(n, rank))
    x = centres[comp] + np.einsum("nr,nrd->nd", latent, bases[comp])
    x += rng.normal(scale=0.05, size=(n, d))
    return np.where(absent[comp], 10.0, x)  # the documented default maximum


@functools.cache
def _moments(d: int, modes: int, rank: int) -> tuple[np.ndarray, np.ndarray]:
    ref = _draw(50_000, d, np.random.default_rng(999), modes, rank)
    return ref.mean(0), ref.std(0) + 1e-6


def driving_states(
    n: int, d: int, rng: np.random.Generator, modes: int = 48, rank: int = 6
) -> np.ndarray:
    # Standardised with the moments of a fixed reference sample, the same for every call.
    mean, std = _moments(d, modes, rank)
    return ((_draw(n, d, rng, modes, rank) - mean) / std).astype(np.float32)


def query_states(kind: str, d: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """Queries like a planner's: fresh draws of the same distribution as the states."""
    return uniform_states(n, d, rng) if kind == "uniform" else driving_states(n, d, rng)


def make_states(kind: str, n: int, d: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return uniform_states(n, d, rng) if kind == "uniform" else driving_states(n, d, rng)


def town_states(path: str, n: int, n_queries: int) -> tuple[np.ndarray, np.ndarray]:
    """Indexed states (the first ``n`` of all but the last tenth of the episodes) and query
    states (drawn from that held-out tenth) of a town dataset, normalised."""
    from unrest.data.io import load_dataset

    dataset = load_dataset(path)
    norm = dataset.norm_stats()
    episodes = dataset.episodes
    held_out = max(1, len(episodes) // 10)
    stored = np.concatenate([e.observations[:-1] for e in episodes[:-held_out]])[:n]
    fresh = np.concatenate([e.observations[:-1] for e in episodes[-held_out:]])
    pick = np.random.default_rng(1).choice(
        len(fresh), size=min(n_queries, len(fresh)), replace=False
    )
    return norm.normalize(stored), norm.normalize(fresh[pick])

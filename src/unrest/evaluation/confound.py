"""The data check run before any training (``unrest info --confound``): is there a confound
for return conditioning to be misled by?

A return-conditioned policy learns the action given the state *and* the return. It can only be
misled by luck where, at a given state, the action still goes with the return: the lucky
gambles of the toy junction (``unrest.envs.toy_driving``), where the data's highest returns
are all gambles that happened to meet a cautious cross vehicle. Where the return adds nothing
about the action given the state, DT and BC learn the same policy.

Every quantity is a residual *given the state*: the action (each dimension), the return-to-go
(undiscounted, to the episode's end) and the ``horizon``-step return (the sum of the next
``horizon`` rewards, cut at the episode's end), each minus its cross-fitted kNN regression on
the normalised state. Cross-fitting is by episode (``episode_folds``): a step's prediction
reads only episodes of other folds, so its own episode, whose return it shares, cannot
predict it (a step's neighbours are mostly its own episode's steps).

Per decision context (``contexts``: the toy's junction approach and free road; the town's
light, stop, junction approach and free road, read from the raw observation; ``all`` for
every dataset) and per action dimension and return, the report gives

* ``correlation``: Pearson's r between the action's and the return's residuals, signed;
* ``explained_share``: the share of the action residual that the return residual explains
  given the state: among each step's 5k nearest states of other folds, the mean action
  residual of the k whose return residuals are nearest its own against the mean of all 5k,
  as 1 - the ratio of their mean squared errors (``errors_given_return``). It catches a link
  that is not linear: the toy's gambles end in the best and the worst returns, so their
  linear correlation is small;
* ``of_action_variance``: ``explained_share`` as a share of the action's whole variance there;
* ``high_return_shift``: the mean action residual of the steps whose return residual lies in
  the top ``top_share`` of the context, in units of the action residual's std: what asking for
  a high return asks the action to do;
* ``link``: sqrt(max(explained_share, 0)), on the scale of a correlation;
  ``links_above_threshold`` names each (context, action, return) whose link reaches
  ``CONFOUND_LINK`` (issue 25's 0.3). Issue 25 asks for two before training: the return with
  bold gaps at junctions, and the h-step return with the speed on the free road.

A link says that return conditioning has something to act on; it does not say whether the
return's variation there is luck (the toy's gambles, a hidden draw such as
``cross_aggressive`` moving the return) or skill (a faster driver finishing sooner, which the
toy's careful drivers show as strongly): ``hidden_draws`` and the sign of ``correlation``
against ``high_return_shift`` tell them apart where the data records the draws. Where every
link is small, DT and BC learn the same policy and there is nothing to be misled by.

``hidden_draws``: per episode, every recorded info entry that is constant within each episode
(a hidden draw the dataset kept, e.g. the toy's ``cross_aggressive``), against the episode
return. ``return_vs_length``: the correlation of the episode return with its length.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, replace
from typing import Any

import numpy as np

from unrest.config import ConfigError
from unrest.config.confound import ConfoundConfig
from unrest.data.episode import EpisodeDataset
from unrest.data.windows import PackedDataset, pack
from unrest.envs.toy_driving import ToyDrivingConfig

CONFOUND_LINK = 0.3
"""A link (the square root of the explained share) at least this large is listed (issue 25)."""

# A stop line, light or leader this close is what the town's driving decides on: the autopilot
# plans its stops from ~25 m (permissive greens) and its braking reaches 30 m at town speeds.
APPROACH_DISTANCE = 30.0


# ---------------------------------------------------------------------------------------------
# Decision contexts: [T, obs_dim] raw observations -> {name: [T] bool}


def _toy_contexts(obs: np.ndarray) -> dict[str, np.ndarray]:
    c = ToyDrivingConfig()  # the default geometry: a dataset records no env overrides
    visible = obs[:, 2] > 0.5
    # The decision window: the cross vehicle in view, still at its cruise speed (its type not
    # yet shown by braking or accelerating), the ego short of the box. Slow and wait, or keep
    # the speed and gamble; the wait behind a vehicle that has shown its type is no gamble.
    approach = (
        visible & (obs[:, 5] == 0.0) & (obs[:, 3] > c.conflict_half) & (obs[:, 0] > c.conflict_half)
    )
    return {"junction_approach": approach, "free_road": ~visible}


def _town_contexts(obs: np.ndarray) -> dict[str, np.ndarray]:
    # Here, not at the top: the town package imports SUMO (the optional ``town`` extra).
    from unrest.envs.town.config import D_MAX, OBS_EXTENDED_NAMES, OBS_NAMES

    names = OBS_EXTENDED_NAMES if obs.shape[1] == len(OBS_EXTENDED_NAMES) else OBS_NAMES

    def near(name: str) -> np.ndarray:
        return obs[:, names.index(name)] < min(APPROACH_DISTANCE, D_MAX)

    light, stop = near("red_light_distance"), near("stop_sign_distance")
    out = {"light": light, "stop": stop}
    if names is OBS_EXTENDED_NAMES:  # only the extended observation sees every junction
        light = light | near("light_distance")
        stop = stop | near("stop_line_distance")
        junction = near("yield_distance") | (obs[:, names.index("in_junction")] > 0.5)
        out = {"light": light, "stop": stop, "junction_approach": junction | light | stop}
    busy = near("leader_distance") | near("pedestrian_distance")
    out["free_road"] = ~(busy | np.logical_or.reduce(list(out.values())))
    return out


CONTEXTS: dict[str, Callable[[np.ndarray], dict[str, np.ndarray]]] = {
    "unrest/ToyDriving-v0": _toy_contexts,
    "unrest/Town-v0": _town_contexts,
}
"""Env id -> its decision contexts; a dataset of another env (or none recorded) gets ``all``."""


def contexts(dataset: EpisodeDataset) -> dict[str, np.ndarray]:
    """{name: [N] bool} over the dataset's steps, ``all`` first."""
    n = len(dataset)
    out = {"all": np.ones(n, dtype=bool)}
    name_them = CONTEXTS.get(dataset.env_id)
    if name_them is not None:
        raw = np.concatenate([ep.states for ep in dataset.episodes])
        out.update(name_them(raw))
    return out


# ---------------------------------------------------------------------------------------------
# Residuals given the state


def episode_folds(episode_id: np.ndarray, folds: int, seed: int) -> np.ndarray:
    """[N] the fold of every step: whole episodes dealt round-robin in a random order."""
    n_episodes = int(episode_id.max()) + 1
    fold_of_episode = np.empty(n_episodes, dtype=np.int64)
    fold_of_episode[np.random.default_rng(seed).permutation(n_episodes)] = (
        np.arange(n_episodes) % folds
    )
    return fold_of_episode[episode_id]


def nearest(points: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    """[Q, k] rows of ``points`` [P, d] nearest each query, nearest first.

    Brute force on BLAS, a block of queries at a time: in the town's 37 dimensions a KD-tree
    degrades to brute force and is slower (50k states, 5 folds: 31 s a pass against 17 s on a
    loaded machine); ``knn.ExactIndex`` re-ranks each query on its own, for a planner's
    one-state latency.
    """
    x = np.ascontiguousarray(points, dtype=np.float32)
    sq = (x.astype(np.float64) ** 2).sum(axis=1).astype(np.float32)
    block = max(1, (1 << 24) // max(len(x), 1))  # <= 64 MB of scores
    out = np.empty((len(queries), k), dtype=np.int64)
    for lo in range(0, len(queries), block):
        scores = sq[None, :] - 2.0 * (queries[lo : lo + block].astype(np.float32) @ x.T)
        part = np.argpartition(scores, k - 1, axis=1)[:, :k] if k < len(x) else None
        if part is None:
            part = np.broadcast_to(np.arange(len(x)), (len(scores), len(x)))
        order = np.argsort(np.take_along_axis(scores, part, axis=1), axis=1, kind="stable")
        out[lo : lo + block] = np.take_along_axis(part, order, axis=1)
    return out


def other_fold_neighbours(states: np.ndarray, fold: np.ndarray, k: int) -> np.ndarray:
    """[N, k'] rows of the k nearest states of other folds to each state, nearest first
    (k' = k, or fewer where the other folds hold fewer states)."""
    k = min(k, int(min((fold != f).sum() for f in np.unique(fold))))
    out = np.empty((len(states), k), dtype=np.int64)
    for f in np.unique(fold):
        test, train = fold == f, np.flatnonzero(fold != f)
        out[test] = train[nearest(states[train], states[test], k)]
    return out


def cross_fitted_residuals(
    states: np.ndarray, targets: np.ndarray, fold: np.ndarray, neighbours: int
) -> np.ndarray:
    """targets [N, m] minus the mean target of each state's k nearest states in other folds."""
    return targets - targets[other_fold_neighbours(states, fold, neighbours)].mean(axis=1)


def errors_given_return(
    action_residuals: np.ndarray,
    return_residual: np.ndarray,
    pool: np.ndarray,
    neighbours: int,
) -> tuple[np.ndarray, np.ndarray]:
    """([N, m], [N, m]) squared errors of two fits of the action residuals [N, m] from the
    same ``pool`` [N, K] of each step's nearest states of other folds (K > k): the mean of the
    k of them whose return residuals are nearest the step's, and the mean of all K.

    The first knows the state and the return, the second the state alone; both read the same
    neighbourhood, so the state's own structure is matched alike (a kNN on the state and the
    return together would trade one for the other). A return that says nothing makes the
    first only noisier (~1/k against ~1/K of the residual's variance)."""
    gap = np.abs(return_residual[pool] - return_residual[:, None])  # [N, K]
    closest = np.argpartition(gap, neighbours - 1, axis=1)[:, :neighbours]
    given_return = action_residuals[np.take_along_axis(pool, closest, axis=1)].mean(axis=1)
    given_state = action_residuals[pool].mean(axis=1)
    return (action_residuals - given_return) ** 2, (action_residuals - given_state) ** 2


def _safe_correlation(a: np.ndarray, b: np.ndarray) -> float | None:
    if len(a) < 3 or a.std() < 1e-12 or b.std() < 1e-12:
        return None
    return float(np.corrcoef(a, b)[0, 1])


POOL = 5  # the return's fit picks k of each step's POOL x k nearest other-fold states
MIN_CONTEXT_STEPS = 20  # fewer steps than this in a context: no numbers for it


def link(
    action_residual: np.ndarray,
    return_residual: np.ndarray,
    errors: tuple[np.ndarray, np.ndarray],
    action: np.ndarray,
    top_share: float,
) -> dict[str, float | None]:
    """What the return's residual says about one action dimension's residual on one context's
    steps; ``errors`` are ``errors_given_return``'s columns for it (module docstring)."""
    a, r = action_residual, return_residual
    var_a = float(a.var())
    if len(a) < MIN_CONTEXT_STEPS or var_a < 1e-12:
        return dict.fromkeys(LINK_KEYS)
    explained = 1.0 - float(errors[0].mean()) / max(float(errors[1].mean()), 1e-12)
    top = r >= np.quantile(r, 1.0 - top_share)
    return {
        "correlation": _safe_correlation(a, r),
        "explained_share": explained,
        "of_action_variance": explained * var_a / max(float(action.var()), 1e-12),
        "high_return_shift": float((a[top].mean() - a.mean()) / np.sqrt(var_a)),
        "link": float(np.sqrt(max(explained, 0.0))),
    }


LINK_KEYS = ("correlation", "explained_share", "of_action_variance", "high_return_shift", "link")


def _r2(target: np.ndarray, residual: np.ndarray) -> float | None:
    var = float(target.var())
    return None if var < 1e-12 else 1.0 - float(residual.var()) / var


# ---------------------------------------------------------------------------------------------
# Hidden draws


def hidden_draws(dataset: EpisodeDataset) -> dict[str, dict[str, float | int | None]]:
    """{info key: its per-episode value's correlation with the episode return}, for every
    numeric per-step info entry that is constant within each episode (a per-episode draw)."""
    returns = np.array([ep.total_reward for ep in dataset.episodes])
    out: dict[str, dict[str, float | int | None]] = {}
    keys = set.intersection(*(set(ep.infos) for ep in dataset.episodes))
    for key in sorted(keys):
        values = [np.asarray(ep.infos[key]) for ep in dataset.episodes]
        numeric = all(v.ndim == 1 and v.dtype.kind in "biuf" and len(v) for v in values)
        if not numeric or any((v != v[0]).any() for v in values):
            continue
        per_episode = np.array([float(v[0]) for v in values])
        if per_episode.std() == 0:  # the same in every episode: no draw (the town's revealed)
            continue
        out[key] = {
            "episodes": len(per_episode),
            "mean": float(per_episode.mean()),
            "correlation_with_return": _safe_correlation(per_episode, returns),
        }
    return out


# ---------------------------------------------------------------------------------------------
# The check


ACTION_NAMES: dict[str, tuple[str, ...]] = {
    "unrest/ToyDriving-v0": ("speed_cmd",),
    "unrest/Town-v0": ("steering", "target_speed"),
}
"""Env id -> the names of its action dimensions; other datasets' read action_0, action_1..."""


def action_names(dataset: EpisodeDataset) -> list[str]:
    spec = dataset.action_spec
    n = spec.n if spec.is_discrete else spec.dim
    named = ACTION_NAMES.get(dataset.env_id, ())
    return list(named) if len(named) == n else [f"action_{i}" for i in range(n)]


def sample_episodes(dataset: EpisodeDataset, max_steps: int, seed: int) -> EpisodeDataset:
    """Whole episodes in a random order until ``max_steps`` steps (all with 0): the kNN
    regressions cost about steps^2 x obs_dim, and a town dataset holds ~233k steps."""
    lengths = np.array([len(ep) for ep in dataset.episodes])
    if max_steps == 0 or lengths.sum() <= max_steps:
        return dataset
    order = np.random.default_rng([seed, 3]).permutation(len(lengths))
    n = max(2, int(np.searchsorted(np.cumsum(lengths[order]), max_steps)) + 1)
    kept = tuple(dataset.episodes[i] for i in np.sort(order[:n]))
    return replace(dataset, episodes=kept)


def confound_check(
    dataset: EpisodeDataset, settings: ConfoundConfig | None = None
) -> dict[str, Any]:
    """The data check's report (module docstring): JSON-ready numbers, ``None`` where a
    context holds too few steps or a quantity does not vary."""
    settings = settings or ConfoundConfig()
    if settings.folds > dataset.n_episodes:
        raise ConfigError(
            f"{dataset.name}: {settings.folds} folds need at least as many episodes, it holds "
            f"{dataset.n_episodes}: the folds split episodes, never an episode's steps"
        )
    read = sample_episodes(dataset, settings.max_steps, settings.seed)
    packed: PackedDataset = pack(read)
    fold = episode_folds(packed.episode_id, settings.folds, settings.seed)
    returns = {
        "return_to_go": packed.returns(1.0),
        "h_step": packed.window_returns(settings.horizon),
    }
    actions = packed.actions.astype(np.float64)  # Box scaled to [-1, 1]; discrete one-hot
    targets = np.column_stack([actions, *returns.values()])
    pool = other_fold_neighbours(packed.states, fold, POOL * settings.neighbours)
    k = min(settings.neighbours, pool.shape[1])
    residuals = targets - targets[pool[:, :k]].mean(axis=1)
    act_res = residuals[:, : actions.shape[1]]
    ret_res = dict(zip(returns, residuals[:, actions.shape[1] :].T, strict=True))
    errors = {kind: errors_given_return(act_res, r, pool, k) for kind, r in ret_res.items()}
    names = action_names(read)
    report_contexts: dict[str, Any] = {}
    for context, mask in contexts(read).items():
        entry: dict[str, Any] = {
            "steps": int(mask.sum()),
            "episodes": int(np.unique(packed.episode_id[mask]).size),
            "state_explains_return": {
                k: _r2(v[mask], ret_res[k][mask]) if mask.any() else None
                for k, v in returns.items()
            },
            "links": {
                name: {
                    kind: link(
                        act_res[mask, j],
                        r[mask],
                        (errors[kind][0][mask, j], errors[kind][1][mask, j]),
                        actions[mask, j],
                        settings.top_share,
                    )
                    for kind, r in ret_res.items()
                }
                for j, name in enumerate(names)
            },
        }
        report_contexts[context] = entry
    lengths = np.array([len(ep) for ep in read.episodes], dtype=np.float64)
    episode_returns = np.array([ep.total_reward for ep in read.episodes])
    above = [
        {"context": context, "action": action, "return": kind, "link": numbers["link"]}
        for context, entry in report_contexts.items()
        for action, per_return in entry["links"].items()
        for kind, numbers in per_return.items()
        if numbers["link"] is not None and numbers["link"] >= CONFOUND_LINK
    ]
    return {
        "data": dataset.name,
        "env_id": dataset.env_id,
        "settings": asdict(settings),
        "steps": len(read),
        "episodes": read.n_episodes,
        "dataset_steps": len(dataset),
        "return_vs_length": _safe_correlation(episode_returns, lengths),
        "contexts": report_contexts,
        "hidden_draws": hidden_draws(read),
        "confound_threshold": CONFOUND_LINK,
        "links_above_threshold": above,
    }


def confound_table(report: dict[str, Any]) -> str:
    """The report's links as a short table, one row per context, action and return."""
    rows = [f"{'context':<18} {'steps':>7} {'action':<12} {'return':<13} "
            f"{'corr':>6} {'eta^2':>6} {'link':>5} {'top':>6}"]  # fmt: skip

    def num(v: float | None, width: int) -> str:
        return f"{'-':>{width}}" if v is None else f"{v:>{width}.2f}"

    for context, entry in report["contexts"].items():
        for action, per_return in entry["links"].items():
            for kind, n in per_return.items():
                rows.append(
                    f"{context:<18} {entry['steps']:>7} {action:<12} {kind:<13} "
                    f"{num(n['correlation'], 6)} {num(n['explained_share'], 6)} "
                    f"{num(n['link'], 5)} {num(n['high_return_shift'], 6)}"
                )
    draws = ", ".join(
        f"{k} {num(v['correlation_with_return'], 0).strip()}"
        for k, v in report["hidden_draws"].items()
    )
    rows.append(f"hidden draws vs return: {draws or 'none recorded'}")
    rows.append(f"return vs episode length: {num(report['return_vs_length'], 0).strip()}")
    found = [f"{a['context']}/{a['action']}/{a['return']}" for a in report["links_above_threshold"]]
    rows.append(
        f"links >= {report['confound_threshold']}: {', '.join(found)}"
        if found
        else f"no link: every link below {report['confound_threshold']}"
    )
    return "\n".join(rows)

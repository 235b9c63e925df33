"""``unrest diagnose``: does the policy read its conditions, and are they where training put them?

Each section answers one way an UNREST run can fail while every loss looks fine:

* ``condition_sensitivity``: on windows of ``--data`` (pass data the run was not trained on for
  a held-out reading), the policy's return condition is replaced by its 10th and then its 90th
  percentile at the same span h (R^h; DT: R_t at the same timestep), and the global-return
  one-hot by its 10th and 90th percentile at the same timestep; the mean action change in units
  of the data's action std (discrete: total-variation distance of the action probabilities).
  A condition the policy ignores reads ~0.
* ``labels``: u_t at t = 0 (the empty-history step that is never labelled) against eps, the
  shares of uncertain steps and of steps in uncertain parts, and those shares per timestep.
* ``flagging``: the share of the data's states the test-time predictor flags (each state's
  own episode left out of its neighbours when ``--data`` is the run's own data) against the
  share of what it is meant to flag (steps in uncertain parts, or uncertain steps with
  ``predictor.target = step``), with its recall.
* ``rollouts`` (with ``--env``): per planner step, the global-return bin fed against the bin of
  the return actually realised from there, the share of steps whose fed bin holds < 1% of the
  training steps, the share of steps on the dummy token, and the spans asked for.

The JSON holds every number; ``unrest.evaluation.figures.diagnostics.plot_diagnostics`` draws
them (``unrest report`` finds the file in the run directory).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from unrest.config import FitConfig
from unrest.data.episode import DataError, EpisodeDataset
from unrest.data.windows import (
    PackedDataset,
    gather,
    pack,
    returns_to_go,
    timestep_quantiles,
    truncated_returns,
    window_index,
)
from unrest.engine.inference import inference, resolve_device
from unrest.envs import envs_per_process
from unrest.evaluation.jobs import make_envs
from unrest.methods import checked_run, load_policy
from unrest.models.decision import DecisionTransformer
from unrest.planning import BatchPlanner
from unrest.rollout import Step, lockstep
from unrest.runs import (
    RunDirError,
    global_condition,
    is_finished,
    load_decision_model,
    load_return_model,
    read_data_document,
    run_config,
    run_eps,
)
from unrest.uncertainty.estimate import label_uncertainty, without_empty_history
from unrest.uncertainty.predictors import leave_episode_out_flags, load_predictor
from unrest.uncertainty.segment import nearest_seen_span, segment_dataset

RARE_BIN = 0.01  # a one-hot bin holding less than this share of training steps is "rare"
TIMESTEP_BINS = 40


def relabel(run: Path, config: FitConfig, packed: PackedDataset) -> dict[str, np.ndarray]:
    """u_t and the segmentation of ``packed`` by the run's own return models and eps."""
    device = resolve_device("cpu")
    model_a = load_return_model(run / "returns", "model_a", device)
    model_s = load_return_model(run / "returns", "model_s", device)
    raw = label_uncertainty(
        model_a, model_s, packed, context=config.returns.label_context, kl=config.segmentation.kl
    ).u
    u, _ = without_empty_history(raw, packed.timestep)
    eps = run_eps(run)
    return {"u_raw": raw, "u": u, **segment_dataset(packed, u, eps, config.segmentation)}


def _per_span_quantiles(span: np.ndarray, values: np.ndarray, q: float, horizon: int) -> np.ndarray:
    """[H + 1] the q-quantile of ``values`` at each span (nearest seen span where unseen)."""
    seen = np.unique(span[span > 0])
    out = np.zeros(horizon + 1)
    if seen.size == 0:
        return out
    at = np.array([np.quantile(values[span == h], q) for h in seen])
    out[1:] = at[nearest_seen_span(seen, horizon)]
    return out


def _action_change(
    model: DecisionTransformer, low: torch.Tensor, high: torch.Tensor, action_std: np.ndarray
) -> float:
    """Mean change between two [B, act_dim] outputs, in the data's action std (Box) or as the
    total-variation distance of the action probabilities (discrete)."""
    if model.spec.discrete:
        p, q = torch.softmax(low, -1), torch.softmax(high, -1)
        return float(0.5 * (p - q).abs().sum(-1).mean())
    scale = torch.from_numpy(np.maximum(action_std, 1e-6).astype(np.float32))
    return float(((high - low).abs() / scale).mean())


def condition_sensitivity(
    model: DecisionTransformer,
    packed: PackedDataset,
    returns: np.ndarray,  # [N] the condition the policy was trained on (R^h_t, or R_t for DT)
    spans: np.ndarray,  # [N] h_t (zeros for DT)
    global_values: np.ndarray,  # [N] what the one-hot encodes
    windows: int,
    seed: int,
) -> dict[str, float]:
    s = model.spec
    rng = np.random.default_rng(seed)
    candidates = np.flatnonzero(spans > 0) if s.condition == "segmented" else np.arange(len(spans))
    if s.condition == "none" or candidates.size == 0:
        return {}
    ends = rng.choice(candidates, size=min(windows, candidates.size), replace=False)
    starts = np.maximum(packed.episode_start[ends], ends - s.context + 1)
    w = window_index(packed, starts, s.context)
    read = torch.from_numpy(ends - starts)
    base = {
        "states": torch.from_numpy(gather(packed.states, w)),
        "actions": torch.from_numpy(gather(packed.actions, w)),
        "spans": torch.from_numpy(gather(spans.astype(np.int64), w)),
    }
    timestep = packed.timestep[w.index]
    if s.condition == "segmented":
        low_r = _per_span_quantiles(spans, returns, 0.1, s.horizon)[spans[w.index]]
        high_r = _per_span_quantiles(spans, returns, 0.9, s.horizon)[spans[w.index]]
    else:
        table = timestep_quantiles(returns, packed.timestep)
        low_r, high_r = table[timestep, 2], table[timestep, 18]
    g_table = timestep_quantiles(global_values, packed.timestep)
    g_values = gather(global_values.astype(np.float32), w)
    r_values = gather(returns.astype(np.float32), w)
    action_std = packed.action_targets.std(axis=0) if not s.discrete else np.ones(1)

    def act(r: np.ndarray, g: np.ndarray) -> torch.Tensor:
        with inference(model):
            return model(
                **base,
                returns=torch.from_numpy(r.astype(np.float32)),
                global_returns=torch.from_numpy(g.astype(np.float32)),
                read=read,
            )

    name = "span_return" if s.condition == "segmented" else "return_to_go"
    out = {name: _action_change(model, act(low_r, g_values), act(high_r, g_values), action_std)}
    if s.use_global_return:
        g_low, g_high = g_table[timestep, 2], g_table[timestep, 18]
        out["global_return"] = _action_change(
            model, act(r_values, g_low), act(r_values, g_high), action_std
        )
    return out


def _by_timestep(timestep: np.ndarray, values: np.ndarray) -> dict[str, list[float]]:
    edges = np.unique(np.linspace(0, timestep.max() + 1, TIMESTEP_BINS + 1).astype(np.int64))
    which = np.clip(np.searchsorted(edges, timestep, side="right") - 1, 0, len(edges) - 2)
    count = np.bincount(which, minlength=len(edges) - 1)
    total = np.bincount(which, weights=values.astype(np.float64), minlength=len(edges) - 1)
    share = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return {"timestep": edges[:-1].tolist(), "share": [float(v) for v in share]}


def rollout_conditions(
    run: Path,
    env_id: str,
    env_kwargs: dict[str, Any] | None,
    episodes: int,
    seed: int,
    train_bins: np.ndarray,
) -> dict[str, Any]:
    """Planner rollouts: which one-hot bin was fed, which one the return realised from there
    fell in, and how often the dummy token was on."""
    guided = True
    n_envs = min(episodes, 8, envs_per_process(env_id) or 8)
    try:
        policy = load_policy(run, n_envs=n_envs)
    except RunDirError as e:  # a policy that never saw the dummy token: roll it out unguided
        if "without dummy tokens" not in str(e):
            raise
        policy, guided = load_policy(run, n_envs=n_envs, guided=False), False
    if not isinstance(policy, BatchPlanner):
        raise RunDirError(f"{run}: its method's policy is not a decision model's planner")
    planner = policy
    steps: dict[int, list[Step]] = {}
    envs = make_envs(env_id, planner.n, env_kwargs)
    try:
        lockstep(
            envs,
            planner,
            range(episodes),
            seed,
            lambda step: steps.setdefault(step.episode, []).append(step),
        )
    finally:
        for env in envs:
            env.close()
    config = run_config(run)
    spec = planner.policy.spec
    fed, realised, dummy, spans, t_all = [], [], [], [], []
    for ep_steps in steps.values():
        rewards = np.array([s.reward for s in ep_steps])
        if config.policy.global_return == "window":
            window = np.full(len(rewards), config.policy.global_return_window)
            actual = truncated_returns(rewards, window)
        else:
            actual = returns_to_go(rewards, 1.0)
        fed.append([s.policy_info["global_condition"] for s in ep_steps])
        realised.append(actual)
        dummy.append([bool(s.policy_info["uncertain"]) for s in ep_steps])
        spans.append([int(s.policy_info["h"]) for s in ep_steps])
        t_all.append(np.arange(len(ep_steps)))
    fed_bins = one_hot_bins(spec, np.concatenate(fed))
    real_bins = one_hot_bins(spec, np.concatenate(realised))
    dummy_flat = np.concatenate(dummy)
    span_flat = np.concatenate(spans)
    return {
        "episodes": episodes,
        "guided": guided,
        "steps": int(fed_bins.size),
        "fed_bin": fed_bins.tolist(),
        "realised_bin": real_bins.tolist(),
        "share_fed_in_rare_bins": float((train_bins[fed_bins] < RARE_BIN).mean()),
        "mean_bin_gap": float(np.abs(fed_bins - real_bins).mean()),
        "share_dummy": float(dummy_flat.mean()),
        "dummy_by_timestep": _by_timestep(np.concatenate(t_all), dummy_flat),
        "spans_asked": {
            str(h): int(n) for h, n in zip(*np.unique(span_flat, return_counts=True), strict=True)
        },
    }


def one_hot_bins(spec: Any, values: np.ndarray) -> np.ndarray:
    """The global-return one-hot's bin of each raw value (``DecisionTransformer``'s rule)."""
    width = max(spec.global_return_high - spec.global_return_low, 1e-8)
    bins = np.floor((np.asarray(values) - spec.global_return_low) / width * spec.return_bins)
    return np.clip(bins, 0, spec.return_bins - 1).astype(np.int64)


def diagnose(
    run: Path,
    dataset: EpisodeDataset,
    *,
    env_id: str | None = None,
    env_kwargs: dict[str, Any] | None = None,
    episodes: int = 10,
    seed: int = 0,
    windows: int = 2000,
) -> dict[str, Any]:
    run = Path(run)
    config, _ = checked_run(run)
    data_doc, norm, spec = read_data_document(run)
    # Held-out data may have other action bounds, never other shapes: the policy reads them.
    theirs = (dataset.obs_dim, dataset.action_spec.kind, dataset.action_spec.model_dim)
    if theirs != (data_doc["obs_dim"], spec.kind, spec.model_dim):
        raise DataError(
            f"{dataset.name}: observations of {dataset.obs_dim} features and {theirs[1]} actions "
            f"of size {theirs[2]}, but {run} was fitted on {data_doc['obs_dim']} features and "
            f"{spec.kind} actions of size {spec.model_dim}: pass data of the run's env"
        )
    packed = pack(dataset, norm)
    policy = load_decision_model(run / "policy", "policy", torch.device("cpu"))
    # The run's own data: same size and the same normalisation statistics (names vary with
    # how a dataset was saved), so its states sit in the predictor and their episodes are left
    # out of their neighbours.
    own_norm = dataset.norm_stats()
    own = (
        len(dataset) == data_doc["n_transitions"]
        and np.allclose(own_norm.obs_mean, norm.obs_mean)
        and np.allclose(own_norm.obs_std, norm.obs_std)
    )
    report: dict[str, Any] = {
        "run": str(run),
        "method": config.method,
        "data": dataset.name,
        "data_is_the_runs_own": bool(own),
    }
    g_values = global_condition(packed, config.policy)
    if config.method == "unrest":
        labels = relabel(run, config, packed)
        spans, returns = labels["span"].astype(np.int64), labels["truncated_return"]
        eps = run_eps(run)
        first = packed.timestep == 0
        report["labels"] = {
            "eps": eps,
            "u_at_t0": {
                "quantiles": {
                    str(q): float(np.quantile(labels["u_raw"][first], q)) for q in (0.1, 0.5, 0.9)
                },
                "share_above_eps": float((labels["u_raw"][first] > eps).mean()),
            },
            "share_uncertain_steps": float(labels["uncertain_step"].mean()),
            "share_in_uncertain_parts": float(labels["in_uncertain_part"].mean()),
            "in_uncertain_part_by_timestep": _by_timestep(
                packed.timestep, labels["in_uncertain_part"]
            ),
            "u_labelled_quantiles": {
                str(q): float(np.quantile(labels["u"][~first], q)) for q in (0.5, 0.9, 0.95, 0.99)
            },
        }
        if config.planner.guided and is_finished(run, "predictor"):
            predictor = load_predictor(run / "predictor")
            flags = (
                leave_episode_out_flags(
                    predictor, packed.states, np.arange(packed.n_steps), packed.episode_id
                )
                if own
                else np.asarray(predictor.uncertain(packed.states), bool)
            )
            target = "in_uncertain_part" if config.predictor.target == "part" else "uncertain_step"
            labelled_uncertain = labels[target].astype(bool)
            report["flagging"] = {
                "leave_episode_out": bool(own),
                "target": config.predictor.target,
                "share_flagged": float(flags.mean()),
                "share_labelled_uncertain": float(labelled_uncertain.mean()),
                "recall": float(flags[labelled_uncertain].mean())
                if labelled_uncertain.any()
                else None,
                "flagged_among_certain": float(flags[~labelled_uncertain].mean()),
                "flagged_by_timestep": _by_timestep(packed.timestep, flags),
            }
    else:
        spans, returns = np.zeros(packed.n_steps, np.int64), packed.returns(1.0)
    report["condition_sensitivity"] = condition_sensitivity(
        policy, packed, returns, spans, g_values, windows, seed
    )
    if policy.spec.use_global_return:
        train_bins = np.bincount(
            one_hot_bins(policy.spec, g_values), minlength=policy.spec.return_bins
        ) / max(len(g_values), 1)
        report["global_return_bins"] = {"training_share": train_bins.tolist()}
        if env_id is not None:
            report["rollouts"] = rollout_conditions(
                run, env_id, env_kwargs, episodes, seed, train_bins
            )
    return report

"""``unrest fit``: every stage of a method, resumable, each writing its config and artifacts.

Stages by method (each in its own sub-directory of the run directory):

* unrest: ``returns`` (ensembles A and S) -> ``uncertainty`` (u_t and segmentation) ->
  ``policy`` (decision transformer) -> ``truncated`` (R^h predictor) -> ``predictor`` (u_psi)
* dt: ``policy`` on the global return-to-go;  bc: ``policy`` with no return token.
* esper: ``esper`` (clusters and expected-return labels, ``unrest.baselines.esper``) ->
  ``policy``, a DT on those labels in place of the return-to-go.

A stage is finished when its ``done.json`` exists; re-running ``fit`` skips finished stages
and resumes an unfinished one from its last checkpoint. A stage refuses to continue in a
directory made with a different configuration, rather than mixing two runs.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from unrest.baselines import BASELINE_CONFIGS, fit_baseline
from unrest.baselines.esper import fit_esper
from unrest.config import ConfigError, FitConfig, to_dict
from unrest.data.episode import EpisodeDataset
from unrest.data.windows import PackedDataset, pack, timestep_quantiles
from unrest.engine.checkpoint import save_model
from unrest.engine.inference import resolve_device
from unrest.engine.trainer import clear_checkpoints, derived_steps, train
from unrest.models.decision import Condition, DecisionSpec, DecisionTransformer
from unrest.models.return_model import ReturnModelSpec, ReturnTransformer
from unrest.pipeline.batches import (
    StepLabels,
    random_windows,
    to_tensor,
    truncated_targets,
    window_tensors,
)
from unrest.runs import (
    GLOBAL_TARGETS,
    STAGES,
    RunDirError,
    begin_stage,
    check_run,
    data_document,
    finish_stage,
    global_condition,
    load_esper_labels,
    load_labels,
    load_return_model,
    lock_run,
    require_earlier,
    run_eps,
    save_npz,
    stage_summary,
    write_run_documents,
)
from unrest.uncertainty.estimate import label_uncertainty, resolve_threshold
from unrest.uncertainty.predictors import (
    HeuristicPredictor,
    KNNPredictor,
    NetworkPredictor,
    leave_one_out_flags,
)
from unrest.uncertainty.segment import (
    hold_coverage,
    segment_dataset,
    span_statistics,
    typical_reset_span,
)

log = logging.getLogger("unrest")


@dataclass
class FitContext:
    config: FitConfig
    run_dir: Path
    dataset: EpisodeDataset
    packed: PackedDataset
    device: torch.device
    progress: bool = True

    def stage_dir(self, stage: str) -> Path:
        return self.run_dir / stage


# ---------------------------------------------------------------------------------------------


def model_extra(ctx: FitContext) -> dict[str, Any]:
    """Saved beside every model's spec, so that a checkpoint is self-describing."""
    return {
        "norm": ctx.packed.norm.to_json(),
        "action_spec": ctx.dataset.action_spec.to_json(),
        "config": to_dict(ctx.config),
    }


# ---------------------------------------------------------------------------------------------
# Stage 1: return transformers A and S


def return_specs(ctx: FitContext) -> tuple[ReturnModelSpec, ReturnModelSpec]:
    cfg = ctx.config.returns
    targets = ctx.packed.returns(cfg.discount)
    base = ReturnModelSpec(
        obs_dim=ctx.dataset.obs_dim,
        act_dim=ctx.dataset.action_spec.model_dim,
        context=cfg.context,
        read_at="before_state",
        n_members=cfg.ensemble_size,
        gpt=cfg.gpt,
        min_log_var=cfg.min_log_var,
        max_log_var=cfg.max_log_var,
        target_mean=float(targets.mean()),
        target_std=float(max(targets.std(), 1e-6)),
    )
    return base, replace(base, read_at="state")


def bootstrap_masks(n_members: int, n_windows: int, prob: float, seed: int) -> np.ndarray:
    """[n_members, n_windows] bool: which windows each member trains on, fixed for the run."""
    return np.random.default_rng([seed, 7]).random((n_members, n_windows)) < prob


def stage_returns(ctx: FitContext) -> dict[str, Any]:
    cfg = ctx.config.returns
    directory = ctx.stage_dir("returns")
    spec_a, spec_s = return_specs(ctx)
    torch.manual_seed(ctx.config.seed)
    models = torch.nn.ModuleDict(
        {
            "a": ReturnTransformer(spec_a),
            "s": ReturnTransformer(spec_s),
        }
    ).to(ctx.device)
    targets = ctx.packed.returns(cfg.discount).astype(np.float32)
    masks = {
        name: bootstrap_masks(
            cfg.ensemble_size, ctx.packed.n_steps, cfg.mask_prob, ctx.config.seed + i
        )
        for i, name in enumerate(("a", "s"))
    }

    def loss_fn(rng: np.random.Generator) -> torch.Tensor:
        w = random_windows(ctx.packed, rng, cfg.train.batch_size, cfg.context)
        batch = window_tensors(ctx.packed, w, ctx.device)
        y = to_tensor(targets[w.index], ctx.device)
        starts = w.index[:, 0]
        total = torch.zeros((), device=ctx.device)
        for name in ("a", "s"):
            model = models[name]
            member = to_tensor(masks[name][:, starts].astype(np.float32), ctx.device)  # [K, B]
            weights = member[:, :, None] * batch["mask"][None]  # [K, B, L]
            total = total + model.loss(batch["states"], batch["actions"], y, weights)  # type: ignore[operator]
        return total

    result = train(
        models,
        loss_fn,
        cfg.train,
        n_samples=ctx.packed.n_steps,
        work_dir=directory,
        name="returns",
        seed=ctx.config.seed,
        progress=ctx.progress,
    )
    for name in ("a", "s"):
        model = models[name]
        assert isinstance(model, ReturnTransformer)
        save_model(directory, f"model_{name}", model, asdict(model.spec), model_extra(ctx))
    clear_checkpoints(directory, "returns")
    return {"steps": result.steps, "final_loss": result.final_loss, "seconds": result.seconds}


# ---------------------------------------------------------------------------------------------
# Stage 2: uncertainty and segmentation


def stage_uncertainty(ctx: FitContext) -> dict[str, Any]:
    cfg, seg = ctx.config.returns, ctx.config.segmentation
    directory = ctx.stage_dir("uncertainty")
    model_a = load_return_model(ctx.stage_dir("returns"), "model_a", ctx.device)
    model_s = load_return_model(ctx.stage_dir("returns"), "model_s", ctx.device)
    t0 = time.perf_counter()
    labels = label_uncertainty(
        model_a, model_s, ctx.packed, context=cfg.label_context, kl=seg.kl, progress=ctx.progress
    )
    seconds = time.perf_counter() - t0
    if not np.all(np.isfinite(labels.u)):
        raise FloatingPointError("u_t is not finite for some steps; the return models diverged")
    # At t = 0 model A has seen only its start token, so the KL compares "no history" with s_0
    # and would open an uncertain part at the start of every episode; the authors never label
    # an empty-history step, so neither do we (u = 0 there, and eps ignores those steps).
    labelled = ctx.packed.timestep > 0
    u = np.where(labelled, labels.u, 0.0)
    eps = resolve_threshold(u[labelled] if labelled.any() else u, seg.eps, seg.eps_quantile)
    segmentation = segment_dataset(ctx.packed, u, eps, seg)
    arrays = {
        "u": u,
        "labelled": labelled,
        "mean_a": labels.mean_a,
        "var_a": labels.var_a,
        "mean_s": labels.mean_s,
        "var_s": labels.var_s,
        "episode_id": ctx.packed.episode_id,
        "timestep": ctx.packed.timestep,
        **segmentation,
    }
    save_npz(directory / "labels.npz", arrays)
    share = float(segmentation["in_uncertain_part"].mean())
    summary = {
        "eps": eps,
        "u_quantiles": {str(q): float(np.quantile(u, q)) for q in (0.5, 0.9, 0.95, 0.99)},
        "share_uncertain_steps": float(segmentation["uncertain_step"].mean()),
        "share_in_uncertain_parts": share,
        "timesteps_per_second": ctx.packed.n_steps / max(seconds, 1e-9),
    }
    if seg.mode == "uncertainty" and not 0.01 <= share <= 0.5:
        summary["warning"] = (
            f"{100 * share:.2g}% of steps are in uncertain parts (eps = {eps:.3g}); outside "
            "1-50% the policy barely sees one of its two conditions: check the u distribution "
            "(unrest diagnose) and segmentation.eps_quantile"
        )
        log.warning("stage uncertainty: %s", summary["warning"])
    return summary


# ---------------------------------------------------------------------------------------------
# Stage 3: the decision model


def policy_condition(method: str) -> Condition:
    conditions = {
        "unrest": "segmented",
        "dt": "return_to_go",
        "bc": "none",
        "esper": "return_to_go",
    }
    return conditions[method]  # type: ignore[return-value]


def decision_spec(ctx: FitContext, condition: Condition, labels: StepLabels) -> DecisionSpec:
    p, horizon = ctx.config.policy, ctx.config.segmentation.horizon
    segmented: dict[str, Any] = {}
    if condition == "segmented":
        assert labels.span is not None and labels.truncated_return is not None
        mean, std = span_statistics(labels.span, labels.truncated_return, horizon)
        segmented = {
            "span_return_mean": tuple(float(v) for v in mean),
            "span_return_std": tuple(float(v) for v in std),
            "dummy_trained": bool((labels.span == 0).any()),
            "reset_span": typical_reset_span(labels.span, horizon),
        }
    return DecisionSpec(
        obs_dim=ctx.dataset.obs_dim,
        act_dim=ctx.dataset.action_spec.model_dim,
        discrete=ctx.dataset.action_spec.is_discrete,
        context=p.context,
        condition=condition,
        gpt=p.gpt,
        horizon=horizon,
        use_span_embedding=p.use_span_embedding,
        span_as_token=p.span_as_token,
        use_global_return=p.use_global_return and condition == "segmented",
        return_bins=p.return_bins,
        global_return_low=float(labels.global_condition.min()),
        global_return_high=float(labels.global_condition.max()),
        return_scale=ctx.packed.norm.return_scale,
        **segmented,
    )


def step_labels(ctx: FitContext) -> StepLabels:
    global_return = ctx.packed.returns(1.0)
    discounted = ctx.packed.returns(ctx.config.returns.discount)
    p = ctx.config.policy
    if ctx.config.method == "esper":  # the expected-return labels stand in for R_t
        expected = load_esper_labels(ctx.run_dir)["expected_return"]
        return StepLabels(discounted, expected, expected)
    if ctx.config.method != "unrest":
        return StepLabels(discounted, global_return, global_return)
    labels = load_labels(ctx.run_dir)
    weight = None
    if p.uncertain_weighting == "advantage":
        # Advantage-reweighted BC in uncertain parts (paper Tables 8-9): A_t = R_t - E[R_t|s_t]
        # with model S's mean as the baseline; weights exp(A / beta), normalised and clipped.
        advantage = discounted - labels["mean_s"]
        w = np.exp(np.clip(advantage / (p.advantage_beta * (advantage.std() + 1e-8)), -5, 5))
        weight = np.where(labels["in_uncertain_part"], w / w.mean(), 1.0).astype(np.float32)
    return StepLabels(
        discounted_return=discounted,
        global_return=global_return,
        global_condition=global_condition(ctx.packed, p),
        span=labels["span"].astype(np.int64),
        truncated_return=labels["truncated_return"],
        step_weight=weight,
    )


def train_decision_model(
    ctx: FitContext,
    spec: DecisionSpec,
    labels: StepLabels,
    name: str,
    step_filter: np.ndarray | None = None,
) -> dict[str, Any]:
    """Train one decision model; ``step_filter`` [N] restricts the loss to some steps."""
    p = ctx.config.policy
    directory = ctx.stage_dir("policy")
    torch.manual_seed(ctx.config.seed + 11)
    model = DecisionTransformer(spec).to(ctx.device)
    packed = ctx.packed
    weight = labels.step_weight
    if step_filter is not None:
        base = np.ones(packed.n_steps, np.float32) if weight is None else weight
        weight = base * step_filter.astype(np.float32)

    def loss_fn(rng: np.random.Generator) -> torch.Tensor:
        w = random_windows(packed, rng, p.train.batch_size, p.context)
        batch = window_tensors(packed, w, ctx.device)
        kwargs: dict[str, torch.Tensor] = {}
        if spec.condition == "segmented":
            assert labels.span is not None and labels.truncated_return is not None
            kwargs["returns"] = to_tensor(
                labels.truncated_return[w.index].astype(np.float32), ctx.device
            )
            kwargs["spans"] = to_tensor(labels.span[w.index], ctx.device)
        elif spec.condition == "return_to_go":
            kwargs["returns"] = to_tensor(
                labels.global_return[w.index].astype(np.float32), ctx.device
            )
        if spec.use_global_return:
            kwargs["global_returns"] = to_tensor(
                labels.global_condition[w.index].astype(np.float32), ctx.device
            )
        pred = model(batch["states"], batch["actions"], **kwargs)
        targets = to_tensor(packed.action_targets[w.index], ctx.device)
        weights = batch["mask"]
        if weight is not None:
            weights = weights * to_tensor(weight[w.index], ctx.device)
        return model.loss(pred, targets, weights)

    result = train(
        model,
        loss_fn,
        p.train,
        n_samples=packed.n_steps,
        work_dir=directory,
        name=name,
        seed=ctx.config.seed + 11,
        progress=ctx.progress,
    )
    save_model(directory, name, model, asdict(spec), model_extra(ctx))
    clear_checkpoints(directory, name)
    return {"steps": result.steps, "final_loss": result.final_loss, "seconds": result.seconds}


def stage_policy(ctx: FitContext) -> dict[str, Any]:
    labels = step_labels(ctx)
    spec = decision_spec(ctx, policy_condition(ctx.config.method), labels)
    if spec.use_global_return:
        # Where training data is dense at each timestep: the planner's default one-hot target.
        table = timestep_quantiles(labels.global_condition, ctx.packed.timestep)
        save_npz(ctx.stage_dir("policy") / GLOBAL_TARGETS, {"quantiles": table})
    summary = {"policy": train_decision_model(ctx, spec, labels, "policy")}
    if ctx.config.method == "unrest" and ctx.config.policy.uncertain_policy == "separate_bc":
        bc_spec = replace(spec, condition="none", use_global_return=False)
        in_uncertain = load_labels(ctx.run_dir)["in_uncertain_part"]
        summary["policy_uncertain"] = train_decision_model(
            ctx, bc_spec, labels, "policy_uncertain", step_filter=in_uncertain
        )
    return summary


# ---------------------------------------------------------------------------------------------
# Stage 4: truncated-return predictor


def stage_truncated(ctx: FitContext) -> dict[str, Any]:
    """R^h_phi. With ``targets = "segments"`` (default) it learns p(R^h_t | tau, s_t, h_t) on the
    certain steps' own labels, the very conditions the policy was trained on, so the eta
    quantile the planner asks for at a reset is one certain chunks of that span reached. With
    ``"windows"`` (our first version) it learns the next h rewards for random h; a window that
    crosses an uncertain step holds its lottery, and the eta upper quantile then asks the
    policy for the lucky outcome (deviation note in docs/method.md)."""
    cfg, horizon = ctx.config.truncated, ctx.config.segmentation.horizon
    directory = ctx.stage_dir("truncated")
    packed = ctx.packed
    segments = cfg.targets == "segments"
    if segments:
        labels = load_labels(ctx.run_dir)
        span_labels = labels["span"].astype(np.int64)
        return_labels = labels["truncated_return"].astype(np.float32)
        if not (span_labels > 0).any():
            raise RunDirError("no certain step to train the truncated-return predictor on")
        probe = return_labels[span_labels > 0].astype(np.float64)
    else:
        probe_rng = np.random.default_rng([ctx.config.seed, 13])
        probe_idx = probe_rng.integers(0, packed.n_steps, size=min(50_000, 10 * packed.n_steps))
        probe = truncated_targets(
            packed, probe_idx, probe_rng.integers(1, horizon + 1, size=probe_idx.size)
        )
    spec = ReturnModelSpec(
        obs_dim=ctx.dataset.obs_dim,
        act_dim=ctx.dataset.action_spec.model_dim,
        context=cfg.context,
        read_at="state",
        n_members=1,
        gpt=cfg.gpt,
        min_log_var=ctx.config.returns.min_log_var,
        max_log_var=ctx.config.returns.max_log_var,
        span_horizon=horizon,
        target_mean=float(probe.mean()),
        target_std=float(max(probe.std(), 1e-6)),
    )
    torch.manual_seed(ctx.config.seed + 23)
    model = ReturnTransformer(spec).to(ctx.device)

    def loss_fn(rng: np.random.Generator) -> torch.Tensor:
        w = random_windows(packed, rng, cfg.train.batch_size, cfg.context)
        batch = window_tensors(packed, w, ctx.device)
        mask = batch["mask"]
        if segments:
            spans = span_labels[w.index]
            y = return_labels[w.index]
            mask = mask * to_tensor((spans > 0).astype(np.float32), ctx.device)
            spans = np.maximum(spans, 1)  # uncertain steps are masked out; any valid id
        else:
            spans = rng.integers(1, horizon + 1, size=w.index.shape)
            y = truncated_targets(packed, w.index, spans).astype(np.float32)
        return model.loss(
            batch["states"],
            batch["actions"],
            to_tensor(y, ctx.device),
            mask[None],
            spans=to_tensor(spans, ctx.device),
        )

    result = train(
        model,
        loss_fn,
        cfg.train,
        n_samples=packed.n_steps,
        work_dir=directory,
        name="truncated",
        seed=ctx.config.seed + 23,
        progress=ctx.progress,
    )
    save_model(directory, "truncated", model, asdict(spec), model_extra(ctx))
    clear_checkpoints(directory, "truncated")
    return {"steps": result.steps, "final_loss": result.final_loss, "seconds": result.seconds}


# ---------------------------------------------------------------------------------------------
# Stage 5: test-time uncertainty predictor


def stage_predictor(ctx: FitContext) -> dict[str, Any]:
    cfg = ctx.config.predictor
    directory = ctx.stage_dir("predictor")
    labels = load_labels(ctx.run_dir)
    eps = run_eps(ctx.run_dir)
    states = ctx.packed.states
    # 'part' (default): flag the states the policy was trained on with the dummy token; the
    # paper's 'step' flags only the state that reveals an outcome (its own u is high), while
    # the steps after it, inside the same uncertain part, have a low u and go unflagged.
    part = cfg.target == "part"
    flags = labels["in_uncertain_part" if part else "uncertain_step"].astype(bool)
    predictor: KNNPredictor | NetworkPredictor | HeuristicPredictor
    if cfg.kind == "kdtree":
        values, threshold = (flags.astype(np.float64), 0.5) if part else (labels["u"], eps)
        predictor = KNNPredictor(states, values, threshold, cfg.neighbours, backend=cfg.knn_backend)
    elif cfg.kind == "network":
        predictor = NetworkPredictor.fit(
            states, flags, cfg.network_hidden, cfg.network_steps, ctx.config.seed
        )
    else:
        predictor = HeuristicPredictor.fit(states, flags, cfg.heuristic_dims)
    predictor.save(directory)
    sample = np.random.default_rng(ctx.config.seed).choice(
        len(states), size=min(2000, len(states)), replace=False
    )
    agreement = float((predictor.uncertain(states[sample]) == flags[sample]).mean())
    return {
        "kind": cfg.kind,
        "target": cfg.target,
        "agreement_with_labels": agreement,
        **calibrate_hold(ctx, predictor, labels["in_uncertain_part"].astype(bool)),
    }


HOLD_COVERAGE = 0.9  # share of the training's uncertain-part steps the dummy token must cover


def calibrate_hold(ctx: FitContext, predictor: Any, in_part: np.ndarray) -> dict[str, Any]:
    """The planner's default dummy-token hold: the smallest h (at most c) such that holding
    the dummy token h steps after each flag covers HOLD_COVERAGE of the training's steps in
    uncertain parts, measured on whole training episodes (up to 50k steps) with leave-one-out
    flags. A single test-time flag covers less than a part: flags flicker where neighbours
    straddle a part's border, and the paper's step flags mark only a part's revealing step."""
    packed, c = ctx.packed, ctx.config.segmentation.min_uncertain
    rng = np.random.default_rng([ctx.config.seed, 29])
    order = rng.permutation(int(packed.episode_id.max()) + 1)
    lengths = np.bincount(packed.episode_id)
    chosen = order[: max(1, int(np.searchsorted(np.cumsum(lengths[order]), 50_000)) + 1)]
    rows = np.flatnonzero(np.isin(packed.episode_id, chosen))
    flags = leave_one_out_flags(predictor, packed.states[rows], rows)
    holds = np.arange(1, c + 1)
    parts, certain = hold_coverage(flags, in_part[rows], packed.episode_id[rows], holds)
    enough = np.flatnonzero(parts >= HOLD_COVERAGE)
    hold = int(holds[enough[0]]) if enough.size else c
    return {
        "hold": hold,
        "hold_covers_uncertain_parts": float(parts[hold - 1]),
        "hold_covers_certain_steps": float(certain[hold - 1]),
        "flagged_share": float(flags.mean()),
    }


def stage_baseline(ctx: FitContext) -> dict[str, Any]:
    """MARWIL, IQL or CQL (``unrest.baselines``), from the same dataset files."""
    method = ctx.config.method
    return fit_baseline(
        method,
        ctx.dataset,
        ctx.packed,
        getattr(ctx.config, method),
        ctx.stage_dir("baseline"),
        seed=ctx.config.seed,
        device=ctx.device,
        progress=ctx.progress,
    )


def stage_esper(ctx: FitContext) -> dict[str, Any]:
    """ESPER's clusters and expected-return labels (``unrest.baselines.esper``)."""
    directory = ctx.stage_dir("esper")
    summary, arrays = fit_esper(
        ctx.dataset,
        ctx.packed,
        ctx.config.esper,
        directory,
        seed=ctx.config.seed,
        device=ctx.device,
        progress=ctx.progress,
    )
    save_npz(directory / "labels.npz", arrays)
    return summary


_STAGE_FUNCS: dict[str, Callable[[FitContext], dict[str, Any]]] = {
    "returns": stage_returns,
    "uncertainty": stage_uncertainty,
    "policy": stage_policy,
    "truncated": stage_truncated,
    "predictor": stage_predictor,
    "baseline": stage_baseline,
    "esper": stage_esper,
}


# ---------------------------------------------------------------------------------------------


def training_plan(config: FitConfig, n_samples: int) -> dict[str, tuple[int, int]]:
    """Per stage of the method, its optimiser steps and what the epoch rule alone would give
    (the two differ where ``max_steps`` caps it)."""
    trained = {
        "returns": config.returns.train,
        "policy": config.policy.train,
        "truncated": config.truncated.train,
    }
    if config.method in BASELINE_CONFIGS:
        trained["baseline"] = getattr(config, config.method).train
    if config.method == "esper":  # each of its two trainings (clusters, labels)
        trained["esper"] = config.esper.train
    plan = {
        stage: (derived_steps(cfg, n_samples), derived_steps(replace(cfg, max_steps=0), n_samples))
        for stage, cfg in trained.items()
        if stage in STAGES[config.method]
    }
    if "predictor" in STAGES[config.method]:
        steps = config.predictor.network_steps
        plan["predictor"] = (steps, steps)
    return plan


def _log_plan(config: FitConfig, n_samples: int) -> None:
    parts = [
        f"{stage} {steps:,}" + (f" (capped from {uncapped:,})" if uncapped > steps else "")
        for stage, (steps, uncapped) in training_plan(config, n_samples).items()
    ]
    log.info(
        "plan: %s transitions; optimiser steps per stage: %s (each stage's time is estimated "
        "after its first steps)",
        f"{n_samples:,}",
        ", ".join(parts),
    )


def _checked(
    config: FitConfig, dataset: EpisodeDataset, run_dir: Path, stages: tuple[str, ...] | None
) -> tuple[PackedDataset, dict[str, Any]]:
    """The packed data and ``data.json`` of a run, once every refusal has been checked."""
    order = STAGES[config.method]
    for stage in stages or ():
        if stage not in order:
            raise ConfigError(
                f"method {config.method!r} has no stage {stage!r}; its stages: {', '.join(order)}"
            )
    norm = dataset.norm_stats()
    packed = pack(dataset, norm)
    doc = data_document(dataset, norm, packed)
    check_run(run_dir, config, doc, stages or order)
    return packed, doc


def _context(
    config: FitConfig, dataset: EpisodeDataset, run_dir: Path, packed: PackedDataset, progress: bool
) -> FitContext:
    return FitContext(
        config=config,
        run_dir=run_dir,
        dataset=dataset,
        packed=packed,
        device=resolve_device(config.device),
        progress=progress,
    )


def prepare_run(
    config: FitConfig,
    dataset: EpisodeDataset,
    run_dir: Path,
    progress: bool = True,
    stages: tuple[str, ...] | None = None,
) -> FitContext:
    """Check that ``stages`` (default: every stage of the method) may run in ``run_dir``, and
    only then write ``run.json`` and ``data.json``; pack the data for the stages and log the
    training plan."""
    packed, doc = _checked(config, dataset, run_dir, stages)
    _log_plan(config, packed.n_steps)
    write_run_documents(run_dir, config, dataset.name, doc)
    return _context(config, dataset, run_dir, packed, progress)


@contextlib.contextmanager
def open_run(
    config: FitConfig,
    dataset: EpisodeDataset,
    run_dir: Path,
    progress: bool = True,
    stages: tuple[str, ...] | None = None,
) -> Iterator[FitContext]:
    """``prepare_run`` holding the run directory's lock for the block, so that a second
    command on the directory fails at once, naming this one. The checks run before the lock
    is taken, so that a refused command creates nothing (not even the lock file), and again
    under it, in case another command changed the directory meanwhile."""
    _checked(config, dataset, run_dir, stages)
    with lock_run(run_dir):
        yield prepare_run(config, dataset, run_dir, progress, stages)


def run_stage(ctx: FitContext, stage: str) -> dict[str, Any]:
    """Run one stage unless finished; returns its ``done.json`` summary."""
    require_earlier(ctx.run_dir, ctx.config.method, stage)
    if begin_stage(ctx.run_dir, ctx.config, stage):
        log.info("stage %s: running", stage)
        summary = _STAGE_FUNCS[stage](ctx)
        finish_stage(ctx.run_dir, stage, summary)
    return stage_summary(ctx.run_dir, stage)


def fit(
    config: FitConfig, dataset: EpisodeDataset, run_dir: Path, progress: bool = True
) -> dict[str, dict[str, Any]]:
    """Run every stage of ``config.method``; finished stages are skipped."""
    with open_run(config, dataset, run_dir, progress) as ctx:
        return {stage: run_stage(ctx, stage) for stage in STAGES[config.method]}

"""Stage 3: the decision model, on the labels of its method's condition."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
import torch

from unrest.data.windows import timestep_quantiles
from unrest.engine.checkpoint import save_model
from unrest.engine.distributed import is_main, shard
from unrest.engine.trainer import clear_checkpoints, train
from unrest.methods.batches import (
    StepLabels,
    random_windows,
    shard_windows,
    to_tensor,
    window_tensors,
)
from unrest.methods.context import FitContext, model_extra
from unrest.models.decision import Condition, DecisionSpec, DecisionTransformer
from unrest.runs import (
    GLOBAL_TARGETS,
    global_condition,
    load_labels,
    save_npz,
)
from unrest.uncertainty.segment import (
    span_statistics,
    typical_reset_span,
)


def return_scale(ctx: FitContext) -> float:
    """What a return condition token is divided by: the data's return scale."""
    return ctx.packed.norm.return_scale


def decision_spec(
    ctx: FitContext, condition: Condition, labels: StepLabels, scale: float
) -> DecisionSpec:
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
        past_actions=p.past_actions,
        condition=condition,
        gpt=p.gpt,
        horizon=horizon,
        use_span_embedding=p.use_span_embedding,
        span_as_token=p.span_as_token,
        use_global_return=p.use_global_return and condition == "segmented",
        return_bins=p.return_bins,
        global_return_low=float(labels.global_condition.min()),
        global_return_high=float(labels.global_condition.max()),
        return_scale=scale,
        **segmented,
    )


def condition_labels(ctx: FitContext, condition: np.ndarray) -> StepLabels:
    """Labels of a policy conditioned on one per-step return (R_t for DT, a method's own
    label in its place)."""
    return StepLabels(ctx.packed.returns(ctx.config.returns.discount), condition, condition)


def return_labels(ctx: FitContext) -> StepLabels:
    """DT's and BC's labels: the global return-to-go R_t (BC reads none of it)."""
    return condition_labels(ctx, ctx.packed.returns(1.0))


def segmented_labels(ctx: FitContext) -> StepLabels:
    """UNREST's labels: the certain chunks' spans and truncated returns (stage 2), and the
    global return its one-hot encodes."""
    global_return = ctx.packed.returns(1.0)
    discounted = ctx.packed.returns(ctx.config.returns.discount)
    p = ctx.config.policy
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
        full = random_windows(packed, rng, p.train.batch_size, p.context)
        weights = to_tensor(full.mask.astype(np.float32), ctx.device)
        if weight is not None:
            weights = weights * to_tensor(weight[full.index], ctx.device)
        w = shard_windows(full)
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
        return model.loss(pred, targets, shard(weights), total=weights.sum())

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
    if is_main():
        save_model(directory, name, model, asdict(spec), model_extra(ctx))
    clear_checkpoints(directory, name)
    return {"steps": result.steps, "final_loss": result.final_loss, "seconds": result.seconds}


@dataclass(frozen=True)
class PolicyStage:
    """Stage 3 of a method whose policy is a decision model: ``condition`` is what the model
    reads beside states and actions, ``labels`` gives the per-step labels it learns from, and
    ``scale`` what its condition token is divided by."""

    condition: Condition
    labels: Callable[[FitContext], StepLabels]
    scale: Callable[[FitContext], float] = return_scale

    def __call__(self, ctx: FitContext) -> dict[str, Any]:
        labels = self.labels(ctx)
        spec = decision_spec(ctx, self.condition, labels, self.scale(ctx))
        if spec.use_global_return:
            # Where training data is dense at each timestep: the planner's default target.
            table = timestep_quantiles(labels.global_condition, ctx.packed.timestep)
            if is_main():
                save_npz(ctx.stage_dir("policy") / GLOBAL_TARGETS, {"quantiles": table})
        summary = {"policy": train_decision_model(ctx, spec, labels, "policy")}
        separate = ctx.config.policy.uncertain_policy == "separate_bc"
        if self.condition == "segmented" and separate:
            bc_spec = replace(spec, condition="none", use_global_return=False)
            in_uncertain = load_labels(ctx.run_dir)["in_uncertain_part"]
            summary["policy_uncertain"] = train_decision_model(
                ctx, bc_spec, labels, "policy_uncertain", step_filter=in_uncertain
            )
        return summary

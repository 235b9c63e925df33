"""Stages 4-5: the models only the planner reads, the truncated-return predictor R^h_phi and
the test-time uncertainty predictor u_psi with its calibrated dummy-token hold."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np
import torch

from unrest.engine.checkpoint import save_model
from unrest.engine.trainer import clear_checkpoints, train
from unrest.methods.batches import (
    random_windows,
    to_tensor,
    truncated_targets,
    window_tensors,
)
from unrest.methods.context import FitContext, model_extra
from unrest.models.return_model import ReturnModelSpec, ReturnTransformer
from unrest.runs import (
    RunDirError,
    load_labels,
    run_eps,
)
from unrest.uncertainty.predictors import (
    HeuristicPredictor,
    KNNPredictor,
    NetworkPredictor,
    leave_episode_out_flags,
)
from unrest.uncertainty.segment import (
    hold_coverage,
)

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
    uncertain parts, measured on whole training episodes (up to 50k steps) with each state's
    own episode left out of its neighbours (leave-episode-out flags: a test-time state is of
    no training episode). A single test-time flag covers less than a part: flags flicker where
    neighbours straddle a part's border, and the paper's step flags mark only a part's
    revealing step."""
    packed, c = ctx.packed, ctx.config.segmentation.min_uncertain
    rng = np.random.default_rng([ctx.config.seed, 29])
    order = rng.permutation(int(packed.episode_id.max()) + 1)
    lengths = np.bincount(packed.episode_id)
    chosen = order[: max(1, int(np.searchsorted(np.cumsum(lengths[order]), 50_000)) + 1)]
    rows = np.flatnonzero(np.isin(packed.episode_id, chosen))
    flags = leave_episode_out_flags(predictor, packed.states[rows], rows, packed.episode_id)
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

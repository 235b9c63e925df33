"""Stages 1-2: the return-transformer ensembles A and S, then u_t and the segmentation."""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import asdict, replace
from typing import Any

import numpy as np
import torch

from unrest.engine.checkpoint import save_model
from unrest.engine.distributed import is_main, shard
from unrest.engine.trainer import clear_checkpoints, train
from unrest.files import atomic_write_json, read_json
from unrest.methods.batches import (
    random_windows,
    shard_windows,
    to_tensor,
    window_tensors,
)
from unrest.methods.context import FitContext, model_extra
from unrest.models.return_model import ReturnModelSpec, ReturnTransformer
from unrest.runs import (
    load_npz,
    load_return_model,
    save_npz,
)
from unrest.uncertainty.estimate import (
    UncertaintyLabels,
    label_uncertainty,
    resolve_threshold,
    without_empty_history,
)
from unrest.uncertainty.segment import (
    segment_dataset,
)

log = logging.getLogger("unrest")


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
        full = random_windows(ctx.packed, rng, cfg.train.batch_size, cfg.context)
        mask = to_tensor(full.mask.astype(np.float32), ctx.device)  # [B, L] of the whole batch
        w = shard_windows(full)
        batch = window_tensors(ctx.packed, w, ctx.device)
        y = to_tensor(targets[w.index], ctx.device)
        starts = full.index[:, 0]
        loss = torch.zeros((), device=ctx.device)
        for name in ("a", "s"):
            model = models[name]
            member = to_tensor(masks[name][:, starts].astype(np.float32), ctx.device)  # [K, B]
            weights = member[:, :, None] * mask[None]  # [K, B, L]
            loss = loss + model.loss(  # type: ignore[operator]
                batch["states"], batch["actions"], y, shard(weights, dim=1),
                total=weights.sum(dim=(1, 2)),
            )  # fmt: skip
        return loss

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
        if is_main():
            save_model(directory, f"model_{name}", model, asdict(model.spec), model_extra(ctx))
    clear_checkpoints(directory, "returns")
    return {"steps": result.steps, "final_loss": result.final_loss, "seconds": result.seconds}


# ---------------------------------------------------------------------------------------------
# Stage 2: uncertainty and segmentation


# u_t depends on the return ensembles' weights, the KL's form and the label context, not on
# the segmentation. A run that differs from another only in its segmentation (a sensitivity
# point, the fixed-horizon variant) is given the other's labels.npz and LABEL_KEY
# (``unrest.pipeline.benchmark.reuse_stages``) and reads u_t from it instead of labelling the
# dataset again (about 150 s of CPU for 233k steps at tiny). The key names the ensembles by
# the SHA-256 of their weights, so copied labels are used only beside those very weights.
LABEL_KEY = "labels_key.json"
LABEL_ARRAYS = ("u", "mean_a", "var_a", "mean_s", "var_s")


def label_key(ctx: FitContext) -> dict[str, Any]:
    weights = hashlib.sha256()
    for name in ("model_a", "model_s"):
        weights.update((ctx.stage_dir("returns") / f"{name}.safetensors").read_bytes())
    cfg, seg = ctx.config.returns, ctx.config.segmentation
    return {"returns_sha256": weights.hexdigest(), "kl": seg.kl, "label_context": cfg.label_context}


def reusable_labels(ctx: FitContext, key: dict[str, Any]) -> UncertaintyLabels | None:
    """The labels left in the stage's directory for the ensembles of ``key``, else None."""
    directory = ctx.stage_dir("uncertainty")
    if not (directory / LABEL_KEY).is_file() or not (directory / "labels.npz").is_file():
        return None
    if read_json(directory / LABEL_KEY) != key:
        return None
    arrays = load_npz(directory / "labels.npz")
    if any(arrays[k].shape != (ctx.packed.n_steps,) for k in LABEL_ARRAYS):
        return None
    return UncertaintyLabels(**{k: arrays[k] for k in LABEL_ARRAYS})


def stage_uncertainty(ctx: FitContext) -> dict[str, Any]:
    cfg, seg = ctx.config.returns, ctx.config.segmentation
    directory = ctx.stage_dir("uncertainty")
    key = label_key(ctx)
    labels = reusable_labels(ctx, key)
    reused = labels is not None
    t0 = time.perf_counter()
    if labels is None:
        model_a = load_return_model(ctx.stage_dir("returns"), "model_a", ctx.device)
        model_s = load_return_model(ctx.stage_dir("returns"), "model_s", ctx.device)
        labels = label_uncertainty(
            model_a, model_s, ctx.packed, context=cfg.label_context, kl=seg.kl,
            progress=ctx.progress,
        )  # fmt: skip
    seconds = time.perf_counter() - t0
    if not np.all(np.isfinite(labels.u)):
        raise FloatingPointError("u_t is not finite for some steps; the return models diverged")
    u, labelled = without_empty_history(labels.u, ctx.packed.timestep)
    # eps is a quantile of the labelled steps only: the zeros at t = 0 are no reading.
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
    atomic_write_json(directory / LABEL_KEY, key)
    share = float(segmentation["in_uncertain_part"].mean())
    summary: dict[str, Any] = {
        "eps": eps,
        "u_quantiles": {str(q): float(np.quantile(u, q)) for q in (0.5, 0.9, 0.95, 0.99)},
        "share_uncertain_steps": float(segmentation["uncertain_step"].mean()),
        "share_in_uncertain_parts": share,
        "labels_reused": reused,
    }
    if not reused:
        summary["timesteps_per_second"] = ctx.packed.n_steps / max(seconds, 1e-9)
    if seg.mode == "uncertainty" and not 0.01 <= share <= 0.5:
        summary["warning"] = (
            f"{100 * share:.2g}% of steps are in uncertain parts (eps = {eps:.3g}); outside "
            "1-50% the policy barely sees one of its two conditions: check the u distribution "
            "(unrest diagnose) and segmentation.eps_quantile"
        )
        log.warning("stage uncertainty: %s", summary["warning"])
    return summary

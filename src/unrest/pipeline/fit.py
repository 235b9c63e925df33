"""``unrest fit``: every stage of a method, resumable, each writing its config and artifacts.

A method's stages, in order, are its registry entry's (``unrest.methods``): UNREST's
``returns`` (ensembles A and S) -> ``uncertainty`` (u_t and segmentation) -> ``policy``
(decision transformer) -> ``truncated`` (R^h predictor) -> ``predictor`` (u_psi); DT's and BC's
``policy``; ESPER's ``esper`` -> ``policy`` and ACT's ``act`` -> ``policy`` (a DT on their
labels); MARWIL's, IQL's and CQL's ``baseline``; DoC's ``doc``, SPLT's ``splt``, TT's ``tt``.
Each stage runs in its own sub-directory of the run directory.

A stage is finished when its ``done.json`` exists; re-running ``fit`` skips finished stages
and resumes an unfinished one from its last checkpoint. A stage refuses to continue in a
directory made with a different configuration, rather than mixing two runs.

Under a process group (torchrun, ``unrest fit --nproc N``) every rank runs the data-parallel
stages (the return ensembles, the decision models), each on its shard of every batch; rank 0
runs the others alone while the rest wait, and alone checks, locks and writes the run
directory.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

from unrest.config import FitConfig, TrainConfig
from unrest.config.memory import check_fits
from unrest.data.episode import EpisodeDataset
from unrest.data.windows import pack
from unrest.engine import distributed
from unrest.engine.inference import available_memory, resolve_device
from unrest.methods import FitContext, MethodEntry, method_entry
from unrest.runs import (
    begin_stage,
    check_run,
    data_document,
    finish_stage,
    lock_run,
    require_earlier,
    stage_summary,
    write_run_documents,
)

log = logging.getLogger("unrest")


def training_plan(config: FitConfig, n_samples: int) -> dict[str, tuple[int, int]]:
    """Per stage of the method, its optimiser steps and what the epoch rule alone would give
    (the two differ where ``max_steps`` caps it)."""
    return method_entry(config.method).training_plan(config, n_samples)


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


def check_batches(config: FitConfig, stages: tuple[str, ...], nproc: int) -> None:
    """Refuse, before anything trains, a data-parallel stage's batch that ``nproc`` processes
    cannot share equally."""
    entry = method_entry(config.method)
    for stage in map(entry.stage, stages):
        plan = stage.train(config) if stage.train is not None else None
        if stage.data_parallel and isinstance(plan, TrainConfig):
            distributed.check_batch(plan.batch_size, nproc)


@contextlib.contextmanager
def _fitting(
    config: FitConfig,
    dataset: EpisodeDataset,
    run_dir: Path,
    progress: bool,
    stages: tuple[str, ...] | None,
    lock: bool,
    device: torch.device,
) -> Iterator[FitContext]:
    """The context of fitting ``stages`` of the run, once every refusal has been checked: the
    data is packed once, the run directory checked before anything is written (so a refused
    command leaves it as it was, not even a lock file), and with ``lock`` checked again under
    the directory's lock, in case another command changed it meanwhile."""
    entry = method_entry(config.method)
    for stage in stages or ():
        entry.stage(stage)  # a stage the method lacks is refused, naming its stages
    todo = stages or entry.stage_names
    check_batches(config, todo, distributed.world())
    check_fits(config, todo, dataset.obs_dim, dataset.action_spec.model_dim,
               available_memory(device))  # fmt: skip
    norm = dataset.norm_stats()
    packed = pack(dataset, norm)
    ctx = FitContext(
        config=config,
        run_dir=run_dir,
        dataset=dataset,
        packed=packed,
        device=device,
        progress=progress and distributed.is_main(),
    )
    if not distributed.is_main():  # rank 0 checks and writes the run directory for all
        yield ctx
        return
    doc = data_document(dataset, norm, packed)
    check_run(run_dir, config, doc, entry.stage_configs(config), todo)
    with lock_run(run_dir) if lock else contextlib.nullcontext():
        if lock:
            check_run(run_dir, config, doc, entry.stage_configs(config), todo)
        _log_plan(config, packed.n_steps)
        write_run_documents(run_dir, config, dataset.name, doc, (dataset.source, dataset.env_id))
        yield ctx


def prepare_run(
    config: FitConfig,
    dataset: EpisodeDataset,
    run_dir: Path,
    progress: bool = True,
    stages: tuple[str, ...] | None = None,
) -> FitContext:
    """Check that ``stages`` (default: every stage of the method) may run in ``run_dir``, and
    only then write ``run.json`` and ``data.json``; pack the data for the stages and log the
    training plan. No lock is held: ``open_run`` holds one."""
    device = resolve_device(config.device)
    with _fitting(config, dataset, run_dir, progress, stages, lock=False, device=device) as ctx:
        return ctx


@contextlib.contextmanager
def open_run(
    config: FitConfig,
    dataset: EpisodeDataset,
    run_dir: Path,
    progress: bool = True,
    stages: tuple[str, ...] | None = None,
) -> Iterator[FitContext]:
    """``prepare_run`` holding the run directory's lock for the block, so that a second
    command on the directory fails at once, naming this one; in the process group that the
    environment names (torchrun's, ``unrest fit --nproc N``'s), if any."""
    with (
        distributed.process_group(resolve_device(config.device)) as device,
        _fitting(config, dataset, run_dir, progress, stages, lock=True, device=device) as ctx,
    ):
        yield ctx


def run_stage(ctx: FitContext, stage: str) -> dict[str, Any]:
    """Run one stage unless finished; returns its ``done.json`` summary."""
    entry: MethodEntry = method_entry(ctx.config.method)
    step = entry.stage(stage)
    main = distributed.is_main()
    if main:
        require_earlier(ctx.run_dir, entry.stage_names, stage)
    if distributed.from_main(main and begin_stage(ctx.run_dir, stage, step.config(ctx.config))):
        if main:
            log.info("stage %s: running", stage)
        if step.data_parallel:
            summary = step.run(ctx)
        elif main:
            with distributed.solo():
                summary = step.run(ctx)
        if main:
            finish_stage(ctx.run_dir, stage, summary)
        distributed.barrier()  # the next stage reads what this one wrote
    return stage_summary(ctx.run_dir, stage)


def fit(
    config: FitConfig, dataset: EpisodeDataset, run_dir: Path, progress: bool = True
) -> dict[str, dict[str, Any]]:
    """Run every stage of ``config.method``; finished stages are skipped."""
    with open_run(config, dataset, run_dir, progress) as ctx:
        return {stage: run_stage(ctx, stage) for stage in method_entry(config.method).stage_names}

"""One training loop for every model: AdamW, warm-up, clipping, logs, resumable checkpoints.

Determinism: the batch and the dropout noise of step ``s`` are drawn from generators seeded by
``(seed, s)`` alone, so a run resumed from a checkpoint at step ``s`` draws exactly what the
uninterrupted run would have drawn, and on CPU finishes with bit-identical weights.

Data parallel: under a process group (``unrest.engine.distributed``) each rank's ``loss_fn``
returns its shard's part of the batch's loss; DDP sums the gradients, rank 0 alone writes
logs and checkpoints, and every rank resumes from the same checkpoint.

Resumption: every ``checkpoint_every`` steps the model, optimiser and scheduler state go to
``checkpoints/NAME/step_XXXXXXXX/`` and a ``latest.json`` pointer is swapped in atomically;
a checkpoint directory that the pointer does not name is an unfinished write and is ignored.
"""

from __future__ import annotations

import csv
import logging
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from unrest.config import TrainConfig
from unrest.engine import distributed
from unrest.engine.checkpoint import CheckpointError, load_tensors, save_tensors
from unrest.files import atomic_write_json, read_json, refuse_links
from unrest.threads import apply_thread_policy, training_work

log = logging.getLogger(__name__)

TIMED_STEPS = 5
"""Steps timed at the start of a training to estimate the rest (a warning when over an hour)."""

LossFn = Callable[[np.random.Generator], torch.Tensor]
"""Draws a batch with the given generator and returns the scalar training loss: under a
process group, this rank's shard's part of it (``unrest.engine.distributed``)."""


def derived_steps(cfg: TrainConfig, n_samples: int) -> int:
    """The paper's rule: ``int(1e6 / len(dataset) * n_ref)`` epochs of ``len / batch`` steps."""
    if cfg.steps > 0:
        return cfg.steps
    epochs = max(1, int(1e6 / max(n_samples, 1) * cfg.n_ref))
    steps = epochs * math.ceil(n_samples / cfg.batch_size)
    return min(steps, cfg.max_steps) if cfg.max_steps > 0 else steps


def step_seed(seed: int, step: int, rank: int = 0) -> int:
    # Rank 0 draws the one-process run's noise; the other ranks their own, so that their rows'
    # dropout masks are no copies of rank 0's.
    key = [seed, step] if rank == 0 else [seed, step, rank]
    return int(np.random.SeedSequence(key).generate_state(1)[0])


def make_optimizer(module: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW with weight decay on matrices only (nanoGPT's ``p.dim() >= 2`` rule)."""
    decay = [p for p in module.parameters() if p.requires_grad and p.dim() >= 2]
    no_decay = [p for p in module.parameters() if p.requires_grad and p.dim() < 2]
    return torch.optim.AdamW(
        [
            {"params": decay, "weight_decay": cfg.weight_decay},
            {"params": no_decay, "weight_decay": 0.0},
        ],
        lr=cfg.lr,
    )


def warmup_scheduler(opt: torch.optim.Optimizer, warmup: int) -> torch.optim.lr_scheduler.LambdaLR:
    # The authors compute this warm-up but never apply it when lr decay is off (docs/method.md §6);
    # here it always drives the optimiser.
    return torch.optim.lr_scheduler.LambdaLR(
        opt, lambda step: min(1.0, (step + 1) / warmup) if warmup > 0 else 1.0
    )


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], Any]:
    state = opt.state_dict()
    tensors = {
        f"{idx}.{key}": value
        for idx, entry in state["state"].items()
        for key, value in entry.items()
        if isinstance(value, torch.Tensor)
    }
    return tensors, state["param_groups"]


def _load_optimizer(
    opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], groups: Any
) -> None:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, value in tensors.items():
        idx, key = name.split(".", 1)
        state.setdefault(int(idx), {})[key] = value
    opt.load_state_dict({"state": state, "param_groups": groups})


@dataclass(frozen=True)
class TrainResult:
    steps: int
    final_loss: float
    resumed_from: int
    seconds: float


class Checkpoints:
    """Step checkpoints of one training run under ``root``."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def latest(self) -> tuple[int, Path] | None:
        """The step and directory ``latest.json`` names, once checked against that directory:
        a pointer edited (or torn) to another step would resume training past its end and
        finish the stage with weights that never reached it."""
        # Saving prunes every other step_* folder: one that is a link would be pruned through.
        for step_dir in self.root.glob("step_*"):
            refuse_links(self.root, step_dir)
        pointer = self.root / "latest.json"
        if not pointer.is_file():
            return None
        doc = read_json(pointer, CheckpointError)
        step = doc.get("step") if isinstance(doc, dict) else None
        if not isinstance(step, int) or isinstance(step, bool) or step < 1:
            raise CheckpointError(f"{pointer}: no valid step in {doc!r}")
        if set(doc) != {"step", "dir"}:
            raise CheckpointError(f"{pointer}: expected the keys step and dir, got {sorted(doc)}")
        directory = self.root / f"step_{step:08d}"
        if doc.get("dir") != directory.name:
            raise CheckpointError(f"{pointer}: step {step} is not in {doc.get('dir')!r}")
        for name in ("model.safetensors", "optimizer.safetensors", "state.json"):
            if not (directory / name).is_file():
                raise CheckpointError(f"{pointer}: its checkpoint lacks {directory / name}")
        state = read_json(directory / "state.json", CheckpointError)
        loss = state.get("loss") if isinstance(state, dict) else None
        if not isinstance(state, dict) or state.get("step") != step:
            raise CheckpointError(f"{directory / 'state.json'} is not the state of step {step}")
        if loss is not None and not (isinstance(loss, int | float) and math.isfinite(loss)):
            raise CheckpointError(f"{directory / 'state.json'}: loss {loss!r} is not finite")
        return step, directory

    def save(
        self,
        step: int,
        module: nn.Module,
        opt: torch.optim.Optimizer,
        sched: torch.optim.lr_scheduler.LRScheduler,
        loss: float,
    ) -> None:
        directory = self.root / f"step_{step:08d}"
        previous = self.latest()
        if previous is not None and previous[0] == step:
            return  # already on disk; training is deterministic, so it would be identical
        if directory.exists():
            shutil.rmtree(directory)  # a torn write that no pointer names
        save_tensors(directory / "model.safetensors", module.state_dict())
        opt_tensors, groups = _optimizer_tensors(opt)
        save_tensors(directory / "optimizer.safetensors", opt_tensors)
        sched_state = {k: v for k, v in sched.state_dict().items() if k != "lr_lambdas"}
        atomic_write_json(
            directory / "state.json",
            {
                "step": step,
                "param_groups": groups,
                "scheduler": sched_state,
                "loss": loss if math.isfinite(loss) else None,  # none logged yet
            },
        )
        atomic_write_json(self.root / "latest.json", {"step": step, "dir": directory.name})
        # Only now is the old checkpoint unreferenced; clear it and any torn writes.
        for other in self.root.glob("step_*"):
            if other != directory:
                shutil.rmtree(other, ignore_errors=True)

    def restore(
        self,
        module: nn.Module,
        opt: torch.optim.Optimizer,
        sched: torch.optim.lr_scheduler.LRScheduler,
        device: torch.device,
    ) -> int:
        found = self.latest()
        if found is None:
            return 0
        step, directory = found
        module.load_state_dict(load_tensors(directory / "model.safetensors", device))
        state = read_json(directory / "state.json", CheckpointError)
        _load_optimizer(
            opt, load_tensors(directory / "optimizer.safetensors", device), state["param_groups"]
        )
        # The lambdas are code, not state, so the JSON omits them; LambdaLR.load_state_dict
        # still expects the key (None per group: keep the lambdas this run was built with).
        sched_state = dict(state["scheduler"])
        sched_state.setdefault("lr_lambdas", [None] * len(opt.param_groups))
        sched.load_state_dict(sched_state)
        return step


def _trim_csv(path: Path, up_to_step: int) -> None:
    """After a resume, drop log rows the interrupted run wrote past the checkpoint."""
    if not path.is_file():
        return
    with path.open() as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    kept = [rows[0]] + [r for r in rows[1:] if r and int(r[0]) <= up_to_step]
    with path.open("w", newline="") as f:
        csv.writer(f).writerows(kept)


class _Logs:
    """The CSV log and TensorBoard of one training; on ranks other than 0, nothing."""

    def __init__(self, work_dir: Path, name: str, start: int) -> None:
        self.enabled = distributed.is_main()
        if not self.enabled:
            return
        path = refuse_links(work_dir, work_dir / "logs" / f"{name}.csv")
        path.parent.mkdir(parents=True, exist_ok=True)
        _trim_csv(path, start)
        new = not path.is_file()
        self.file = path.open("a", newline="")
        self.csv = csv.writer(self.file)
        if new:
            self.csv.writerow(["step", "loss", "lr", "seconds"])
        from torch.utils.tensorboard import SummaryWriter

        tensorboard = refuse_links(work_dir, work_dir / "tensorboard" / name)
        self.writer = SummaryWriter(str(tensorboard), purge_step=start)

    def write(self, step: int, loss: float, lr: float, seconds: float) -> None:
        if not self.enabled:
            return
        self.csv.writerow([step, f"{loss:.6g}", f"{lr:.6g}", f"{seconds:.2f}"])
        self.file.flush()
        self.writer.add_scalar("loss", loss, step)
        self.writer.add_scalar("lr", lr, step)

    def close(self) -> None:
        if self.enabled:
            self.writer.close()
            self.file.close()


class _Step(nn.Module):
    """What DDP wraps: a forward that is the whole loss, since the models' losses are methods
    (``model.loss``) that DDP's forward would not see."""

    def __init__(self, module: nn.Module, loss_fn: LossFn) -> None:
        super().__init__()
        self.module = module
        self.loss_fn = loss_fn

    def forward(self, rng: np.random.Generator) -> torch.Tensor:
        return self.loss_fn(rng)


def train(
    module: nn.Module,
    loss_fn: LossFn,
    cfg: TrainConfig,
    *,
    n_samples: int,
    work_dir: Path,
    name: str,
    seed: int,
    progress: bool = True,
    stop_after: int | None = None,
) -> TrainResult:
    """Train ``module`` in place, resuming from ``work_dir/checkpoints/NAME`` if present.

    ``stop_after`` ends the call early after that many steps (as an interruption would),
    leaving a resumable checkpoint; tests use it.
    """
    world, rank, main = distributed.world(), distributed.rank(), distributed.is_main()
    distributed.check_batch(cfg.batch_size)
    apply_thread_policy(training_work(module, cfg.batch_size // world))
    device = next(module.parameters()).device
    total = derived_steps(cfg, n_samples)
    opt = make_optimizer(module, cfg)
    sched = warmup_scheduler(opt, cfg.warmup_steps)
    ckpts = Checkpoints(refuse_links(work_dir, work_dir / "checkpoints" / name))
    start = ckpts.restore(module, opt, sched, device)  # every rank reads the same checkpoint
    if start >= total:  # checkpoints are taken before the end only
        raise CheckpointError(
            f"{ckpts.root}: a checkpoint at step {start} of {total}; delete it to retrain"
        )
    step_loss = distributed.data_parallel(_Step(module, loss_fn), device)
    logs = _Logs(work_dir, name, start)
    t0 = time.perf_counter()
    loss_value = float("nan")
    module.train()
    end = total if stop_after is None else min(total, start + stop_after)
    try:
        bar = tqdm(
            range(start, end),
            initial=start,
            total=total,
            desc=name,
            disable=not (progress and main),
            leave=False,
            dynamic_ncols=True,
        )
        for step in bar:
            torch.manual_seed(step_seed(seed, step, rank))
            rng = np.random.default_rng([seed, step])  # the same batch on every rank
            loss = step_loss(rng)
            batch_loss = distributed.total(loss)  # every rank sees it: all stop alike
            if not torch.isfinite(batch_loss):
                raise FloatingPointError(f"{name}: loss became {batch_loss.item()} at step {step}")
            opt.zero_grad(set_to_none=True)
            # DDP averages the ranks' gradients; their sum is the batch's.
            (loss * world).backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(module.parameters(), cfg.grad_clip)
            opt.step()
            sched.step()
            done = step + 1
            if done % cfg.log_every == 0 or done == total:
                loss_value = batch_loss.item()
                logs.write(done, loss_value, opt.param_groups[0]["lr"], time.perf_counter() - t0)
                bar.set_postfix(loss=f"{loss_value:.4f}")
            if main and done - start == TIMED_STEPS and done < total:
                _log_estimate(name, total - done, (time.perf_counter() - t0) / TIMED_STEPS)
            if main and done % cfg.checkpoint_every == 0 and done < total:
                ckpts.save(done, module, opt, sched, batch_loss.item())
        if main and end < total:
            ckpts.save(end, module, opt, sched, loss_value)
    finally:
        logs.close()
    return TrainResult(
        steps=end, final_loss=loss_value, resumed_from=start, seconds=time.perf_counter() - t0
    )


def _log_estimate(name: str, remaining: int, seconds_per_step: float) -> None:
    """How long the rest of a training takes at the pace of its first steps."""
    eta = remaining * seconds_per_step
    level = logging.WARNING if eta > 3600 else logging.INFO
    log.log(
        level,
        "%s: %d steps left, about %.1f hours at %.3g s/step%s",
        name,
        remaining,
        eta / 3600,
        seconds_per_step,
        " (over an hour: fewer with --steps or --set *.train.max_steps=N)" if eta > 3600 else "",
    )


def clear_checkpoints(work_dir: Path, name: str) -> None:
    if not distributed.is_main():
        return  # rank 0 owns the files; the others read the checkpoints at the start only
    shutil.rmtree(refuse_links(work_dir, work_dir / "checkpoints" / name), ignore_errors=True)

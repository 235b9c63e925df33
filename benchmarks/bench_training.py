"""Training throughput per core, and which CPU speed-ups pay.

Part 1, per model: ``unrest.pipeline.fit.fit`` (the product's stages, the one training loop)
on a toy-junction dataset at the ``tiny`` and ``small`` presets, one thread, a few steps per
model; timesteps/s = optimiser steps x batch x context / the stage's training seconds (the
return stage counts A and S together; the MLP baselines count transitions, context 1; ESPER
counts episode segments x segment length). bc and dt train the policy model, so the policy
row stands for them.

Part 2, the candidates, on the return ensembles A and S (K = 5 each, the costliest training
of a fit; every model shares the GPT trunk): each trained for the same number of samples
from the same initial weights and batches, with the stage's loss, AdamW, clipping and
warm-up (``make_optimizer``, ``warmup_scheduler``): fp32 eager (the reference), bf16 autocast,
``torch.compile`` (inductor's CPU backend), batch x2 / x4 with the learning rate scaled by
sqrt(batch) or linearly (and warm-up shortened with the steps). Each side's steps alternate in
two halves with the reference's so that load hits them alike. The speed ratio is steady-state
samples/s (the first step, which holds compilation, is timed apart); the quality check is the
Gaussian NLL on 4 fixed held-out batches after training, fp32, eval mode, over seeds.

Part 3: A and S as two processes (one thread each) against one process training both, same
steps, wall time.

Every figure carries ``os.getloadavg()`` at its measurement (the machine is shared).
"""

from __future__ import annotations

import functools
import math
import multiprocessing as mp
import os
import tempfile
import time
from contextlib import nullcontext
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common import parser, set_threads, write_result
from unrest.config import TRAINED_MODELS, GPTConfig, resolve_fit_config
from unrest.data.io import load_dataset
from unrest.data.windows import PackedDataset, pack
from unrest.engine.trainer import make_optimizer, warmup_scheduler
from unrest.methods.batches import random_windows, window_tensors
from unrest.models.return_model import ReturnModelSpec, ReturnTransformer
from unrest.pipeline.fit import fit

K, CONTEXT, MASK_PROB = 5, 10, 0.6
DATA = Path(os.environ.get("UNREST_BENCH_DATA", "/tmp/toy_junction_200.npz"))


def load() -> float:
    return round(os.getloadavg()[0], 2)


# ---------------------------------------------------------------------------------------------
# Part 1: the product's stages


def _trained(summary: dict[str, Any], prefix: str) -> dict[str, dict[str, Any]]:
    """The trained models of a stage summary (a flat one or one per model)."""
    if "seconds" in summary and "steps" in summary:
        return {prefix: summary}
    return {
        f"{prefix}/{k}": v for k, v in summary.items() if isinstance(v, dict) and "seconds" in v
    }


def per_model(preset: str, steps: int, dataset: Any) -> dict[str, Any]:
    rows: dict[str, Any] = {}
    for method in ("unrest", "marwil", "iql", "cql", "esper"):
        sets = [f"{m}.train.steps={steps}" for m in TRAINED_MODELS]
        sets += [f"{m}.train.log_every={steps}" for m in TRAINED_MODELS]
        sets += ["predictor.network_steps=5"]
        cfg = resolve_fit_config(preset, assignments=sets, method=method, device="cpu")
        with tempfile.TemporaryDirectory() as tmp:
            before = load()
            summaries = fit(cfg, dataset, Path(tmp) / "run", progress=False)
        stages = {"returns": "returns", "policy": "policy", "truncated": "truncated"}
        for stage, summary in summaries.items():
            if method != "unrest" and stage in stages:
                continue  # the decision model of esper / unrest's models: measured once
            for name, s in _trained(summary, stage if method == "unrest" else method).items():
                if stage == "baseline":
                    per_step, unit = getattr(cfg, method).train.batch_size, "transitions"
                elif method == "esper" and stage == "esper":
                    per_step = cfg.esper.train.batch_size * cfg.esper.segment
                    unit = "segment steps (upper bound)"
                elif stage in stages:
                    part = getattr(cfg, stage)
                    per_step, unit = part.train.batch_size * part.context, "window timesteps"
                else:
                    continue
                steps = sum(s["steps"]) if isinstance(s["steps"], list) else s["steps"]
                rate = steps * per_step / max(s["seconds"], 1e-9)  # esper: its two trainings
                rows[name] = {
                    "timesteps_per_s": rate,
                    "unit": unit,
                    "steps": steps,
                    "seconds": s["seconds"],
                    "load": [before, load()],
                }
                print(f"{preset:5s} {name:22s} {rate:9.0f} {unit}/s  (load {before})")
    return rows


# ---------------------------------------------------------------------------------------------
# Part 2: the candidates on the return ensembles


def _gpt(preset: str) -> GPTConfig:
    return resolve_fit_config(preset).returns.gpt


def _models(preset: str, packed: PackedDataset, seed: int) -> torch.nn.ModuleDict:
    targets = packed.returns(0.95)
    base = ReturnModelSpec(
        obs_dim=packed.states.shape[1],
        act_dim=packed.actions.shape[1],
        context=CONTEXT,
        read_at="before_state",
        n_members=K,
        gpt=_gpt(preset),
        target_mean=float(targets.mean()),
        target_std=float(max(targets.std(), 1e-6)),
    )
    torch.manual_seed(seed)
    return torch.nn.ModuleDict(
        {"a": ReturnTransformer(base), "s": ReturnTransformer(replace(base, read_at="state"))}
    )


def _batch(packed: PackedDataset, rng: np.random.Generator, size: int) -> dict[str, torch.Tensor]:
    w = random_windows(packed, rng, size, CONTEXT)
    b = window_tensors(packed, w, torch.device("cpu"))
    b["y"] = torch.from_numpy(packed.returns(0.95).astype(np.float32)[w.index])
    for name in ("a", "s"):
        member = torch.from_numpy((rng.random((K, size)) < MASK_PROB).astype(np.float32))
        b[name] = member[:, :, None] * b["mask"][None]  # [K, B, L]
    return b


def _loss(models: Any, b: dict[str, torch.Tensor]) -> torch.Tensor:
    return sum(models[n].loss(b["states"], b["actions"], b["y"], b[n]) for n in ("a", "s"))


class Side:
    """One candidate: its models, optimiser and batches, trained in slices."""

    def __init__(self, variant: dict[str, Any], preset: str, packed: PackedDataset, seed: int):
        self.v, self.packed = variant, packed
        cfg = resolve_fit_config(preset).returns.train
        self.batch = cfg.batch_size * variant["batch_x"]
        self.steps = variant["samples"] // self.batch
        lr = cfg.lr * (variant["batch_x"] ** (1.0 if variant["lr_rule"] == "linear" else 0.5))
        self.models = _models(preset, packed, seed)
        if variant["compile"]:
            # in place: ``loss`` calls ``self(...)``, which a ``torch.compile`` wrapper would
            # not reach; the state_dict keys stay the module's own (no ``_orig_mod.``)
            for m in self.models.values():
                m.compile()
        self.opt = make_optimizer(self.models, replace(cfg, lr=lr))
        self.sched = warmup_scheduler(self.opt, max(1, self.steps // 10))
        self.rng = np.random.default_rng([seed, 1])
        self.done, self.first_s, self.steady_s, self.loss = 0, 0.0, 0.0, float("nan")

    def run(self, n: int) -> None:
        self.models.train()
        autocast = torch.autocast("cpu", dtype=torch.bfloat16) if self.v["bf16"] else nullcontext()
        for _ in range(min(n, self.steps - self.done)):
            b = _batch(self.packed, self.rng, self.batch)
            t0 = time.perf_counter()
            with autocast:
                loss = _loss(self.models, b)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.models.parameters(), 0.25)
            self.opt.step()
            self.sched.step()
            seconds = time.perf_counter() - t0
            if self.done == 0:
                self.first_s = seconds
            else:
                self.steady_s += seconds
            self.done += 1
            self.loss = float(loss.detach())

    def held_out(self, batches: list[dict[str, torch.Tensor]]) -> float:
        self.models.eval()
        with torch.no_grad():
            return float(np.mean([float(_loss(self.models, b)) for b in batches]))

    def rate(self) -> float:
        return (self.done - 1) * self.batch * CONTEXT / max(self.steady_s, 1e-9)


VARIANTS: dict[str, dict[str, Any]] = {
    "fp32 eager": {},
    "bf16 autocast": {"bf16": True},
    "torch.compile": {"compile": True},
    "batch x2, lr x sqrt2": {"batch_x": 2},
    "batch x4, lr x2 (sqrt)": {"batch_x": 4},
    "batch x4, lr x4 (linear)": {"batch_x": 4, "lr_rule": "linear"},
}


SLOW = ("bf16 autocast", "torch.compile")
"""Measured on the first seed only: each costs minutes (compilation; bf16 without AMX)."""


def candidates(
    preset: str, packed: PackedDataset, samples: int, seeds: list[int], names: list[str]
) -> dict[str, Any]:
    held = [_batch(packed, np.random.default_rng([99, i]), 256) for i in range(4)]
    out: dict[str, Any] = {}
    for seed in seeds:
        sides = {
            name: Side(
                {"bf16": False, "compile": False, "batch_x": 1, "lr_rule": "sqrt", **VARIANTS[name]}
                | {"samples": samples},
                preset,
                packed,
                seed,
            )
            for name in ["fp32 eager", *names]
            if seed == seeds[0] or name not in SLOW
        }
        loads = [load()]
        for half in (1, 2):  # alternate every side in halves: load hits them alike
            for side in sides.values():
                side.run(math.ceil(side.steps / 2) if half == 1 else side.steps)
            loads.append(load())
        ref = sides["fp32 eager"]
        for name, side in sides.items():
            row = out.setdefault(name, {"speed_ratio": [], "held_out_nll": [], "seeds": []})
            row["seeds"].append(seed)
            row["speed_ratio"].append(side.rate() / ref.rate())
            row["held_out_nll"].append(side.held_out(held))
            row.setdefault("timesteps_per_s", []).append(side.rate())
            row.setdefault("first_step_s", []).append(side.first_s)
            row.setdefault("steps", side.steps)
            row.setdefault("batch", side.batch)
            row.setdefault("load", []).append(loads)
            print(
                f"{preset:5s} seed {seed} {name:26s} x{side.rate() / ref.rate():5.2f} "
                f"({side.rate():7.0f} ts/s, first step {side.first_s:6.1f} s) "
                f"held-out NLL {row['held_out_nll'][-1]:.4f}  load {loads}"
            )
    return out


# ---------------------------------------------------------------------------------------------
# Part 3: A and S in two processes


@functools.cache
def _packed() -> PackedDataset:
    return pack(load_dataset(DATA))


def _train_alone(args: tuple[str, str, int, int]) -> float:
    """Train one of A / S (or both) for ``steps`` steps in this process; wall seconds."""
    preset, which, steps, seed = args
    torch.set_num_threads(1)
    packed = _packed()
    models = _models(preset, packed, seed)
    names = ("a", "s") if which == "both" else (which,)
    opt = make_optimizer(models, resolve_fit_config(preset).returns.train)
    rng = np.random.default_rng(seed)
    batch = resolve_fit_config(preset).returns.train.batch_size
    t0 = time.perf_counter()
    for _ in range(steps):
        b = _batch(packed, rng, batch)
        loss = sum(models[n].loss(b["states"], b["actions"], b["y"], b[n]) for n in names)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return time.perf_counter() - t0


def two_processes(preset: str, steps: int) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as pool:
        pool.map(_train_alone, [(preset, "a", 0, 0)] * 2, chunksize=1)  # imports, data
        before = load()
        t0 = time.perf_counter()
        pool.apply(_train_alone, ((preset, "both", steps, 0),))
        one = time.perf_counter() - t0
        t0 = time.perf_counter()
        pool.map(_train_alone, [(preset, "a", steps, 0), (preset, "s", steps, 0)])
        two = time.perf_counter() - t0
    ratio = one / two
    print(f"{preset:5s} A and S: one process {one:.1f} s, two processes {two:.1f} s: x{ratio:.2f}")
    return {"one_process_s": one, "two_processes_s": two, "speed_ratio": ratio,
            "steps": steps, "load": [before, load()]}  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Part 4: the end-to-end UNREST fit, the preset's defaults against the chosen speed-ups

CHOSEN: list[str] = []
"""Assignments that turn on what part 2 kept (empty: nothing was kept, see the README)."""


def end_to_end(preset: str, steps: int, dataset: Any) -> dict[str, Any]:
    sides = {"defaults": [], "chosen": CHOSEN}
    out: dict[str, Any] = {}
    for name, extra in sides.items():
        sets = [f"{m}.train.steps={steps}" for m in ("returns", "policy", "truncated")]
        cfg = resolve_fit_config(preset, assignments=[*sets, *extra], device="cpu")
        with tempfile.TemporaryDirectory() as tmp:
            before, t0 = load(), time.perf_counter()
            summaries = fit(cfg, dataset, Path(tmp) / "run", progress=False)
            wall = time.perf_counter() - t0
        losses = {
            k: v["final_loss"]
            for stage in ("returns", "policy", "truncated")
            for k, v in _trained(summaries[stage], stage).items()
        }
        out[name] = {"wall_s": wall, "final_loss": losses, "load": [before, load()]}
        print(f"{preset:5s} end to end, {name}: {wall:.1f} s, losses {losses}, load {before}")
    out["speed_ratio"] = out["defaults"]["wall_s"] / out["chosen"]["wall_s"]
    out["steps"], out["chosen_assignments"] = steps, CHOSEN
    return out


def main() -> None:
    p = parser(__doc__ or "")
    p.add_argument("--presets", default="tiny,small")
    p.add_argument("--parts", default="1,2,3")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--variants", default="", help="comma-separated part-2 candidates (all)")
    args = p.parse_args()
    threads = set_threads(args.threads or 1)
    # a cold inductor cache, so that compilation is timed as a user's first fit pays it
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="inductor-")
    os.environ.setdefault("UNREST_THREADS", str(threads))
    if not DATA.is_file():
        raise SystemExit(
            f"collect the data first: unrest collect --env unrest/ToyDriving-v0 --episodes 200 "
            f"--out {DATA}"
        )
    dataset = load_dataset(DATA)
    packed = pack(dataset)
    # per preset: (steps per model in part 1, samples per candidate, extra candidates)
    sizes = {"tiny": (30, 64 * 120), "small": (8, 64 * 24)}
    if args.quick:
        sizes = {"tiny": (3, 64 * 8), "small": (2, 64 * 4)}
    result: dict[str, Any] = {"threads": threads, "data": DATA.name, "presets": {}}
    for preset in args.presets.split(","):
        model_steps, samples = sizes[preset]
        part: dict[str, Any] = {}
        if "1" in args.parts:
            part["per_model"] = per_model(preset, model_steps, dataset)
        if "2" in args.parts:
            # bf16 at small: 5x slower per step at tiny already, minutes per step here
            skip = ("fp32 eager", "bf16 autocast") if preset == "small" else ("fp32 eager",)
            names = [n for n in VARIANTS if n not in skip]
            if args.variants:
                names = [n for n in names if n in args.variants.split(",")]
            part["candidates"] = candidates(preset, packed, samples, list(range(args.seeds)), names)
        if "3" in args.parts:
            part["two_processes"] = two_processes(preset, 3 if args.quick else 6)
        if "4" in args.parts:
            part["end_to_end"] = end_to_end(preset, 2 if args.quick else 40, dataset)
        result["presets"][preset] = part
    write_result("training" + ("_quick" if args.quick else ""), result, args.out)


if __name__ == "__main__":
    main()

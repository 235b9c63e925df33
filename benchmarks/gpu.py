"""UNREST's figures on one GPU at the paper's sizes, beside the paper's Table 4.

Everything runs through the product: ``unrest.pipeline.fit.fit`` fits an UNREST run at the
``paper`` preset (4 layers, 8 heads, 128 wide, batch 256, history 10; K = 5 members in each of
the return ensembles A and S) on driving-like synthetic data, every trained model taking
``--train-steps`` optimiser steps, after a warm-up fit of ``--warmup-steps`` steps per model
on a small dataset (CUDA context, cuBLAS handles, the allocator's pools and the first kernels
are paid there, not in the timed fit). Then, on the fitted run:

* training steps/s: each stage's optimiser steps over the training seconds that the product's
  loop (``unrest.engine.trainer.train``) measures; that loop reads every step's loss on the host
  (its finiteness check) and the last one with ``.item()``, so the GPU has finished every step
  it is charged for. A step is the product's: its batch is drawn on the host and copied to
  the device, as in a real fit. The return ensembles (A and S, one step) and the policy are
  the figures; one UNREST iteration (ensembles + policy + truncated-return model, one step
  each) is what the paper's training time per iteration compares with;
* labelling: ``label_uncertainty`` (A and S over every window of the packed dataset, at the
  fit's batch size) for ``--label-passes`` passes after a warm-up pass over a small dataset,
  bracketed by ``torch.cuda.synchronize``; u_t labels per second;
* planner step: ``unrest.load_planner`` on the fitted run, ``--planner-warmup`` steps and then
  ``--planner-steps`` timed ``act`` calls (one environment, a reset every ``EPISODE`` steps),
  each bracketed by ``torch.cuda.synchronize``; p50, p99 and mean latency (the uncertainty
  predictor's nearest-neighbour query runs on the host, as in the product);
* peak memory of each phase: ``torch.cuda.max_memory_allocated`` (reset before the phase) on a
  GPU; on a CPU the process's peak RSS so far (``ru_maxrss``, never reset).

Every figure is ``{"value", "unit", "wall_s", "paper"}``: ``paper`` is the Table 4 entry it
compares with (``common.PAPER_TABLE4``, in the figure's unit), or None where the table has none
(labelling, the ensembles alone, absolute memory: the paper gives GPU usage relative to BC only).
The paper's figures come from an A10 (training) and a 3090 (inference) on its own data.

The defaults are sized to finish well within 8 minutes on one GPU (each phase's wall time is in
the JSON, and the script says when the whole run took longer). ``--smoke`` runs the same
code on the CPU at the ``tiny`` preset and tiny counts in seconds, for tests; its figures say
nothing about a GPU and go to a temporary file, not to ``results/``.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common import (
    PAPER_TABLE4,
    PAPER_TABLE4_HARDWARE,
    RESULTS,
    peak_rss_mb,
    percentiles_ms,
    synthetic_dataset,
    write_result,
)
from data import driving_states
from unrest import load_planner
from unrest.config import TRAINED_MODELS, FitConfig, resolve_fit_config
from unrest.data.windows import pack
from unrest.pipeline.fit import fit
from unrest.provenance import provenance
from unrest.runs import load_return_model
from unrest.uncertainty.estimate import label_uncertainty

OBS_DIM = 37  # synthetic_dataset's driving-like states
EPISODE = 200  # steps per synthetic episode, and planner steps between resets
WARMUP_TRANSITIONS = 2 * EPISODE
SCRATCH = Path(tempfile.gettempdir()) / "unrest-gpu-benchmark.json"


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def start_phase(device: torch.device) -> float:
    """Reset the GPU's peak-memory counter (a CPU's peak RSS cannot be reset); the start time."""
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    sync(device)
    return time.perf_counter()


def peak_memory_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return peak_rss_mb()


def figure(value: float, unit: str, wall_s: float, paper: dict[str, Any] | None) -> dict[str, Any]:
    return {"value": float(value), "unit": unit, "wall_s": wall_s, "paper": paper}


def paper(row: str, column: str, rate: bool) -> dict[str, Any]:
    """A Table 4 entry in the figure's unit (``rate``: per second, else milliseconds), naming
    what it is and where it ran."""
    seconds = PAPER_TABLE4[row][column]
    kind = "training" if column.startswith("train") else "inference"
    return {
        "value": 1 / seconds if rate else 1e3 * seconds,
        "unit": "per s" if rate else "ms",
        "table_s": seconds,
        "row": row,
        "column": column,
        "hardware": PAPER_TABLE4_HARDWARE[kind],
    }


def fit_config(preset: str, steps: int, device: str) -> FitConfig:
    return resolve_fit_config(
        preset,
        assignments=[f"{m}.train.steps={steps}" for m in TRAINED_MODELS],
        method="unrest",
        device=device,
    )


def training(summaries: dict[str, Any]) -> dict[str, float]:
    """Seconds per optimiser step of each UNREST model, from the fit's stage summaries."""
    per_step = {}
    # the policy stage holds one summary per model it trained; UNREST's is named "policy"
    for name, s in (
        ("returns", summaries["returns"]),
        ("policy", summaries["policy"]["policy"]),
        ("truncated", summaries["truncated"]),
    ):
        per_step[name] = s["seconds"] / s["steps"]
    return per_step


def measure_labelling(
    run: Path, config: FitConfig, packed: Any, warm: Any, passes: int, device: torch.device
) -> tuple[float, float]:
    """u_t labels per second over ``packed``, and the phase's peak memory."""
    directory = run / "returns"
    model_a = load_return_model(directory, "model_a", device)
    model_s = load_return_model(directory, "model_s", device)

    def label(p: Any) -> None:
        label_uncertainty(
            model_a, model_s, p, context=config.returns.label_context, kl=config.segmentation.kl
        )

    label(warm)
    t0 = start_phase(device)
    for _ in range(passes):
        label(packed)
    sync(device)
    seconds = time.perf_counter() - t0
    return passes * packed.n_steps / seconds, peak_memory_mb(device)


def measure_planner(
    run: Path, device: torch.device, warmup: int, steps: int
) -> tuple[np.ndarray, float]:
    """Seconds of each timed planner step, and the phase's peak memory."""
    planner = load_planner(run, device=str(device))
    rng = np.random.default_rng(3)
    obs = driving_states(warmup + steps, OBS_DIM, rng)
    rewards = rng.normal(size=warmup + steps)
    times = np.empty(steps)
    start_phase(device)
    for t in range(warmup + steps):
        if t % EPISODE == 0:
            planner.reset()
        sync(device)
        t0 = time.perf_counter()
        planner.act(obs[t], float(rewards[t]))
        sync(device)
        if t >= warmup:
            times[t - warmup] = time.perf_counter() - t0
    return times, peak_memory_mb(device)


def run(args: Any) -> dict[str, Any]:
    device = torch.device(args.device)
    dataset = synthetic_dataset(args.transitions, episode_length=EPISODE, obs_dim=OBS_DIM)
    small = synthetic_dataset(WARMUP_TRANSITIONS, episode_length=EPISODE, seed=1)
    config = fit_config(args.preset, args.train_steps, args.device)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="unrest-gpu-") as tmp:
        run_dir = Path(tmp) / "run"
        warm = fit_config(args.preset, args.warmup_steps, args.device)
        fit(warm, small, Path(tmp) / "warm", progress=False)
        warm_s = time.perf_counter() - started
        print(f"warm-up fit: {warm_s:.1f} s", flush=True)

        t0 = start_phase(device)
        per_step = training(fit(config, dataset, run_dir, progress=False))
        fit_s, fit_peak = time.perf_counter() - t0, peak_memory_mb(device)
        print(f"timed fit: {fit_s:.1f} s; s/step {per_step}", flush=True)

        packed, warm_packed = pack(dataset, dataset.norm_stats()), pack(small, small.norm_stats())
        t0 = time.perf_counter()
        rate, label_peak = measure_labelling(
            run_dir, config, packed, warm_packed, args.label_passes, device
        )
        label_s = time.perf_counter() - t0
        print(f"labelling: {rate:.0f} u_t labels/s", flush=True)

        t0 = time.perf_counter()
        times, planner_peak = measure_planner(
            run_dir, device, args.planner_warmup, args.planner_steps
        )
        planner_s = time.perf_counter() - t0
    latency = percentiles_ms(times)
    print(f"planner step: {latency}", flush=True)
    iteration_s = sum(per_step.values())
    # Table 4 gives the mean time of a step, set beside each of its statistics here
    inference = paper("unrest", "inference_s_per_step", rate=False)
    figures = {
        "labelling_labels_per_s": figure(rate, "u_t labels/s", label_s, None),
        "ensemble_train_steps_per_s": figure(
            1 / per_step["returns"], "steps/s (A and S, K members each)", fit_s, None
        ),
        "policy_train_steps_per_s": figure(
            1 / per_step["policy"],
            "steps/s",
            fit_s,
            # the policy is a decision transformer on DT's trunk: its step is DT's row's
            paper("dt", "train_s_per_iteration", rate=True),
        ),
        "unrest_train_iterations_per_s": figure(
            1 / iteration_s,
            "iterations/s (one step of the ensembles, the policy and the truncated model)",
            fit_s,
            paper("unrest", "train_s_per_iteration", rate=True),
        ),
        "planner_step_p50_ms": figure(latency["p50_ms"], "ms", planner_s, inference),
        "planner_step_p99_ms": figure(latency["p99_ms"], "ms", planner_s, inference),
        "planner_step_mean_ms": figure(latency["mean_ms"], "ms", planner_s, inference),
        "fit_peak_memory_mb": figure(fit_peak, "MiB", fit_s, None),
        "labelling_peak_memory_mb": figure(label_peak, "MiB", label_s, None),
        "planner_peak_memory_mb": figure(planner_peak, "MiB", planner_s, None),
    }
    total_s = time.perf_counter() - started
    return {
        "smoke": args.smoke,
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "torch": torch.__version__,
        "torch_cuda": torch.version.cuda,
        "memory_kind": "cuda_max_allocated" if device.type == "cuda" else "cpu_peak_rss_so_far",
        "provenance": provenance(),
        "settings": {
            "preset": args.preset,
            "transitions": len(dataset),
            "train_steps": args.train_steps,
            "warmup_steps": args.warmup_steps,
            "label_passes": args.label_passes,
            "planner_warmup": args.planner_warmup,
            "planner_steps": args.planner_steps,
            "gpt": asdict(config.returns.gpt),
            "batch_size": config.returns.train.batch_size,
            "ensemble_size": config.returns.ensemble_size,
            "history": config.policy.context,
        },
        "warmup_fit_s": warm_s,
        "total_s": total_s,
        "figures": figures,
    }


SMOKE = {
    "device": "cpu",
    "preset": "tiny",
    "transitions": 3 * EPISODE,
    "train_steps": 2,
    "warmup_steps": 1,
    "label_passes": 1,
    "planner_warmup": 2,
    "planner_steps": 20,
}
"""``--smoke``: the same path on the CPU at the tiny preset, a few seconds."""


def main() -> None:
    import argparse

    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"JSON path (default on a GPU {RESULTS / 'gpu.json'}; on a CPU, --smoke included, "
        f"{SCRATCH}: a CPU run is no GPU result)",
    )
    p.add_argument(
        "--smoke",
        action="store_true",
        help="CPU, tiny preset, a few steps: a test of the script, not a measurement (sets "
        + ", ".join(f"--{k.replace('_', '-')} {v}" for k, v in SMOKE.items())
        + "; its JSON goes to a temporary file)",
    )
    p.add_argument("--device", default="cuda", help="torch device (default %(default)s)")
    p.add_argument(
        "--preset", default="paper", help="unrest.config preset: sizes, batch (default %(default)s)"
    )
    p.add_argument(
        "--transitions",
        type=int,
        default=50_000,
        help="synthetic transitions fitted, labelled and indexed by the predictor "
        "(default %(default)s; up to 50k the predictor is exact brute force)",
    )
    p.add_argument(
        "--train-steps",
        type=int,
        default=200,
        help="timed optimiser steps of every model (default %(default)s)",
    )
    p.add_argument(
        "--warmup-steps",
        type=int,
        default=3,
        help="optimiser steps per model of the untimed warm-up fit (default %(default)s)",
    )
    p.add_argument(
        "--label-passes",
        type=int,
        default=3,
        help="timed labelling passes over the dataset (default %(default)s)",
    )
    p.add_argument(
        "--planner-warmup",
        type=int,
        default=50,
        help="untimed planner steps first (default %(default)s)",
    )
    p.add_argument(
        "--planner-steps", type=int, default=2000, help="timed planner steps (default %(default)s)"
    )
    args = p.parse_args()
    if args.smoke:
        for key, value in SMOKE.items():
            setattr(args, key, value)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("no CUDA device here: --smoke runs the CPU test, --device cpu forces CPU")
    out = args.out or (RESULTS / "gpu.json" if args.device.startswith("cuda") else SCRATCH)
    result = run(args)
    write_result("gpu", result, out)
    if result["total_s"] > 480:
        print(f"took {result['total_s']:.0f} s, over the 8-minute budget: lower the counts")


if __name__ == "__main__":
    main()

"""Item 6: end-to-end training wall time, UNREST against DT alone, same data and steps.

Both run ``unrest.pipeline.fit.fit`` on the same synthetic driving-like data set with every
model trained the same number of optimiser steps (what ``unrest fit --steps N`` does).
UNREST: return ensembles A and S (K = 5 each), labelling u_t, segmentation, the policy, the
truncated-return predictor and the test-time uncertainty predictor. DT: its policy. Each
stage's own wall time is read from the run, so the table shows where UNREST's time goes.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from common import parser, report, set_threads, synthetic_dataset, write_result
from unrest.config import resolve_fit_config
from unrest.methods import method_entry
from unrest.pipeline.fit import prepare_run, run_stage


def run(method: str, preset: str, steps: int, dataset: Any, root: Path) -> dict[str, Any]:
    cfg = resolve_fit_config(
        preset,
        assignments=[f"{m}.train.steps={steps}" for m in ("returns", "policy", "truncated")],
        method=method,
        device="cpu",
    )
    t0 = time.perf_counter()
    ctx = prepare_run(cfg, dataset, root / method, progress=False)
    stage_s: dict[str, float] = {"prepare": time.perf_counter() - t0}
    summary = {}
    for stage in method_entry(method).stage_names:
        t1 = time.perf_counter()
        summary[stage] = run_stage(ctx, stage)
        stage_s[stage] = time.perf_counter() - t1
    return {"total_s": time.perf_counter() - t0, "stage_seconds": stage_s, "summary": summary}


def main() -> None:
    p = parser(__doc__ or "")
    p.add_argument("--transitions", type=int, default=4000)
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--preset", default="paper")
    args = p.parse_args()
    if args.quick:
        args.transitions, args.steps, args.preset = 1000, 10, "tiny"
        args.threads = args.threads or 1  # tiny kernels: a thread pool only adds waiting
    threads = set_threads(args.threads)
    torch.manual_seed(0)
    dataset = synthetic_dataset(args.transitions, episode_length=200)
    root = Path(tempfile.mkdtemp(prefix="unrest-e2e-"))
    try:
        # warm-up (imports, allocator, TensorBoard), so that the first method timed pays none
        run("dt", args.preset, 1, synthetic_dataset(600, episode_length=200), root / "warm")
        results = {
            method: run(method, args.preset, args.steps, dataset, root)
            for method in ("dt", "unrest")
        }
    finally:
        shutil.rmtree(root, ignore_errors=True)
    ratio = results["unrest"]["total_s"] / results["dt"]["total_s"]
    for method, r in results.items():
        stages = ", ".join(f"{k} {v:.1f} s" for k, v in r["stage_seconds"].items())
        print(f"{method}: {r['total_s']:.1f} s in all ({stages})")
    report("UNREST / DT wall time", ratio, "<= 1.3x", ratio <= 1.3)
    write_result(
        "end_to_end" + ("_quick" if args.quick else ""),
        {
            "preset": args.preset,
            "transitions": args.transitions,
            "steps_per_model": args.steps,
            "threads": threads,
            "dt_s": results["dt"]["total_s"],
            "unrest_s": results["unrest"]["total_s"],
            "stage_seconds": {m: r["stage_seconds"] for m, r in results.items()},
            "stages": {m: r["summary"] for m, r in results.items()},
            "ratio": ratio,
            "target": "<= 1.3x",
            "met": ratio <= 1.3,
        },
        args.out,
    )


if __name__ == "__main__":
    main()

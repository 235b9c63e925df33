"""Item 7: peak memory (RSS) of UNREST training on 1M transitions.

A child process packs 1M driving-like transitions and runs every UNREST stage of
``unrest.pipeline.fit`` at the paper's model size and batch (2 optimiser steps per model:
memory does not grow with steps), recording the peak RSS after each stage. Labelling 1M
timesteps at the paper's size takes hours on this CPU, so the labelling stage's models run
on the first ``--label-steps`` timesteps while every array the real labelling sizes by the
data set (the [N, context] window index, mask and read positions, the five [N] outputs) is
allocated at full size; the per-batch memory is the same as the full run's. Compared with
the 4 GB budget; with a GPU, CUDA's max allocated is recorded too.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from common import parser, peak_rss_mb, report, set_threads, write_result


def child(transitions: int, label_steps: int, steps: int) -> dict[str, Any]:
    import numpy as np
    import torch

    import unrest.methods.returns as returns_stages
    import unrest.pipeline.fit as fit_mod
    from common import synthetic_dataset
    from unrest.config import resolve_fit_config
    from unrest.data.windows import PackedDataset, history_index
    from unrest.methods import method_entry

    real_label = returns_stages.label_uncertainty

    def label_prefix(model_a: Any, model_s: Any, packed: PackedDataset, **kw: Any) -> Any:
        n = packed.n_steps
        full_index = history_index(packed, kw["context"])  # the full-size index arrays
        m = min(n, label_steps)
        head = PackedDataset(
            **{
                f: getattr(packed, f)[:m] if f != "norm" else packed.norm
                for f in packed.__dataclass_fields__
            }
        )
        if m < n:  # keep the head inside whole episodes' bounds
            object.__setattr__(head, "episode_end", np.minimum(head.episode_end, m))
        labels = real_label(model_a, model_s, head, **kw)
        out = {
            k: np.resize(getattr(labels, k), n) for k in ("u", "mean_a", "var_a", "mean_s", "var_s")
        }
        del full_index
        return type(labels)(**out)

    returns_stages.label_uncertainty = label_prefix  # type: ignore[assignment]
    record: dict[str, Any] = {"start_mb": peak_rss_mb()}
    t0 = time.perf_counter()
    dataset = synthetic_dataset(transitions, episode_length=200)
    record["dataset_mb"] = peak_rss_mb()
    cfg = resolve_fit_config(
        "paper",
        assignments=[f"{m}.train.steps={steps}" for m in ("returns", "policy", "truncated")],
        method="unrest",
        device="cuda" if torch.cuda.is_available() else "cpu",
    )
    with tempfile.TemporaryDirectory(prefix="unrest-mem-") as root:
        ctx = fit_mod.prepare_run(cfg, dataset, Path(root) / "run", progress=False)
        record["after_prepare_mb"] = peak_rss_mb()
        for stage in method_entry("unrest").stage_names:
            t1 = time.perf_counter()
            fit_mod.run_stage(ctx, stage)
            record[f"after_{stage}_mb"] = peak_rss_mb()
            record[f"{stage}_s"] = time.perf_counter() - t1
    record["peak_rss_mb"] = peak_rss_mb()
    record["seconds"] = time.perf_counter() - t0
    if torch.cuda.is_available():
        record["cuda_max_allocated_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return record


def main() -> None:
    p = parser(__doc__ or "")
    p.add_argument("--transitions", type=int, default=1_000_000)
    p.add_argument("--label-steps", type=int, default=4000)
    p.add_argument("--steps", type=int, default=2)
    p.add_argument("--child", action="store_true", help=argparse_hidden())
    args = p.parse_args()
    if args.quick:
        args.transitions, args.label_steps = 100_000, 500
    if args.child:
        set_threads(args.threads)
        print("RESULT " + json.dumps(child(args.transitions, args.label_steps, args.steps)))
        return
    cmd = [
        sys.executable,
        __file__,
        "--child",
        "--transitions",
        str(args.transitions),
        "--label-steps",
        str(args.label_steps),
        "--steps",
        str(args.steps),
        "--threads",
        str(args.threads),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(__file__).parent)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        sys.stderr.write(proc.stdout + proc.stderr)
        raise SystemExit(f"memory child failed with exit code {proc.returncode}")
    rec = json.loads(lines[-1][len("RESULT ") :])
    for key, value in rec.items():
        print(f"  {key}: {value:.1f}")
    gb = rec["peak_rss_mb"] / 1024
    report(f"peak RSS, {args.transitions} transitions (GB)", gb, "<= 4 GB", gb <= 4.0)
    write_result(
        "memory" + ("_quick" if args.quick else ""),
        {
            "transitions": args.transitions,
            "label_steps": args.label_steps,
            "steps_per_model": args.steps,
            "record": rec,
            "peak_rss_gb": gb,
            "target": "<= 4 GB RSS",
            "met": gb <= 4.0,
        },
        args.out,
    )


def argparse_hidden() -> str:
    import argparse

    return argparse.SUPPRESS


if __name__ == "__main__":
    main()

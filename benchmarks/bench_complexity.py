"""Paper Table 4 (App. "Complexity Comparisons"): every method's parameters, training time per
iteration, inference time per env step and training memory, in the paper's layout.

Every method of ``unrest fit`` (``unrest.config.Method``) is fitted on the same expert data of
the toy junction (``unrest/ToyDriving-v0``) at one preset, each trained model taking ``--steps``
optimiser steps, then drives its fitted policy on the junction for ``--episodes`` episodes with
one env. Each method runs in a child process of its own, so that its memory is its own.

* parameters: every tensor of the run directory's safetensors files (UNREST counts its return
  ensembles A and S, the truncated-return predictor and the policy; a planner reads all but A
  and S);
* training time: the fit's wall time over ``--steps``, so a method that trains several models
  pays for each, and UNREST's labelling, segmentation and predictor build are included (the
  paper's "w.r.t. multiple iterations");
* inference time: the wall time of the policy's ``act`` per env step (one env, the planner's
  whole step: UNREST's uncertainty query and truncated-return resets included);
* memory: on a GPU, CUDA's max allocated during the fit (the paper's "GPU usage", one training
  model); on a CPU, the peak RSS the fit added to the process after imports and data loading.

The paper's figures are ``common.PAPER_TABLE4`` (an A10 for training, a 3090 for inference);
the ratios to BC are the comparable part.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
import typing
from pathlib import Path
from typing import Any

import numpy as np

from common import RESULTS, parser, peak_rss_mb, write_result

ENV = "unrest/ToyDriving-v0"
HERE = Path(__file__).resolve().parent


def parameters(run: Path) -> int:
    from safetensors import safe_open

    total = 0
    for path in run.rglob("*.safetensors"):
        with safe_open(str(path), "pt") as f:
            for key in f.keys():  # noqa: SIM118 - safe_open has no iterator
                total += int(np.prod(f.get_slice(key).get_shape()))
    return total


class TimedPolicy:
    """A ``BatchPolicy`` that times its inner policy's ``act``."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.times = inner, []  # type: list[float]
        self.info = inner.info

    def reset(self, rows: Any = None, seeds: Any = None) -> None:
        self.inner.reset(rows, seeds)

    def act(self, observations: np.ndarray, rewards: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        out = self.inner.act(observations, rewards)
        self.times.append(time.perf_counter() - t0)
        self.info = self.inner.info
        return out


def child(method: str, data: Path, root: Path, preset: str, steps: int, episodes: int) -> None:
    import gymnasium as gym
    import torch

    import unrest.envs  # noqa: F401 - registers the env ids
    from unrest.config import TRAINED_MODELS, resolve_fit_config
    from unrest.data.io import load_dataset
    from unrest.evaluation.evaluate import load_policy
    from unrest.pipeline.fit import fit
    from unrest.rollout import lockstep

    torch.set_num_threads(1)
    dataset = load_dataset(data)
    cuda = torch.cuda.is_available()
    config = resolve_fit_config(
        preset,
        assignments=[f"{m}.train.steps={steps}" for m in TRAINED_MODELS],
        method=method,
        device="cuda" if cuda else "cpu",
    )
    run = root / method
    before_mb = peak_rss_mb()
    t0 = time.perf_counter()
    fit(config, dataset, run, progress=False)
    fit_s = time.perf_counter() - t0
    memory_mb = torch.cuda.max_memory_allocated() / 2**20 if cuda else peak_rss_mb() - before_mb
    policy = TimedPolicy(load_policy(run, n_envs=1, device="cuda" if cuda else "cpu"))
    env = gym.make(ENV)
    lockstep([env], policy, range(episodes), seed=50_000, on_step=lambda step: None)
    times = np.array(policy.times[3:])  # the first calls pay lazy initialisation
    print(
        json.dumps(
            {
                "method": method,
                "parameters": parameters(run),
                "train_s_per_iteration": fit_s / steps,
                "fit_s": fit_s,
                "inference_s_per_step": float(times.mean()),
                "inference_s_per_step_std": float(times.std()),
                "inference_steps": int(times.size),
                "memory_mb": memory_mb,
                "memory_kind": "cuda_max_allocated" if cuda else "cpu_peak_rss_added",
                "load_average": list(os.getloadavg()),
            }
        )
    )


def kept_rows(
    path: Path, settings: dict[str, Any], new: list[dict[str, Any]]
) -> list[dict[str, Any]]:
    """The rows of an earlier run with the same settings for the methods not measured now, so
    that ``--methods`` adds or refreshes columns (each row records the machine's load)."""
    if not path.is_file():
        return []
    doc = json.loads(path.read_text())
    if doc.get("settings") != settings:
        return []
    measured = {r["method"] for r in new}
    return [r for r in doc["rows"] if r["method"] not in measured]


def table(rows: list[dict[str, Any]]) -> str:
    """Table 4's layout: one column per method, times in 10^-2 s, memory also relative to BC."""
    bc = next((r for r in rows if r["method"] == "bc"), rows[0])
    head = "| Metric | " + " | ".join(r["method"].upper() for r in rows) + " |"
    lines = [head, "|---" * (len(rows) + 1) + "|"]
    specs = (
        ("Parameters (thousands)", lambda r: f"{r['parameters'] / 1e3:.1f}"),
        ("Memory (MiB)", lambda r: f"{r['memory_mb']:.0f}"),
        ("Memory relative to BC", lambda r: f"{r['memory_mb'] / max(bc['memory_mb'], 1e-9):.2f}"),
        ("Training time (1e-2 s / iteration)", lambda r: f"{100 * r['train_s_per_iteration']:.2f}"),
        (
            "Inference time (1e-2 s / step)",
            lambda r: (
                f"{100 * r['inference_s_per_step']:.2f} ± {100 * r['inference_s_per_step_std']:.2f}"
            ),
        ),
    )
    for label, cell in specs:
        lines.append(f"| {label} | " + " | ".join(cell(r) for r in rows) + " |")
    return "\n".join(lines)


def main() -> None:
    from unrest.config import Method

    p = parser(__doc__ or "")
    p.add_argument("--preset", default="tiny", help="model sizes of every method")
    p.add_argument("--steps", type=int, default=200, help="optimiser steps of every model")
    p.add_argument("--collect-episodes", type=int, default=100)
    p.add_argument("--episodes", type=int, default=3, help="inference episodes per method")
    p.add_argument("--methods", nargs="*", default=list(typing.get_args(Method)))
    p.add_argument("--child", nargs=5, metavar=("METHOD", "DATA", "ROOT", "PRESET", "STEPS"))
    args = p.parse_args()
    if args.child:
        method, data, root, preset, steps = args.child
        child(method, Path(data), Path(root), preset, int(steps), args.episodes)
        return
    if args.quick:
        args.steps, args.collect_episodes, args.episodes = 20, 20, 1
        args.methods = ["bc", "dt", "unrest"]
    from unrest.pipeline.collect import collect_dataset

    env = {**os.environ, "OMP_NUM_THREADS": "1", "UNREST_THREADS": "1"}
    with tempfile.TemporaryDirectory(prefix="unrest-complexity-") as tmp:
        data = collect_dataset(
            ENV, args.collect_episodes, Path(tmp) / "toy.npz", seed=0, progress=False
        )
        rows = []
        for method in args.methods:
            cmd = [
                sys.executable, str(Path(__file__).resolve()), "--episodes", str(args.episodes),
                "--child", method, str(data), tmp, args.preset, str(args.steps),
            ]  # fmt: skip
            out = subprocess.run(cmd, cwd=HERE, env=env, capture_output=True, text=True)
            if out.returncode != 0:
                print(f"{method}: failed\n{out.stderr[-2000:]}", file=sys.stderr)
                continue
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
            print(json.dumps(rows[-1]), flush=True)
    settings = {
        "preset": args.preset,
        "steps": args.steps,
        "collect_episodes": args.collect_episodes,
        "episodes": args.episodes,
        "env": ENV,
    }
    rows = kept_rows(args.out or RESULTS / "complexity.json", settings, rows) + rows
    text = table(rows)
    print(text)
    path = write_result("complexity", {"settings": settings, "rows": rows}, args.out)
    path.with_suffix(".md").write_text(
        f"# Complexity (paper Table 4 layout)\n\nSettings: {json.dumps(settings)}\n\n{text}\n"
    )


if __name__ == "__main__":
    main()

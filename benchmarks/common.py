"""Shared helpers of the benchmark scripts: latency percentiles, machine facts, JSON results.

Every benchmark measures two things in one run on the same machine, prints their ratio and
writes ``benchmarks/results/NAME.json`` with the figures and the machine they came from.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

RESULTS = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parent.parent

PAPER_TABLE4: dict[str, dict[str, float]] = {
    "bc": {"train_s_per_iteration": 0.83e-2, "inference_s_per_step": 0.15e-2, "memory_vs_bc": 1.0},
    "dt": {"train_s_per_iteration": 0.93e-2, "inference_s_per_step": 0.16e-2, "memory_vs_bc": 1.46},
    "tt": {"train_s_per_iteration": 32.7e-2, "inference_s_per_step": 25.6e-2, "memory_vs_bc": 23.3},
    "splt": {
        "train_s_per_iteration": 4.20e-2,
        "inference_s_per_step": 0.89e-2,
        "memory_vs_bc": 1.96,
    },
    "unrest": {
        "train_s_per_iteration": 1.47e-2,
        "inference_s_per_step": 0.24e-2,
        "memory_vs_bc": 1.48,
    },
}
"""The paper's Table 4 (App. "Complexity Comparisons"), in seconds (the paper prints 10^-2 s):
training time per iteration, inference time per env step, and GPU usage relative to BC (the
paper gives no absolute memory). The one copy of these figures that the benchmarks quote."""

PAPER_TABLE4_HARDWARE = {"training": "NVIDIA A10", "inference": "NVIDIA RTX 3090"}


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="tiny sizes, well under 30 s")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--out", type=Path, default=None, help="JSON path (default results/NAME.json)")
    return p


def set_threads(n: int) -> int:
    if n > 0:
        torch.set_num_threads(n)
    return torch.get_num_threads()


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _git_commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=REPO,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def machine_info() -> dict[str, Any]:
    """What the figures depend on: CPU, cores, load, library versions, threads."""
    try:
        load = list(os.getloadavg())
    except OSError:
        load = []
    return {
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "load_average": load,
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "numpy": np.__version__,
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "platform": platform.platform(),
        "git_commit": _git_commit(),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def write_result(name: str, result: dict[str, Any], out: Path | None = None) -> Path:
    path = out or RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"benchmark": name, "machine": machine_info(), **result}
    path.write_text(json.dumps(doc, indent=2, sort_keys=False, default=float) + "\n")
    print(f"wrote {path.relative_to(REPO) if path.is_relative_to(REPO) else path}")
    return path


def percentiles_ms(t: np.ndarray) -> dict[str, float]:
    return {
        "p50_ms": float(np.percentile(t, 50) * 1e3),
        "p90_ms": float(np.percentile(t, 90) * 1e3),
        "p99_ms": float(np.percentile(t, 99) * 1e3),
        "mean_ms": float(t.mean() * 1e3),
    }


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (MiB; Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def report(label: str, value: float, target: str, met: bool | None) -> None:
    flag = "" if met is None else ("  [target met]" if met else "  [target MISSED]")
    print(f"{label}: {value:.3g} (target {target}){flag}")


def synthetic_dataset(
    n_transitions: int, episode_length: int = 200, obs_dim: int = 37, seed: int = 0
) -> Any:
    """Episodes of driving-like states (``data.driving_states``), Box actions in [-1, 1]
    that depend on the state, and rewards, ``n_transitions`` steps in all."""
    from data import driving_states
    from unrest.data.episode import ActionSpec, Episode, EpisodeDataset

    rng = np.random.default_rng(seed)
    spec = ActionSpec(kind="box", dim=2, low=(-1.0, -1.0), high=(1.0, 1.0))
    n_eps = max(1, n_transitions // episode_length)
    lengths = [episode_length] * n_eps
    lengths[-1] += n_transitions - sum(lengths)
    mix = np.random.default_rng(seed + 1).normal(size=(obs_dim, 2)).astype(np.float32) * 0.3
    episodes = []
    for t in lengths:
        obs = driving_states(t + 1, obs_dim, rng)
        actions = np.tanh(obs[:-1] @ mix + rng.normal(scale=0.1, size=(t, 2))).astype(np.float32)
        rewards = (1.0 - np.abs(obs[1:, 0] - 0.5) * 0.2 + rng.normal(scale=0.3, size=t)).astype(
            np.float32
        )
        term = np.zeros(t, bool)
        term[-1] = True
        episodes.append(
            Episode(
                observations=obs,
                actions=actions,
                rewards=rewards,
                terminations=term,
                truncations=np.zeros(t, bool),
            )
        )
    return EpisodeDataset(tuple(episodes), obs_dim=obs_dim, action_spec=spec, name="synthetic")

"""The small stochastic tasks: every method, 3 seeds x 100 evaluation episodes, one table each.

For each task and seed: collect the expert's data (the dataset seed is the training seed),
fit each method with ``--preset tiny`` and the task's settings, evaluate it on 100 episodes
whose seeds (10_000 + 1000 * seed + i) no setting was ever chosen on, and write

* ``OUT/TASK/LABEL/seed_S.jsonl``: every evaluation episode;
* ``OUT/TASK/table.md`` and ``OUT/TASK/table.json``: mean and 95% stratified bootstrap CI
  (seeds x episodes, rliable) of the return, success and crash rate per label.

Resumable: finished fits and episodes are skipped. ``--label`` names a row (e.g. the
"before" row run from an older checkout with ``PYTHONPATH=OLD/src``); labels already in the
task directory stay in its table.

    python scripts/sanity.py --tasks gambling bandit toy --methods bc dt unrest --out results/sanity

Any method of ``unrest fit`` runs the same way, e.g. ``--methods esper``.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

TASKS: dict[str, dict[str, Any]] = {
    # ESPER's gambling at target R = 5 and DoC's bandit at R = 1 sample their actions, as
    # the published results do; the junction's actions are continuous (the mean is taken).
    "gambling": {"env": "unrest/Gambling-v0", "episodes": 600, "target": 5.0, "sample": True},
    "bandit": {"env": "unrest/BernoulliBandit-v0", "episodes": 1500, "target": 1.0,
               "sample": True},
    "toy": {"env": "unrest/ToyDriving-v0", "episodes": 400, "target": None, "sample": False},
    # A task no setting was chosen on: the junction with other traffic (more aggressive
    # drivers, later reveal, a harsher crash) and a different expert mix.
    "junction-heldout": {"env": "unrest/ToyDriving-v0", "episodes": 400, "target": None,
                         "sample": False, "env_kwargs": {
                             "p_aggressive": 0.35, "crash_penalty": 8.0, "accel_noise_std": 0.4,
                             "appear_ttc_range": [2.6, 3.4], "cross_speed_range": [9.0, 12.0]}},
    # Defined after the first held-out junction had been used to find that the paper's
    # step-flag predictor misses revealing states (docs/method.md §5): the second held-out
    # task, on which nothing was looked at before its final run.
    "junction-heldout-2": {"env": "unrest/ToyDriving-v0", "episodes": 400, "target": None,
                           "sample": False, "env_kwargs": {
                               "p_aggressive": 0.6, "reveal_ttc": 1.2, "arrival_jitter": 0.3,
                               "cross_speed_range": [7.0, 10.0], "time_cost": 0.03}},
}  # fmt: skip

PUBLISHED = {
    "gambling": "ESPER (Paster et al. 2022) at R = 5: DT -5.0, ESPER and value-based +1.0",
    "bandit": "DoC (Yang et al. 2022): DT 0.5, DoC near the optimum 0.9",
}
METRICS = ("return", "success", "crash")


def fit_run(task: str, method: str, seed: int, sets: list[str], run: Path, data: Path) -> None:
    from unrest.config import resolve_fit_config
    from unrest.data.io import load_dataset
    from unrest.pipeline.fit import fit

    config = resolve_fit_config("tiny", assignments=sets, method=method, seed=seed)
    fit(config, load_dataset(data), run, progress=False)


def dataset_path(out: Path, task: str, seed: int) -> Path:
    from unrest.data.io import save_dataset
    from unrest.pipeline.collect import expert_dataset

    spec = TASKS[task]
    path = out / task / "data" / f"seed_{seed}.npz"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        dataset = expert_dataset(
            spec["env"], spec["episodes"], seed=seed, progress=False,
            env_kwargs=spec.get("env_kwargs"),
        )  # fmt: skip
        save_dataset(dataset, path)
    return path


def evaluate_run(task: str, method: str, run: Path, seed: int, out: Path, episodes: int) -> None:
    from unrest.evaluation.evaluate import evaluate, run_policy

    spec = TASKS[task]
    overrides: dict[str, Any] = {"deterministic": not spec["sample"]}
    # The published target R conditions DT; UNREST's one-hot and ESPER take their own default
    # targets (ESPER's: its largest expected-return label at t = 0, the paper's test).
    if spec["target"] is not None and method == "dt":
        overrides["target_return"] = spec["target"]
    from unrest.methods import load_policy
    from unrest.runs import RunDirError

    try:
        if method == "unrest":  # the only method whose planner can refuse guided planning
            load_policy(run, **overrides)
    except RunDirError as e:  # nothing segmented uncertain: the planner cannot be guided
        if "without dummy tokens" not in str(e):
            raise
        overrides["guided"] = False
        (out.parent / "notes.md").write_text(f"seed {seed}: evaluated unguided: {e}\n")
    evaluate(
        spec["env"], run_policy(run, **overrides), episodes=episodes,
        seed=10_000 + 1000 * seed, out=out, n_envs=50, progress=False,
        env_kwargs=spec.get("env_kwargs"),
    )  # fmt: skip


def read_rows(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def write_table(out: Path, task: str) -> None:
    from unrest.evaluation.statistics import interval

    rows_by_label: dict[str, dict[str, Any]] = {}
    task_dir = out / task
    for label_dir in sorted(p for p in task_dir.iterdir() if p.is_dir() and p.name != "data"):
        files = sorted(label_dir.glob("seed_*.jsonl"))
        if not files:
            continue
        per_seed = [read_rows(f) for f in files]
        n = min(len(r) for r in per_seed)
        entry: dict[str, Any] = {"seeds": len(files), "episodes_per_seed": n}
        for metric in METRICS:
            scores = np.array(
                [[float(r.get(metric) or 0.0) for r in rows[:n]] for rows in per_seed]
            ).T  # [episodes, seeds]
            estimate = interval(scores)
            entry[metric] = {"mean": estimate.mean, "low": estimate.low, "high": estimate.high}
        rows_by_label[label_dir.name] = entry
    lines = [
        f"# {task}: {TASKS[task]['env']}",
        "",
        "Mean and 95% stratified bootstrap CI over seeds x episodes (rliable).",
        *([f"Published: {PUBLISHED[task]}.", ""] if task in PUBLISHED else [""]),
        "| method | seeds x episodes | return | success | crash |",
        "|---|---|---|---|---|",
    ]
    for label, e in rows_by_label.items():
        cells = [f"{e[m]['mean']:.2f} [{e[m]['low']:.2f}, {e[m]['high']:.2f}]" for m in METRICS]
        lines.append(
            f"| {label} | {e['seeds']} x {e['episodes_per_seed']} | " + " | ".join(cells) + " |"
        )
    (task_dir / "table.md").write_text("\n".join(lines) + "\n")
    (task_dir / "table.json").write_text(json.dumps(rows_by_label, indent=2) + "\n")
    print("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--methods", nargs="+", default=["bc", "dt", "unrest"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=100, help="evaluation episodes per seed")
    parser.add_argument(
        "--label", default=None, help="row name (one method only); default: the method in capitals"
    )
    parser.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        help="key=value fit setting for every run (repeatable)",
    )
    parser.add_argument("--out", type=Path, default=Path("results/sanity"))
    parser.add_argument(
        "--runs",
        type=Path,
        default=Path("runs/sanity"),
        help="where the fitted runs go (not committed)",
    )
    parser.add_argument("--table-only", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.label and len(args.methods) != 1:
        parser.error("--label names one method's row")
    for task in args.tasks:
        if not args.table_only:
            for seed in args.seeds:
                data = dataset_path(args.runs, task, seed)
                for method in args.methods:
                    label = args.label or method.upper()
                    run = args.runs / task / label / f"seed_{seed}"
                    fit_run(task, method, seed, args.sets, run, data)
                    out = args.out / task / label / f"seed_{seed}.jsonl"
                    out.parent.mkdir(parents=True, exist_ok=True)
                    evaluate_run(task, method, run, seed, out, args.episodes)
                    print(f"{task} {label} seed {seed}: done", flush=True)
        write_table(args.out, task)


if __name__ == "__main__":
    main()

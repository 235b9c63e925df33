"""Learning curves on the town: driving score on the training scenario
against optimiser steps, per method, preset and seed, and the cheapest budget at which BC
reaches 80% of the autopilot's driving score.

For each preset and training seed: the expert dataset (collected once, on the training towns
and weathers, as ``unrest benchmark`` collects it), then for each method and budget a fit
whose trained models take that many optimiser steps, evaluated on the benchmark's training
scenario (town ``irregular``, its two weathers) on the same routes, seeds and traffic for
every method and budget, and the autopilot on those episodes too. For UNREST the curve is its
policy's: the return ensembles, the truncated-return model and the predictor train for
``--unrest-base-steps`` in every run (fitted once per seed and copied), the policy for the
budget.

Evaluation episodes use seeds 5,000,000 + 1000 * seed + i, which neither the benchmark (seeds
10,000,000+) nor the town's calibration (1,000,000+) evaluates on, so a budget
chosen here is not chosen on an evaluation seed of the suite. Everything resumes: finished fits
and episodes are skipped when the command is re-run with the same arguments.

Writes ``OUT/curves.json`` (every run's mean driving score, and per method, preset and budget
the mean and 95% stratified bootstrap CI over seeds x episodes), ``OUT/curves.png`` and
prints the budget. Example (a few minutes):

    python scripts/learning_curves.py --presets tiny --methods bc --budgets 50 100 \\
        --collect-episodes 8 --eval-episodes 2 --seeds 0 --out /tmp/curves
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from unrest.config import resolve_fit_config
from unrest.config.collect import CollectConfig
from unrest.data.io import load_dataset, save_dataset
from unrest.evaluation.evaluate import ExpertPolicy, evaluate_files, finished_episodes, run_policy
from unrest.evaluation.jobs import PolicyRecipe
from unrest.evaluation.statistics import interval, score_matrix
from unrest.pipeline.benchmark import TOWN_ENV, evaluation_files, reuse_stages
from unrest.pipeline.collect import expert_dataset
from unrest.pipeline.fit import fit
from unrest.pipeline.suites import SCENARIOS, TOWN_SETTINGS, Suite
from unrest.threads import available_cores

EXPERT = "expert"
# The optimiser steps each method's curve moves; UNREST's other models stay at the base budget.
CURVE_MODELS = {"bc": ("policy",), "dt": ("policy",), "iql": ("iql",), "unrest": ("policy",)}
UNREST_BASE_MODELS = ("returns", "truncated")
EVAL_SEED = 5_000_000
COMPETENT = 0.8  # BC's target: this share of the autopilot's driving score


def curve_suite(args: argparse.Namespace, preset: str) -> Suite:
    """A one-scenario suite (the benchmark's training scenario) for ``evaluation_files``."""
    return Suite(
        name="curves",
        collect_episodes=args.collect_episodes,
        eval_episodes=args.eval_episodes,
        side_eval_episodes=args.eval_episodes,
        preset=preset,
        settings=(),
        env_kwargs=(),
        scenarios=SCENARIOS[:1],
        entries=(),
    )


def dataset(args: argparse.Namespace, workers: int) -> Any:
    dart = f"_dart{args.dart_noise:g}" if args.dart_noise else ""
    name = f"town_{args.collect_episodes}{dart}"
    path = args.runs / "data" / f"{name}.npz"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        data = expert_dataset(
            TOWN_ENV,
            args.collect_episodes,
            seed=0,
            workers=workers,
            progress=not args.quiet,
            env_kwargs={"town": "train", "weather": "train"},
            settings=CollectConfig.of(dart_noise=args.dart_noise),
        )
        save_dataset(data, path)
    return load_dataset(path)


def settings(args: argparse.Namespace, method: str, steps: int) -> list[str]:
    """The ``--set`` assignments of ``method``'s run at ``steps``."""
    sets = [*TOWN_SETTINGS, *(f"{m}.train.steps={steps}" for m in CURVE_MODELS[method])]
    if method == "unrest":
        sets += [f"{m}.train.steps={args.unrest_base_steps}" for m in UNREST_BASE_MODELS]
    return sets


def fitted(
    args: argparse.Namespace, data: Any, preset: str, method: str, seed: int, steps: int
) -> Path:
    """The run of ``method`` at ``steps`` (fitted unless finished); UNREST's runs copy the
    stages they share with the first budget's run."""
    config = resolve_fit_config(
        preset, assignments=settings(args, method, steps), method=method, seed=seed
    )
    run = args.runs / preset / method / f"seed_{seed}" / f"steps_{steps}"
    first = args.budgets[0]
    if method == "unrest" and steps != first:
        base = resolve_fit_config(
            preset, assignments=settings(args, method, first), method=method, seed=seed
        )
        reuse_stages(run.parent / f"steps_{first}", run, base, config)
    fit(config, data, run, progress=not args.quiet)
    return run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--methods", nargs="+", default=list(CURVE_MODELS), choices=list(CURVE_MODELS))
    p.add_argument("--presets", nargs="+", default=["tiny", "small"], help="fit presets")
    p.add_argument(
        "--budgets",
        nargs="+",
        type=int,
        default=[250, 500, 1000, 2000, 4000],
        help="optimiser steps of each curve's points, ascending",
    )
    p.add_argument(
        "--unrest-base-steps",
        type=int,
        default=1000,
        help="steps of UNREST's return ensembles and truncated model in every run",
    )
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1], help="training seeds")
    p.add_argument("--collect-episodes", type=int, default=200, help="expert episodes")
    p.add_argument(
        "--dart-noise",
        type=float,
        default=0.0,
        help="DART noise of the collection (unrest collect --dart-noise; results/dart)",
    )
    p.add_argument(
        "--eval-episodes",
        type=int,
        default=10,
        help="evaluation episodes per seed, split over the scenario's two weathers",
    )
    p.add_argument("--workers", type=int, default=0, help="processes (0: one per core)")
    p.add_argument("--out", type=Path, default=Path("results/curves"), help="results (committed)")
    p.add_argument("--runs", type=Path, default=Path("runs/curves"), help="fits (not committed)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args()
    if args.budgets != sorted(set(args.budgets)):
        p.error("--budgets: give distinct step counts in ascending order")
    workers = args.workers or available_cores()
    data = dataset(args, workers)
    # (preset, method, steps, seed, weather index) of every results file; the autopilot's
    # episodes serve every preset (preset "").
    files, labels = [], []

    def add(suite: Suite, label: tuple[str, str, int, int], recipe: PolicyRecipe) -> None:
        name = "/".join(map(str, label))
        eval_seed = EVAL_SEED + 1000 * label[3]
        # Both weathers from the same seed, as the committed curves were run (the benchmark
        # gives each weather its own seeds).
        made = evaluation_files(
            suite, name, recipe, eval_seed, args.out, {}, args.eval_episodes, lambda s, _: s
        )
        files.extend(made)
        labels.extend((*label, w) for w in range(len(made)))

    for seed in args.seeds:
        add(curve_suite(args, args.presets[0]), ("", EXPERT, 0, seed), ExpertPolicy())
        for preset in args.presets:
            for method in args.methods:
                for steps in args.budgets:
                    run = fitted(args, data, preset, method, seed, steps)
                    add(curve_suite(args, preset), (preset, method, steps, seed), run_policy(run))
    evaluate_files(files, workers=workers, n_envs=1, progress=not args.quiet)
    write_results(args, files, labels)


def write_results(args: argparse.Namespace, files: list[Any], labels: list[Any]) -> None:
    scores: dict[tuple[str, str, int], dict[int, dict[int, float]]] = {}
    for f, (preset, method, steps, seed, weather) in zip(files, labels, strict=True):
        per_seed = scores.setdefault((preset, method, steps), {}).setdefault(seed, {})
        for i, row in sorted(finished_episodes(f.out).items()):
            if i < f.episodes and not row.get("failed"):  # episode keys: weather, then index
                per_seed[weather * f.episodes + i] = float(row["driving_score"])
    points = []
    for (preset, method, steps), by_seed in sorted(scores.items()):
        estimate = interval(score_matrix(by_seed))
        points.append(
            {
                "preset": preset,
                "method": method,
                "steps": steps,
                "driving_score": estimate.mean,
                "low": estimate.low,
                "high": estimate.high,
                "n": estimate.n,
            }
        )
    expert = next(q["driving_score"] for q in points if q["method"] == EXPERT)
    budgets = {}
    for preset in args.presets:
        reached = [
            q["steps"]
            for q in points
            if q["preset"] == preset
            and q["method"] == "bc"
            and q["driving_score"] >= COMPETENT * expert
        ]
        budgets[preset] = {
            "expert_driving_score": expert,
            "bc_competent_steps": min(reached) if reached else None,
        }
        print(
            f"{preset}: autopilot DS {expert:.1f}; BC reaches {COMPETENT:.0%} of it at "
            f"{budgets[preset]['bc_competent_steps']} steps"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    settings = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}
    (args.out / "curves.json").write_text(
        json.dumps({"settings": settings, "points": points, "budgets": budgets}, indent=2) + "\n"
    )
    plot(args, points, expert)


def plot(args: argparse.Namespace, points: list[dict[str, Any]], expert: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        1,
        len(args.presets),
        figsize=(5 * len(args.presets), 3.6),
        squeeze=False,
        constrained_layout=True,
    )
    for ax, preset in zip(axes[0], args.presets, strict=True):
        mine = [q for q in points if q["preset"] == preset]
        ax.axhline(expert, color="k", lw=1, label="autopilot")
        ax.axhline(COMPETENT * expert, color="k", lw=1, ls="--", label=f"{COMPETENT:.0%} of it")
        for method in args.methods:
            line = sorted((q for q in mine if q["method"] == method), key=lambda q: q["steps"])
            x = [q["steps"] for q in line]
            y = [q["driving_score"] for q in line]
            err = [
                [q["driving_score"] - q["low"] for q in line],
                [q["high"] - q["driving_score"] for q in line],
            ]
            ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=method)
        ax.set_xscale("log")
        ax.set_xticks(args.budgets, [f"{b:,}" for b in args.budgets])
        ax.minorticks_off()
        ax.set(
            xlabel="optimiser steps",
            ylabel="driving score (training scenario)",
            title=f"preset {preset}",
            ylim=(0, 105),
        )
        ax.legend(fontsize=8)
    fig.savefig(args.out / "curves.png", dpi=120)


if __name__ == "__main__":
    main()

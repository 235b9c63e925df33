"""``unrest demo`` (the main job on a built-in default), ``unrest benchmark`` (the suites) and
``unrest report`` (every figure a directory allows)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from unrest.cli.app import app, guard
from unrest.cli.options import (
    EnvKwargsOpt,
    QuietOpt,
    RayOpt,
    RetryFailedOpt,
    env_kwargs_of,
    seeds_of,
)
from unrest.config import ConfigError, TrainConfig, option_range


@app.command()
@guard
def demo(
    out: Annotated[Path, typer.Option("--out", help="directory for data, runs and results")] = Path(
        "runs/demo"
    ),
    task: Annotated[
        str,
        typer.Option(
            "--task", help="town (SUMO, one small town, short routes) or toy (the toy junction)"
        ),
    ] = "town",
    episodes: Annotated[
        int, typer.Option("--episodes", min=10, help="expert episodes collected")
    ] = 40,
    eval_episodes: Annotated[
        int, typer.Option("--eval-episodes", min=1, help="evaluation episodes per seed")
    ] = 6,
    seeds: Annotated[
        str, typer.Option("--seeds", help="comma-separated evaluation seeds")
    ] = "2022,2023,2024",
    workers: Annotated[
        int,
        typer.Option(
            "--workers", min=0, help="collection and evaluation worker processes (0: one per core)"
        ),
    ] = 0,
    quiet: QuietOpt = False,
) -> None:
    """The main job: collect expert driving data, fit UNREST, DT and BC, evaluate each over
    several seeds, print a table and save a plot of u_t along one episode."""
    from unrest.pipeline.demo import run_demo

    seed_list = seeds_of(seeds)
    table = run_demo(
        out,
        task=task,
        episodes=episodes,
        eval_episodes=eval_episodes,
        seeds=seed_list,
        workers=workers,
        progress=not quiet,
    )
    typer.echo(table)


@app.command()
@guard
def benchmark(
    suite: Annotated[
        str,
        typer.Option(
            "--suite",
            help="smoke (small data, few routes, < 15 min on 2 cores), paper (the paper's "
            "sizes) or paper-cpu (the paper's tables at the tiny preset and 2,000 steps per model, "
            "the learning curves' budget: results/curves); named, never assumed, since each "
            "trains for minutes to days",
        ),
    ],
    seeds: Annotated[
        str, typer.Option("--seeds", help="comma-separated training and evaluation seeds")
    ] = "2022,2023,2024",
    out: Annotated[
        Path, typer.Option("--out", help="results directory (resumed if it exists)")
    ] = Path("results/smoke"),
    workers: Annotated[
        int, typer.Option("--workers", min=0, help="evaluation worker processes (0: one per core)")
    ] = 0,
    ray_address: RayOpt = None,
    preset: Annotated[
        str | None,
        typer.Option(
            "--preset",
            help="model sizes: tiny or paper, replacing the suite's (smoke: tiny, paper: paper)",
        ),
    ] = None,
    steps: Annotated[
        int | None,
        typer.Option(
            "--steps",
            min=1,
            max=option_range(TrainConfig, "steps")["max"],
            help="optimiser steps of every trained model, replacing the "
            "suite's (the paper suite derives them from the paper's epoch rule, capped)",
        ),
    ] = None,
    collect_episodes: Annotated[
        int | None,
        typer.Option(
            "--collect-episodes",
            min=1,
            help="expert episodes in the training dataset (smoke: 24, paper: 400, paper-cpu: 200)",
        ),
    ] = None,
    eval_episodes: Annotated[
        int | None,
        typer.Option(
            "--eval-episodes",
            min=1,
            help="evaluation episodes per scenario and seed for Table 1's methods and the "
            "expert, split over its weathers (smoke: 2, paper: 30)",
        ),
    ] = None,
    side_eval_episodes: Annotated[
        int | None,
        typer.Option(
            "--side-eval-episodes",
            min=1,
            help="evaluation episodes per scenario and seed for the ablations, variants and "
            "sensitivity points: the first episodes of Table 1's (smoke: 2, paper: 10)",
        ),
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="KEY=VALUE fit-config override for every entry (see `unrest fit "
            "--help` for the keys), applied after the suite's settings; repeatable",
        ),
    ] = None,
    entries: Annotated[
        str | None,
        typer.Option(
            "--entries",
            help="comma-separated names of the entries to run, e.g. 'BC,DT' (default: every "
            "entry of the suite); the autopilot always runs. An entry whose base is left out "
            "is fitted on its own",
        ),
    ] = None,
    retry_failed: RetryFailedOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Train every method, ablation and variant on the town dataset, evaluate each on the
    training town and on the new town over seeds, and write the paper's tables. --preset,
    --steps, --collect-episodes, --eval-episodes, --side-eval-episodes and --set scale a suite
    to the machine; the results directory records them in suite.json and refuses to be
    resumed with others."""
    from unrest.pipeline.benchmark import Scale, run_benchmark

    seed_list = seeds_of(seeds)
    names = tuple(n.strip() for n in (entries or "").split(",") if n.strip())
    scale = Scale(
        preset, steps, collect_episodes, eval_episodes, tuple(set_ or ()), side_eval_episodes, names
    )
    tables = run_benchmark(
        suite,
        seed_list,
        out,
        workers=workers,
        progress=not quiet,
        ray_address=ray_address,
        scale=scale,
        retry_failed=retry_failed,
    )
    for name, text in tables.items():
        typer.echo(f"## {name}\n\n{text}")


@app.command()
@guard
def report(
    directory: Annotated[
        Path, typer.Argument(help="a run directory, or a results directory of `unrest benchmark`")
    ],
    rollouts: Annotated[
        bool, typer.Option(help="roll the planner out to draw u_t with rendered frames (slower)")
    ] = True,
    env_kwargs: EnvKwargsOpt = "{}",
    seeds: Annotated[
        str, typer.Option("--seeds", help="episode seeds of the rollout figures")
    ] = "0",
    device: Annotated[str, typer.Option("--device", help="torch device")] = "cpu",
    env: Annotated[
        str | None,
        typer.Option(
            "--env", help="env id of the rollouts (default: the env the dataset is named after)"
        ),
    ] = None,
    runs: Annotated[
        str | None,
        typer.Option(
            "--runs",
            help="only the runs whose path under DIRECTORY/runs matches this pattern "
            "(fnmatch, e.g. 'unrest/*'); its index goes to figures/README.runs.md",
        ),
    ] = None,
    data: Annotated[
        Path | None,
        typer.Option(
            "--data",
            help="the run's dataset, for the calibration figure (default: the path the run "
            "records, else a matching file near it)",
        ),
    ] = None,
) -> None:
    """Draw every figure the directory's contents allow (paper Figs. 5, 7-10) into
    DIRECTORY/figures, with a README listing them and any that were skipped."""
    from unrest.data.io import load_dataset
    from unrest.evaluation.report import build_report

    if not directory.is_dir():
        raise ConfigError(f"{directory} is not a directory")
    if not (directory / "run.json").is_file() and not (directory / "runs").is_dir():
        # A typo'd path would otherwise get an empty report and exit 0.
        raise ConfigError(
            f"{directory} is neither a fitted run (no run.json) nor a results directory of "
            "`unrest benchmark` (no runs/ under it)"
        )
    paths = build_report(
        directory,
        dataset=load_dataset(data) if data is not None else None,
        env_kwargs=env_kwargs_of(env_kwargs, env) or None,
        episode_seeds=tuple(seeds_of(seeds)),
        rollouts=rollouts,
        device=device,
        env_id=env,
        runs=runs,
    )
    for path in paths:
        typer.echo(str(path))

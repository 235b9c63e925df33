"""``unrest evaluate`` (a run or an expert on an env) and ``unrest diagnose`` (does the policy
read its conditions, and do they lie where training put them)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any

import typer

from unrest.cli.app import app, guard
from unrest.cli.options import (
    ActionHighOpt,
    ActionLowOpt,
    DataOpt,
    EnvKwargsOpt,
    KeysOpt,
    QuietOpt,
    RayOpt,
    RetryFailedOpt,
    env_kwargs_of,
    load_data,
    rules_option,
)
from unrest.config import (
    ConfigError,
    EvaluateOptions,
    field_default,
    option_range,
    parse_assignment,
)
from unrest.config.rules import EVALUATION_RULES


@app.command()
@guard
def evaluate(
    env: Annotated[str, typer.Option("--env", help="registered env id")],
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            help="JSONL file, one line per episode; a summary goes beside it (.summary.json)",
        ),
    ],
    run: Annotated[Path | None, typer.Option("--run", help="fitted run directory")] = None,
    policy: Annotated[
        str,
        typer.Option(
            "--policy", help="'run' (the --run directory) or 'expert' (the env's own expert)"
        ),
    ] = "run",
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="episodes")] = 20,
    seed: Annotated[int, typer.Option("--seed", min=0, help="episode i uses seed + i")] = 0,
    n_envs: Annotated[
        int,
        typer.Option(
            "--n-envs",
            min=1,
            help="envs stepped in lockstep, their observations stacked into one policy call "
            "per step (per worker with --workers); an env that holds one simulation per "
            "process (the town: one SUMO each) runs each in an env process of its own "
            "(1.1x to 2.5x the episodes per CPU-minute of --n-envs 1 for a tiny UNREST on 2 "
            "cores); "
            "the rows are those of --n-envs 1, to the bit",
        ),
    ] = 8,
    workers: Annotated[
        int,
        typer.Option(
            "--workers",
            min=0,
            help="worker processes, each stepping --n-envs envs with its own batched policy "
            "(0: all in this process); a worker that crashes or hangs is restarted and its "
            "episodes retried once, then recorded as failed",
        ),
    ] = 0,
    episode_timeout: Annotated[
        float,
        typer.Option("--episode-timeout", **option_range(EvaluateOptions, "episode_timeout")),
    ] = field_default(EvaluateOptions, "episode_timeout"),
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="planner override KEY=VALUE, e.g. guided=false, eta=0.9"),
    ] = None,
    device: Annotated[str, typer.Option("--device", help="torch device")] = "cpu",
    env_kwargs: EnvKwargsOpt = "{}",
    rules: Annotated[str, rules_option("the town's episodes are scored")] = EVALUATION_RULES,
    ray_address: RayOpt = None,
    retry_failed: RetryFailedOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Evaluate a fitted run (or the env's expert) and write per-episode results."""
    from unrest.config import deep_update
    from unrest.evaluation.evaluate import ExpertPolicy, run_policy
    from unrest.evaluation.evaluate import evaluate as run_evaluation
    from unrest.evaluation.jobs import PolicyRecipe

    if not math.isfinite(episode_timeout):  # inf would wait on a hung worker for ever
        raise ConfigError(f"--episode-timeout {episode_timeout}: expected a finite number")
    kwargs = env_kwargs_of(env_kwargs, env)  # before a run is loaded or a results file opened
    if policy == "expert":
        # The expert is the env's own: a --run or a planner --set would be ignored unseen.
        if run is not None or set_:
            flag = "--run" if run is not None else "--set"
            raise ConfigError(f"{flag} applies to --policy run, not to --policy expert")
        recipe: PolicyRecipe = ExpertPolicy()
    elif policy == "run":
        if run is None:
            raise ConfigError("--run RUN_DIR is needed unless --policy expert")
        overrides: dict[str, Any] = {}
        for text in set_ or []:
            overrides = deep_update(overrides, parse_assignment(text))
        recipe = run_policy(run, device=device, **overrides)
    else:
        raise ConfigError(f"--policy {policy!r}: expected 'run' or 'expert'")
    summary = run_evaluation(
        env,
        recipe,
        episodes=episodes,
        seed=seed,
        out=out,
        n_envs=n_envs,
        workers=workers,
        episode_timeout=episode_timeout,
        env_kwargs=kwargs,
        rules=rules,
        progress=not quiet,
        ray_address=ray_address,
        retry_failed=retry_failed,
    )
    typer.echo(json.dumps(summary, indent=2))


def _headline(value: Any) -> Any:
    """The diagnostics without their per-step and per-timestep lists, for the terminal."""
    if isinstance(value, dict):
        return {
            k: _headline(v)
            for k, v in value.items()
            if not (isinstance(v, list) or k.endswith("by_timestep") or k == "spans_asked")
        }
    return value


@app.command()
@guard
def diagnose(
    run: Annotated[Path, typer.Argument(help="a fitted run directory (unrest, dt or bc)")],
    data: DataOpt,
    env: Annotated[
        str | None,
        typer.Option(
            "--env", help="env id for planner rollouts (the one-hot's fed bins, dummy share)"
        ),
    ] = None,
    env_kwargs: EnvKwargsOpt = "{}",
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="rollout episodes")] = 10,
    seed: Annotated[
        int, typer.Option("--seed", min=0, help="seed of the rollouts and windows")
    ] = 0,
    windows: Annotated[
        int, typer.Option("--windows", min=1, help="windows of DATA for the condition sensitivity")
    ] = 2000,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="JSON to write (default RUN/diagnose.json; a PNG goes beside)"),
    ] = None,
    keys: KeysOpt = None,
    action_low: ActionLowOpt = None,
    action_high: ActionHighOpt = None,
) -> None:
    """Check that the policy reads its conditions and that they lie where training put them:
    condition sensitivity on DATA's windows (pass data the run was not trained on for a
    held-out reading), u at t = 0 against eps, uncertain shares by timestep, the predictor's
    flags (on the run's own data each state's episode left out of its neighbours) and, with
    --env, the global-return bins the planner feeds against those it realises. `unrest
    report RUN` draws the figure again."""
    from unrest.evaluation.diagnose import diagnose as run_diagnose
    from unrest.evaluation.figures.diagnostics import plot_diagnostics
    from unrest.files import atomic_write_json, finite_or_none

    if not (run / "run.json").is_file():
        raise ConfigError(f"{run} is not a fitted run directory (no run.json)")
    result = run_diagnose(
        run,
        load_data(data, keys, action_low, action_high),
        env_id=env,
        env_kwargs=env_kwargs_of(env_kwargs, env) or None,
        episodes=episodes,
        seed=seed,
        windows=windows,
    )
    path = out or run / "diagnose.json"
    atomic_write_json(path, finite_or_none(result))  # a share over no steps is missing
    png = plot_diagnostics(result, path.with_suffix(".png"))
    typer.echo(json.dumps(_headline(result), indent=1, default=str))
    typer.echo(f"wrote {path} and {png}")

"""``unrest collect`` (an env's expert -> a dataset) and ``unrest info`` (describe a dataset)."""

from __future__ import annotations

import functools
import json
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
    env_kwargs_of,
    load_data,
    rules_option,
)
from unrest.config import ConfigError, field_default, option_range
from unrest.config.collect import CollectConfig
from unrest.config.confound import ConfoundConfig
from unrest.config.rules import COLLECTION_RULES


@app.command()
# The dataset is written whole at the end, so an interrupted collect has nothing to resume.
@functools.partial(guard, interrupted="interrupted; nothing was written (collect starts over)")
def collect(
    env: Annotated[
        str,
        typer.Option("--env", help="registered env id with an expert, e.g. unrest/ToyDriving-v0"),
    ],
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="episodes to collect")],
    out: Annotated[
        Path, typer.Option("--out", help="output: a .npz file, or a directory for a Minari dataset")
    ],
    seed: Annotated[int, typer.Option("--seed", min=0, help="episode i uses seed + i")] = 0,
    workers: Annotated[int, typer.Option("--workers", min=1, help="worker processes")] = 1,
    env_kwargs: EnvKwargsOpt = "{}",
    rules: Annotated[str, rules_option("the town's episodes are recorded")] = COLLECTION_RULES,
    dart_noise: Annotated[
        float, typer.Option("--dart-noise", **option_range(CollectConfig, "dart_noise"))
    ] = field_default(CollectConfig, "dart_noise"),
    quiet: QuietOpt = False,
) -> None:
    """Roll an env's expert out and write the episodes as a dataset (by default each town
    episode ends at its first infraction, the paper's training task; --rules leaderboard
    drives the routes on). The recorded action is the expert's command for the state it was
    in; with --dart-noise the env executes it perturbed (DART) and the dataset also records
    the executed action (infos/executed_action) and the setting."""
    from unrest.pipeline.collect import collect_dataset

    kwargs = env_kwargs_of(env_kwargs, env)
    path = collect_dataset(
        env,
        episodes,
        out,
        seed=seed,
        workers=workers,
        progress=not quiet,
        env_kwargs=kwargs,
        rules=rules,
        settings=CollectConfig.of(dart_noise=dart_noise),
    )
    typer.echo(f"wrote {path}")


def _check_option(name: str) -> Any:
    """The --confound flag setting ``ConfoundConfig``'s field ``name``: its range and help."""
    keywords = option_range(ConfoundConfig, name)
    return typer.Option(
        f"--{name.replace('_', '-')}", **{**keywords, "help": f"--confound: {keywords['help']}"}
    )


@app.command()
@guard
def info(
    data: DataOpt,
    keys: KeysOpt = None,
    action_low: ActionLowOpt = None,
    action_high: ActionHighOpt = None,
    confound: Annotated[
        bool,
        typer.Option(
            "--confound",
            help="run the data check before any training: how much of the action's residual "
            "given the state the return's residual explains, per decision context, and which "
            "recorded hidden draws move the return (prints a table; see --json, --out)",
        ),
    ] = False,
    horizon: Annotated[int, _check_option("horizon")] = field_default(ConfoundConfig, "horizon"),
    folds: Annotated[int, _check_option("folds")] = field_default(ConfoundConfig, "folds"),
    neighbours: Annotated[int, _check_option("neighbours")] = field_default(
        ConfoundConfig, "neighbours"
    ),
    top_share: Annotated[float, _check_option("top_share")] = field_default(
        ConfoundConfig, "top_share"
    ),
    max_steps: Annotated[int, _check_option("max_steps")] = field_default(
        ConfoundConfig, "max_steps"
    ),
    seed: Annotated[int, _check_option("seed")] = field_default(ConfoundConfig, "seed"),
    as_json: Annotated[
        bool, typer.Option("--json", help="--confound: print the check's JSON, not the table")
    ] = False,
    out: Annotated[
        Path | None, typer.Option("--out", help="--confound: also write the check's JSON here")
    ] = None,
) -> None:
    """Describe a dataset: sizes, action space, episode lengths and returns. With --confound,
    the data check of whether return conditioning has anything to act on (or be misled by)."""
    from unrest.data.io import describe_dataset

    if not confound and (as_json or out is not None):
        raise ConfigError("--json and --out go with --confound")
    dataset = load_data(data, keys, action_low, action_high)
    if not confound:
        typer.echo(json.dumps(describe_dataset(dataset), indent=2, default=str))
        return
    from unrest.evaluation.confound import confound_check, confound_table
    from unrest.files import atomic_write_json, finite_or_none

    settings = ConfoundConfig.of(
        horizon=horizon,
        folds=folds,
        neighbours=neighbours,
        top_share=top_share,
        max_steps=max_steps,
        seed=seed,
    )
    report = finite_or_none(confound_check(dataset, settings))
    if out is not None:
        atomic_write_json(out, report)
    typer.echo(json.dumps(report, indent=1) if as_json else confound_table(report))

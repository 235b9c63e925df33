"""``unrest collect`` (an env's expert -> a dataset), ``unrest make-dataset`` (D4RL's recipe of
a locomotion dataset) and ``unrest info`` (describe a dataset)."""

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
from unrest.config.locomotion_data import KINDS, LocomotionDataConfig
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


def _field_option(config: type, name: str, help_prefix: str = "") -> Any:
    """The flag ``--name`` setting ``config``'s field ``name``: its range and help."""
    keywords = option_range(config, name)
    return typer.Option(
        f"--{name.replace('_', '-')}", **{**keywords, "help": help_prefix + keywords["help"]}
    )


@app.command("make-dataset")
# SAC's policies are kept (with --policies) as soon as each is trained; the dataset is written
# whole at the end.
@functools.partial(
    guard,
    interrupted="interrupted; no dataset was written (policies already kept under --policies "
    "are reused by the next run)",
)
def make_dataset(
    env: Annotated[
        str,
        typer.Option(
            "--env",
            help="a locomotion env: unrest/{HalfCheetah,Hopper,Walker2d}-v5 or their "
            "...Stochastic-v5 variant (DoC's action noise)",
        ),
    ],
    kind: Annotated[
        str,
        typer.Option(
            "--kind",
            help=f"the dataset, one of {', '.join(KINDS)}: medium rolls out SAC stopped at "
            "--target-score, medium-replay is that training's replay buffer, medium-expert "
            "the medium rollouts plus an expert's (D4RL's recipe)",
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            help="the new Minari dataset directory (refused if it exists), summary.json "
            "inside; under the Minari root its id is its relative path, e.g. "
            "unrest/hopper-medium-v0",
        ),
    ],
    seed: Annotated[
        int,
        typer.Option(
            "--seed",
            min=0,
            help="the medium training's seed; the expert's training, the evaluations and the "
            "rollouts use seeds derived from it",
        ),
    ] = 0,
    sac_steps: Annotated[int, _field_option(LocomotionDataConfig, "sac_steps")] = field_default(
        LocomotionDataConfig, "sac_steps"
    ),
    target_score: Annotated[
        float, _field_option(LocomotionDataConfig, "target_score")
    ] = field_default(LocomotionDataConfig, "target_score"),
    eval_every: Annotated[int, _field_option(LocomotionDataConfig, "eval_every")] = field_default(
        LocomotionDataConfig, "eval_every"
    ),
    eval_episodes: Annotated[
        int, _field_option(LocomotionDataConfig, "eval_episodes")
    ] = field_default(LocomotionDataConfig, "eval_episodes"),
    expert_steps: Annotated[
        int, _field_option(LocomotionDataConfig, "expert_steps")
    ] = field_default(LocomotionDataConfig, "expert_steps"),
    transitions: Annotated[int, _field_option(LocomotionDataConfig, "transitions")] = field_default(
        LocomotionDataConfig, "transitions"
    ),
    learning_starts: Annotated[
        int, _field_option(LocomotionDataConfig, "learning_starts")
    ] = field_default(LocomotionDataConfig, "learning_starts"),
    policies: Annotated[
        Path | None,
        typer.Option(
            "--policies",
            help="directory keeping the trained SAC policies (safetensors) and the replay "
            "buffer: a later run with the same env, seed and settings reuses them instead of "
            "training again (default: not kept)",
        ),
    ] = None,
    quiet: QuietOpt = False,
) -> None:
    """Make one of D4RL's SAC datasets of a locomotion env (Fu et al. 2020,
    arXiv:2004.07219): train SAC (stable-baselines3, the sac extra), roll its policies out,
    and write a Minari dataset with the env's spec and a summary.json (sizes, returns,
    normalized scores with D4RL's reference returns, the policies' scores, the settings, and
    where they fall short of D4RL's sizes)."""
    from unrest.pipeline.locomotion_data import make_dataset as make

    settings = LocomotionDataConfig.of(
        sac_steps=sac_steps,
        target_score=target_score,
        eval_every=eval_every,
        eval_episodes=eval_episodes,
        expert_steps=expert_steps,
        transitions=transitions,
        learning_starts=learning_starts,
    )
    path = make(env, kind, out, seed=seed, settings=settings, policies=policies, progress=not quiet)
    typer.echo(f"wrote {path}")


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
    horizon: Annotated[
        int, _field_option(ConfoundConfig, "horizon", "--confound: ")
    ] = field_default(ConfoundConfig, "horizon"),
    folds: Annotated[int, _field_option(ConfoundConfig, "folds", "--confound: ")] = field_default(
        ConfoundConfig, "folds"
    ),
    neighbours: Annotated[
        int, _field_option(ConfoundConfig, "neighbours", "--confound: ")
    ] = field_default(ConfoundConfig, "neighbours"),
    top_share: Annotated[
        float, _field_option(ConfoundConfig, "top_share", "--confound: ")
    ] = field_default(ConfoundConfig, "top_share"),
    max_steps: Annotated[
        int, _field_option(ConfoundConfig, "max_steps", "--confound: ")
    ] = field_default(ConfoundConfig, "max_steps"),
    seed: Annotated[int, _field_option(ConfoundConfig, "seed", "--confound: ")] = field_default(
        ConfoundConfig, "seed"
    ),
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

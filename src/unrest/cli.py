"""The ``unrest`` command line: collect -> fit (or one stage) -> evaluate, plus info, diagnose,
demo, benchmark and report.

Every failure a user can cause (a malformed dataset, a bad flag or config value, a run
directory from another configuration, an unsafe file) is printed as one ``error:`` line and
exits with status 2, without a traceback.
"""

from __future__ import annotations

import errno
import functools
import json
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from unrest.config import (
    TRAINED_MODELS,
    ConfigError,
    FitConfig,
    field_help,
    parse_assignment,
    resolve_fit_config,
)

if TYPE_CHECKING:
    pass

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="UNREST: uncertainty-aware decision transformers for offline RL in stochastic "
    "environments. The loop: collect -> fit -> evaluate.",
)

_KEYS_HELP = "\n\n".join(f"{key}: {text}" for key, text in field_help(FitConfig).items())
CONFIG_EPILOG = "Configuration keys for --set KEY=VALUE and --config FILE:\n\n" + _KEYS_HELP


# A full disk, a read-only filesystem or a directory without write permission: the user's
# to fix, not a bug, so one line naming the path rather than a traceback.
_DISK_ERRNOS = frozenset({errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EDQUOT})


def _user_errors() -> tuple[type[BaseException], ...]:
    from unrest.data.episode import DataError
    from unrest.engine.checkpoint import CheckpointError
    from unrest.evaluation.results import ResultsError
    from unrest.files import LockedError, UnsafePathError
    from unrest.runs import RunDirError

    return (
        ConfigError,
        DataError,
        CheckpointError,
        RunDirError,
        UnsafePathError,
        LockedError,
        ResultsError,
        FileNotFoundError,
        KeyError,
    )


def _guard(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Turn user errors into one clear line and exit status 2, and Ctrl-C into one line and
    the shell's status for SIGINT, 130: every command resumes where it was interrupted."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except KeyboardInterrupt:
            typer.echo("interrupted; re-run the same command to resume", err=True)
            raise typer.Exit(code=130) from None
        except _user_errors() as e:
            message = e.args[0] if isinstance(e, KeyError) and e.args else e
            typer.echo(f"error: {message}", err=True)
            raise typer.Exit(code=2) from None
        except OSError as e:
            if e.errno not in _DISK_ERRNOS:
                raise
            typer.echo(f"error: {e.filename or 'a file'}: {e.strerror}", err=True)
            raise typer.Exit(code=2) from None

    return wrapper


THREADS_HELP = (
    "torch threads of this command. 0: the policy, per model: 1 for small models (the tiny "
    "preset: parameters x batch < 5e7) or on one core, else the cores this process gets "
    "(affinity, cgroup quota) that other processes leave idle by the 1-minute load average, "
    "at most 8; UNREST_THREADS, then OMP_NUM_THREADS, override the policy. -1: torch's "
    "default (one per CPU)."
)


@app.callback()
@_guard
def _threads(
    threads: Annotated[int, typer.Option("--threads", min=-1, help=THREADS_HELP)] = 0,
) -> None:
    """Set the thread policy before any command's work (a trainer refines it per model)."""
    from unrest.threads import apply_thread_policy

    try:
        apply_thread_policy(requested=threads)
    except ValueError as e:  # a bad UNREST_THREADS
        raise ConfigError(str(e)) from None


DataOpt = Annotated[
    Path,
    typer.Option(
        "--data",
        help="dataset: a .npz / .hdf5 (D4RL keys) file or a local Minari dataset directory or id",
    ),
]
KeysOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--keys",
        help="FILE_KEY=KEY: read a D4RL file's key under a D4RL name, e.g. dones=terminals "
        "(comma-separated pairs; repeatable)",
    ),
]
ActionLowOpt = Annotated[
    str | None,
    typer.Option(
        "--action-low",
        help="the Box action space's low bounds, comma-separated, one per action dimension "
        "(with --action-high; default: the file's action space, else the data's range)",
    ),
]
ActionHighOpt = Annotated[
    str | None, typer.Option("--action-high", help="the high bounds, as --action-low")
]


def _load_data(data: Path, keys: list[str] | None, low: str | None, high: str | None) -> Any:
    """The dataset of --data, with the --keys mapping and the --action-low/high bounds."""
    from unrest.data.episode import ActionSpec
    from unrest.data.io import load_dataset

    mapping = {}
    for pair in (p for text in keys or [] for p in text.split(",") if p.strip()):
        file_key, sep, key = (part.strip() for part in pair.partition("="))
        if not (sep and file_key and key):
            raise ConfigError(f"--keys {pair!r}: expected FILE_KEY=KEY, e.g. dones=terminals")
        mapping[file_key] = key
    spec = None
    if (low is None) != (high is None):
        raise ConfigError("--action-low and --action-high go together")
    if low is not None and high is not None:
        bounds = []
        for flag, text in (("--action-low", low), ("--action-high", high)):
            try:
                bounds.append(tuple(float(v) for v in text.split(",")))
            except ValueError:
                raise ConfigError(f"{flag} {text!r}: expected comma-separated numbers") from None
        if len(bounds[0]) != len(bounds[1]):
            raise ConfigError("--action-low and --action-high need as many numbers each")
        spec = ActionSpec(kind="box", dim=len(bounds[0]), low=bounds[0], high=bounds[1])
    return load_dataset(data, action_spec=spec, keys=mapping)


OutOpt = Annotated[
    Path,
    typer.Option(
        "--out", help="run directory (created; re-running resumes it and skips finished stages)"
    ),
]
MethodOpt = Annotated[
    str,
    typer.Option(
        "--method",
        help="unrest, dt (global return-to-go), bc (no return token), or the offline-RL "
        "baselines marwil, iql, cql, and esper (DT on ESPER's expected-return labels)",
    ),
]
PresetOpt = Annotated[
    str, typer.Option("--preset", help="tiny (CPU smoke sizes) or paper (the paper's Tables 5-7)")
]
ConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--config", help="JSON file of nested config overrides (applied after the preset)"
    ),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="KEY=VALUE override with a dotted key, value as JSON; repeatable"),
]
SeedOpt = Annotated[int | None, typer.Option("--seed", help="seed of every random choice")]
DeviceOpt = Annotated[str | None, typer.Option("--device", help="auto, cpu, cuda, cuda:1 ...")]
QuietOpt = Annotated[bool, typer.Option("--quiet", help="no progress bars")]
RayOpt = Annotated[
    str | None,
    typer.Option(
        "--ray-address",
        help="run the episodes as tasks on this Ray cluster ('local' starts a "
        "local instance; needs the ray extra) instead of local worker processes",
    ),
]
RetryFailedOpt = Annotated[
    bool,
    typer.Option(
        "--retry-failed",
        help="run the episodes recorded as failed again (after a fix); their new results "
        "supersede the failed rows",
    ),
]
EnvKwargsOpt = Annotated[
    str,
    typer.Option(
        "--env-kwargs",
        help="JSON object of gym.make keyword arguments, e.g. "
        '\'{"town": "train", "weather": "train"}\' for unrest/Town-v0',
    ),
]


def _env_kwargs(text: str) -> dict[str, Any]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"--env-kwargs is not valid JSON: {e}") from e
    if not isinstance(value, dict):
        raise ConfigError("--env-kwargs must be a JSON object")
    return value


StepsOpt = Annotated[
    int | None,
    typer.Option(
        "--steps",
        min=1,
        help="optimiser steps of every model, overriding the paper's epoch rule "
        "n_epochs = int(1e6 / len(dataset) * n_ref)",
    ),
]


def _resolve(
    method: str,
    preset: str,
    config: Path | None,
    assignments: list[str] | None,
    seed: int | None,
    device: str | None,
    steps: int | None,
) -> FitConfig:
    # A flag's value lands after every --set: a --set of the same key to another value would
    # be dropped without a word, so it is refused, naming the flag.
    flags: dict[tuple[str, ...], tuple[str, Any]] = {
        ("method",): ("--method", method),
        ("seed",): ("--seed", seed),
        ("device",): ("--device", device),
        **{(m, "train", "steps"): ("--steps", steps) for m in TRAINED_MODELS},
    }
    for text in assignments or []:
        parsed = parse_assignment(text)
        for path, (flag, value) in flags.items():
            node: Any = parsed
            for part in path:
                node = node.get(part) if isinstance(node, dict) else None
            if value is not None and node is not None and node != value:
                raise ConfigError(f"--set {text}: {'.'.join(path)} is set by {flag}; use {flag}")
    per_model = [f"{m}.train.steps={steps}" for m in TRAINED_MODELS]
    return resolve_fit_config(
        preset,
        config,
        [*(assignments or []), *(per_model if steps else [])],
        method=method,
        seed=seed,
        device=device,
    )


def _fit_stages(
    stages: tuple[str, ...] | None,
    data: Path,
    out: Path,
    method: str,
    preset: str,
    config: Path | None,
    assignments: list[str] | None,
    seed: int | None,
    device: str | None,
    steps: int | None,
    quiet: bool,
    data_options: tuple[list[str] | None, str | None, str | None],
) -> None:
    from unrest.pipeline.fit import open_run, run_stage
    from unrest.runs import STAGES

    cfg = _resolve(method, preset, config, assignments, seed, device, steps)
    dataset = _load_data(data, *data_options)
    with open_run(cfg, dataset, out, progress=not quiet, stages=stages) as ctx:
        for stage in stages or STAGES[cfg.method]:
            summary = run_stage(ctx, stage)
            typer.echo(f"{stage}: done  {json.dumps(summary, default=str)[:300]}")


def _fit_command(name: str, stages: tuple[str, ...] | None, doc: str) -> None:
    """Register ``fit`` (every stage, ``stages=None``) or one stage's command."""

    def command(
        data: DataOpt,
        out: OutOpt,
        method: MethodOpt = "unrest",
        preset: PresetOpt = "paper",
        config: ConfigOpt = None,
        set_: SetOpt = None,
        seed: SeedOpt = None,
        device: DeviceOpt = None,
        steps: StepsOpt = None,
        keys: KeysOpt = None,
        action_low: ActionLowOpt = None,
        action_high: ActionHighOpt = None,
        quiet: QuietOpt = False,
    ) -> None:
        _fit_stages(
            stages, data, out, method, preset, config, set_, seed, device, steps, quiet,
            (keys, action_low, action_high),
        )  # fmt: skip

    command.__doc__ = doc
    app.command(name=name, epilog=CONFIG_EPILOG)(_guard(command))


_fit_command(
    "fit",
    None,
    "Run every stage of a method on a dataset (unrest: returns, uncertainty, policy, "
    "truncated, predictor; dt and bc: policy; marwil, iql, cql: baseline; esper: esper, "
    "policy).",
)
for _stage, _doc in (
    ("returns", "Train the return-transformer ensembles A and S (stage 1)."),
    ("uncertainty", "Label u_t for every step and segment the dataset (stage 2)."),
    ("policy", "Train the decision model (stage 3; the only stage of dt and bc)."),
    ("truncated", "Train the truncated-return predictor (stage 4)."),
    ("predictor", "Build the test-time uncertainty predictor (stage 5)."),
):
    _fit_command(
        _stage, (_stage,), _doc + " Earlier stages must be finished (`unrest fit` runs them all)."
    )


@app.command()
@_guard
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
    quiet: QuietOpt = False,
) -> None:
    """Roll an env's expert out and write the episodes as a dataset."""
    from unrest.pipeline.collect import collect_dataset

    path = collect_dataset(
        env,
        episodes,
        out,
        seed=seed,
        workers=workers,
        progress=not quiet,
        env_kwargs=_env_kwargs(env_kwargs),
    )
    typer.echo(f"wrote {path}")


@app.command()
@_guard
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
            "--n-envs", min=1, help="envs stepped in lockstep, with batched policy inference"
        ),
    ] = 8,
    workers: Annotated[
        int,
        typer.Option(
            "--workers",
            min=0,
            help="worker processes, each stepping --n-envs envs (0: all in "
            "this process); a worker that crashes or hangs is restarted and its episodes retried "
            "once, then recorded as failed",
        ),
    ] = 0,
    episode_timeout: Annotated[
        float,
        typer.Option(
            "--episode-timeout",
            min=1.0,
            help="seconds without progress before a worker counts as hung",
        ),
    ] = 600.0,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="planner override KEY=VALUE, e.g. guided=false, eta=0.9"),
    ] = None,
    device: Annotated[str, typer.Option("--device", help="torch device")] = "cpu",
    env_kwargs: EnvKwargsOpt = "{}",
    ray_address: RayOpt = None,
    retry_failed: RetryFailedOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Evaluate a fitted run (or the env's expert) and write per-episode results."""
    from unrest.config import deep_update
    from unrest.evaluation.evaluate import ExpertPolicy, run_policy
    from unrest.evaluation.evaluate import evaluate as run_evaluation
    from unrest.evaluation.jobs import PolicyRecipe

    if policy == "expert":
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
        env_kwargs=_env_kwargs(env_kwargs),
        progress=not quiet,
        ray_address=ray_address,
        retry_failed=retry_failed,
    )
    typer.echo(json.dumps(summary, indent=2))


@app.command()
@_guard
def info(
    data: DataOpt,
    keys: KeysOpt = None,
    action_low: ActionLowOpt = None,
    action_high: ActionHighOpt = None,
) -> None:
    """Describe a dataset: sizes, action space, episode lengths and returns."""
    from unrest.data.io import describe_dataset

    dataset = _load_data(data, keys, action_low, action_high)
    typer.echo(json.dumps(describe_dataset(dataset), indent=2, default=str))


@app.command()
@_guard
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

    seed_list = [int(s) for s in seeds.split(",") if s.strip()]
    if not seed_list:
        raise ConfigError("--seeds: give at least one seed")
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
@_guard
def benchmark(
    suite: Annotated[
        str,
        typer.Option(
            "--suite", help="smoke (small data, few routes, < 15 min on 2 cores) or paper"
        ),
    ] = "smoke",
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
            help="optimiser steps of every trained model, replacing the "
            "suite's (the paper suite derives them from the paper's epoch rule, capped)",
        ),
    ] = None,
    collect_episodes: Annotated[
        int | None,
        typer.Option(
            "--collect-episodes",
            min=1,
            help="expert episodes in the training dataset (smoke: 24, paper: 400)",
        ),
    ] = None,
    eval_episodes: Annotated[
        int | None,
        typer.Option(
            "--eval-episodes",
            min=1,
            help="evaluation episodes per scenario and seed, split "
            "over its weathers (smoke: 2, paper: 10)",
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
    retry_failed: RetryFailedOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Train every method, ablation and variant on the town dataset, evaluate each on the
    training town and on the new town over seeds, and write the paper's tables. --preset,
    --steps, --collect-episodes, --eval-episodes and --set scale a suite to the machine; the
    results directory records them in suite.json and refuses to be resumed with others."""
    from unrest.pipeline.benchmark import Scale, run_benchmark

    seed_list = [int(s) for s in seeds.split(",") if s.strip()]
    if not seed_list:
        raise ConfigError("--seeds: give at least one seed")
    scale = Scale(preset, steps, collect_episodes, eval_episodes, tuple(set_ or ()))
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
@_guard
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
            "(fnmatch, e.g. 'unrest/*')",
        ),
    ] = None,
) -> None:
    """Draw every figure the directory's contents allow (paper Figs. 5, 7-10) into
    DIRECTORY/figures, with a README listing them and any that were skipped."""
    from unrest.evaluation.report import build_report

    if not directory.is_dir():
        raise ConfigError(f"{directory} is not a directory")
    paths = build_report(
        directory,
        env_kwargs=_env_kwargs(env_kwargs) or None,
        episode_seeds=tuple(int(s) for s in seeds.split(",") if s.strip()),
        rollouts=rollouts,
        device=device,
        env_id=env,
        runs=runs,
    )
    for path in paths:
        typer.echo(str(path))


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
@_guard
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
    flags (leave-one-out on the run's own data) and, with --env, the global-return bins the
    planner feeds against those it realises. `unrest report RUN` draws the figure again."""
    from unrest.evaluation.diagnose import diagnose as run_diagnose
    from unrest.evaluation.figures.diagnostics import plot_diagnostics
    from unrest.files import atomic_write_json, finite_or_none

    if not (run / "run.json").is_file():
        raise ConfigError(f"{run} is not a fitted run directory (no run.json)")
    result = run_diagnose(
        run,
        _load_data(data, keys, action_low, action_high),
        env_id=env,
        env_kwargs=_env_kwargs(env_kwargs) or None,
        episodes=episodes,
        seed=seed,
        windows=windows,
    )
    path = out or run / "diagnose.json"
    atomic_write_json(path, finite_or_none(result))  # a share over no steps is missing
    png = plot_diagnostics(result, path.with_suffix(".png"))
    typer.echo(json.dumps(_headline(result), indent=1, default=str))
    typer.echo(f"wrote {path} and {png}")


def main() -> None:  # pragma: no cover - the console script
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    app()


__all__ = ["app", "main"]

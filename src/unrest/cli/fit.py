"""``unrest fit`` and one command per stage (returns, uncertainty, policy, truncated, predictor)."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from unrest.cli.app import CONFIG_EPILOG, app, guard
from unrest.cli.options import (
    ActionHighOpt,
    ActionLowOpt,
    ConfigOpt,
    DataOpt,
    DeviceOpt,
    KeysOpt,
    MethodOpt,
    OutOpt,
    PresetOpt,
    QuietOpt,
    SeedOpt,
    SetOpt,
    StepsOpt,
    load_data,
)
from unrest.config import (
    ConfigError,
    FitConfig,
    parse_assignment,
    resolve_fit_config,
    steps_keys,
)

NprocOpt = Annotated[
    int,
    typer.Option(
        "--nproc",
        min=1,
        help="train the return ensembles and decision models data-parallel on N local "
        "processes (gloo on the CPU, NCCL with a GPU each; a batch size must be a multiple "
        "of N); torchrun --nproc-per-node N --no-python unrest fit ... does the same, "
        "across machines too",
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
    # The methods load torch and every model: imported here, so that --help stays quick.
    from unrest.methods import config_class

    cls = config_class(method)  # refuses a method nobody registered, before any data is read
    steps_at = steps_keys(cls)
    # A flag's value lands after every --set: a --set of the same key to another value would
    # be dropped without a word, so it is refused, naming the flag.
    flags: dict[tuple[str, ...], tuple[str, Any]] = {
        ("method",): ("--method", method),
        ("seed",): ("--seed", seed),
        ("device",): ("--device", device),
        **{path: ("--steps", steps) for path in steps_at},
    }
    for text in assignments or []:
        parsed = parse_assignment(text)
        for path, (flag, value) in flags.items():
            node: Any = parsed
            for part in path:
                node = node.get(part) if isinstance(node, dict) else None
            if value is not None and node is not None and node != value:
                raise ConfigError(f"--set {text}: {'.'.join(path)} is set by {flag}; use {flag}")
    per_model = [f"{'.'.join(path)}={steps}" for path in steps_at]
    return resolve_fit_config(
        preset,
        config,
        [*(assignments or []), *(per_model if steps else [])],
        cls,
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
    nproc: int = 1,
) -> None:
    import torch

    from unrest.engine import distributed
    from unrest.engine.inference import resolve_device
    from unrest.methods import method_entry
    from unrest.pipeline.fit import check_batches, open_run, run_stage

    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: is a file; a run directory goes there")
    cfg = _resolve(method, preset, config, assignments, seed, device, steps)
    todo = stages or method_entry(cfg.method).stage_names
    if nproc > 1:
        # Refused here in one line, not in a traceback from each process.
        check_batches(cfg, todo, nproc)
        gpus = torch.cuda.device_count() if resolve_device(cfg.device).type == "cuda" else nproc
        if nproc > gpus:
            raise ConfigError(f"--nproc {nproc}: {gpus} CUDA GPU(s) here, one for each process")
        args = (stages, data, out, method, preset, config, assignments, seed, device, steps,
                quiet, data_options)  # fmt: skip
        distributed.launch(nproc, _fit_process, logging.getLogger().level, *args)
        return
    dataset = load_data(data, *data_options)
    with open_run(cfg, dataset, out, progress=not quiet, stages=stages) as ctx:
        for stage in todo:
            summary = run_stage(ctx, stage)
            if distributed.is_main():
                typer.echo(f"{stage}: done  {json.dumps(summary, default=str)[:300]}")


def _fit_process(level: int, *args: Any) -> None:
    """One process of ``--nproc N``: a fresh interpreter, so it sets up the log as ``main``."""
    logging.basicConfig(level=level, format="%(message)s", stream=sys.stderr)
    _fit_stages(*args)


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
        nproc: NprocOpt = 1,
    ) -> None:
        _fit_stages(
            stages, data, out, method, preset, config, set_, seed, device, steps, quiet,
            (keys, action_low, action_high), nproc,
        )  # fmt: skip

    command.__doc__ = doc
    app.command(name=name, epilog=CONFIG_EPILOG)(guard(command))


_fit_command(
    "fit",
    None,
    "Run every stage of a method on a dataset (unrest: returns, uncertainty, policy, "
    "truncated, predictor; dt and bc: policy; marwil, iql, cql: baseline; esper: esper, "
    "policy; act: act, policy; doc: doc; splt: splt; tt: tt).",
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

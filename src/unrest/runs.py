"""The run directory of ``unrest fit``: its layout, its documents and the loaders that read it.

``unrest.pipeline.fit`` writes a run directory through this module; the planner, the report,
the diagnostics and the evaluation read it through this module. Layout::

    RUN/run.json                 {"format": RUN_FORMAT, "config": the FitConfig, "dataset"}
    RUN/provenance.json          what made it: commit, lock hash, versions (one per command)
    RUN/data.json                data_document: obs_dim, action spec, normalisation, returns
    RUN/source.json              the dataset's path and env id (for unrest report)
    RUN/STAGE/config.json        the part of the configuration the stage depends on
    RUN/STAGE/done.json          the stage's summary; it exists once the stage is finished
    RUN/returns/model_{a,s}      ensembles A and S          (safetensors + JSON, each)
    RUN/uncertainty/labels.npz   u_t and the segmentation of every step
    RUN/policy/policy            the decision transformer (and policy_uncertain, a variant)
    RUN/policy/global_targets.npz  per-timestep quantiles of the one-hot's global return
    RUN/truncated/truncated      R^h_phi
    RUN/predictor/               u_psi
    RUN/baseline/METHOD          a MARWIL, IQL or CQL model
    RUN/esper/{clusters,returns} ESPER's stages 1-2; esper/labels.npz its per-step labels
    RUN/act/{critic,command}     ACT's critic and advantage target; act/labels.npz its A_t
    RUN/doc/doc                  DoC's encoder, policy, energy, prior and value
    RUN/splt/splt                SPLT's encoders, policy and world transformers

Layer: above ``data``, ``models`` and ``uncertainty``, below ``planning``. The module is
method-agnostic: which stages a method has, in which order, and which part of the configuration
each depends on live in the method's entry (``unrest.methods``, two layers up); the functions
here take them as arguments (``stages``, ``stage_configs``, the ``FitConfig`` class that reads a
run's ``run.json``), so the format of a run directory never depends on the list of methods.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch

from unrest.config import ConfigError, FitConfig, PolicyConfig, build, from_dict, to_dict
from unrest.data.episode import ActionSpec, DataError, EpisodeDataset, NormStats
from unrest.data.windows import PackedDataset
from unrest.engine.checkpoint import check_module, load_model_document, load_module
from unrest.files import (
    DocumentError,
    atomic_write_bytes,
    atomic_write_json,
    exclusive_lock,
    read_json,
    refuse_links,
)
from unrest.models.decision import DecisionSpec, DecisionTransformer
from unrest.models.return_model import ReturnModelSpec, ReturnTransformer
from unrest.provenance import format_problem, provenance
from unrest.uncertainty.predictors import predictor_document

T = TypeVar("T")

GLOBAL_TARGETS = "global_targets.npz"
"""In ``RUN/policy``: [T, 21] quantiles of the one-hot's global return at each timestep."""


RUN_FORMAT = 2
"""The version of this layout, recorded in ``run.json``; a run of another is refused (1: the
runs from before formats were versioned, with no ``format`` key)."""

PROVENANCE = "provenance.json"
"""In the run directory: ``unrest.provenance`` of every fitting command that wrote to it, in
order (a resume from the same commit and lock adds none). Kept out of ``run.json``, so that the
run's fingerprint does not change when another checkout resumes it."""

SOURCE = "source.json"
"""In the run directory: where its data came from (``write_run_documents``)."""

RUN_LOCK = ".lock"
"""In the run directory: the lock a fitting command holds (``lock_run``)."""


MAX_SPEC_INT = 1_000_000
"""The sanity cap on every integer (a dimension, a context, a width) and list length of a
saved model spec: an edited document is refused before anything is built from it."""


class RunDirError(DocumentError):
    """The run directory belongs to another configuration or lacks a finished stage."""


def _as_json(obj: Any) -> Any:
    """``obj`` as it reads back from a JSON file (tuples become lists), for comparisons."""
    return json.loads(json.dumps(obj))


# ---------------------------------------------------------------------------------------------
# run.json and data.json


def data_document(
    dataset: EpisodeDataset, norm: NormStats, packed: PackedDataset
) -> dict[str, Any]:
    """The data-level facts every stage and the planner share."""
    global_returns = packed.returns(1.0)
    episode_returns = np.array([ep.total_reward for ep in dataset.episodes])
    return {
        "name": dataset.name,
        "obs_dim": dataset.obs_dim,
        "action_spec": dataset.action_spec.to_json(),
        "norm": norm.to_json(),
        "n_episodes": dataset.n_episodes,
        "n_transitions": len(dataset),
        "global_return_low": float(global_returns.min()),
        "global_return_high": float(global_returns.max()),
        "max_episode_return": float(episode_returns.max()),
        "mean_episode_return": float(episode_returns.mean()),
    }


def check_run(
    run_dir: Path,
    config: FitConfig,
    data_doc: dict[str, Any],
    stage_configs: Mapping[str, dict[str, Any]],
    stages: tuple[str, ...],
) -> None:
    """Every refusal of fitting ``stages`` of ``config`` into ``run_dir``, checked before
    anything is written, so that a refused command leaves the directory as it found it: another
    method's run, other data, a stage made with another configuration, an earlier stage that is
    neither finished nor about to run, a stage directory that is a symbolic link.
    ``stage_configs``: every stage of the method, in order, with its ``config.json``. A folder
    with files but no ``run.json`` is someone else's (a user's folder, a Minari dataset) unless
    it holds only what a fit killed before ``run.json`` leaves (its lock, an atomic temporary)
    or directories named after this method's stages (a benchmark copies a base run's stages
    in before the fit; what they hold is checked below, links included)."""
    if run_dir.is_dir() and not (run_dir / "run.json").is_file():
        foreign = sorted(
            p.name
            for p in run_dir.iterdir()
            if p.name != RUN_LOCK
            and not (p.name.startswith(".") and p.name.endswith(".tmp"))
            and p.name not in stage_configs
        )
        if foreign:
            raise RunDirError(
                f"{run_dir}: not empty and not a run directory of unrest (no run.json; it holds "
                f"{', '.join(foreign[:3])}); use a new --out directory"
            )
    if (run_dir / "run.json").is_file():
        found = run_config(run_dir, type(config)).method
        if found != config.method:
            raise RunDirError(
                f"{run_dir} holds a {found!r} run, not {config.method!r}; use a new --out directory"
            )
    if (run_dir / "data.json").is_file() and read_data_document(run_dir)[0]["norm"] != _as_json(
        data_doc["norm"]
    ):
        raise RunDirError(f"{run_dir} was fitted on other data; use a new --out directory")
    for stage, expected in stage_configs.items():
        check_stage_config(run_dir, stage, expected)
    order = tuple(stage_configs)
    for stage in stages:
        require_earlier(run_dir, order, stage, coming=stages[: stages.index(stage)])


def lock_run(run_dir: Path) -> contextlib.AbstractContextManager[None]:
    """Hold the run directory's lock for the block (``files.exclusive_lock``)."""
    return exclusive_lock(Path(run_dir) / RUN_LOCK, f"run directory {run_dir}")


def write_run_documents(
    run_dir: Path,
    config: FitConfig,
    dataset_name: str,
    data_doc: dict[str, Any],
    source: tuple[str, str] = ("", ""),
) -> None:
    """Write ``run.json`` and ``data.json`` (after ``check_run``), and ``source.json``: the
    dataset's path and the env it was collected in (``source``; "" where unknown), which
    ``unrest report`` uses when given neither. The source is kept apart from ``run.json``,
    so that the run's fingerprint does not change where the data moves."""
    run_dir.mkdir(parents=True, exist_ok=True)
    run_doc = {"format": RUN_FORMAT, "config": to_dict(config), "dataset": dataset_name}
    atomic_write_json(run_dir / "run.json", _as_json(run_doc))
    atomic_write_json(run_dir / "data.json", data_doc)
    atomic_write_json(run_dir / SOURCE, {"data_path": source[0], "env_id": source[1]})
    record_provenance(run_dir)


def record_provenance(run_dir: Path) -> None:
    """Append this command's provenance to ``provenance.json`` unless it is the last one there."""
    path = Path(run_dir) / PROVENANCE
    recorded = read_json(path) if path.is_file() else {}
    made_by = recorded.get("made_by") if isinstance(recorded, dict) else None
    made_by = made_by if isinstance(made_by, list) else []
    if not made_by or made_by[-1] != _as_json(provenance()):
        atomic_write_json(path, {"made_by": [*made_by, provenance()]})


def read_source(run_dir: Path) -> tuple[str, str]:
    """``source.json``'s dataset path and env id ("" each where unknown or not recorded)."""
    path = Path(run_dir) / SOURCE
    if not path.is_file():
        return "", ""
    doc = read_table(path, {"data_path": str, "env_id": str})
    return doc["data_path"], doc["env_id"]


def read_table(path: Path, fields: dict[str, type], optional: tuple[str, ...] = ()) -> dict:
    """The JSON table at ``path``, refused (``RunDirError``) unless it has exactly ``fields``
    (those in ``optional`` may be absent), each of its type: ``int`` a count (an integer >= 0),
    ``float`` a finite number, ``dict`` a table."""
    doc = read_json(path)
    if not isinstance(doc, dict):
        raise RunDirError(f"{path}: expected a table, got {type(doc).__name__}")
    unknown = sorted(set(doc) - set(fields))
    missing = sorted(k for k in fields if k not in doc and k not in optional)
    if unknown or missing:
        raise RunDirError(f"{path}: unknown key(s) {unknown}, missing key(s) {missing}")
    for key, kind in fields.items():
        if key not in doc:
            continue
        value = doc[key]
        if kind is float:
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            ok = ok and np.isfinite(value)
        elif kind is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
            ok = ok and value >= 0
        else:
            ok = isinstance(value, kind)
        if not ok:
            raise RunDirError(f"{path}: {key}: {value!r:.60} is not a valid {kind.__name__}")
    return doc


def read_run_document(run_dir: Path) -> dict[str, Any]:
    """``run.json``, refused unless it is of ``RUN_FORMAT`` and a table of its three keys."""
    path = Path(run_dir) / "run.json"
    recorded = read_json(path) if path.is_file() else None
    found = recorded.get("format") if isinstance(recorded, dict) else RUN_FORMAT
    problem = format_problem(path, found, RUN_FORMAT, "run", "fit it again into a new --out")
    if problem:
        raise RunDirError(problem)
    return read_table(path, {"format": int, "config": dict, "dataset": str})


def run_config(run_dir: Path, config_cls: type[FitConfig] = FitConfig) -> FitConfig:
    """The configuration a run was fitted with (every key checked as ``--config``'s are);
    ``config_cls``: ``FitConfig`` with the sections of methods from outside the package
    (``unrest.methods.config_class``)."""
    doc = read_run_document(run_dir)
    try:
        return from_dict(config_cls, doc["config"], MAX_SPEC_INT)
    except ConfigError as e:
        raise RunDirError(f"{Path(run_dir) / 'run.json'}: {e}") from None


DATA_FIELDS: dict[str, type] = {
    "name": str,
    "obs_dim": int,
    "action_spec": dict,
    "norm": dict,
    "n_episodes": int,
    "n_transitions": int,
    "global_return_low": float,
    "global_return_high": float,
    "max_episode_return": float,
    "mean_episode_return": float,
}
"""``data.json``'s keys and their kinds (``data_document``)."""


def read_data_document(run_dir: Path) -> tuple[dict[str, Any], NormStats, ActionSpec]:
    """``data.json`` and its normalisation and action spec, every value checked."""
    path = Path(run_dir) / "data.json"
    doc = read_table(path, DATA_FIELDS)
    try:
        norm, spec = NormStats.from_json(doc["norm"]), ActionSpec.from_json(doc["action_spec"])
    except DataError as e:
        raise RunDirError(f"{path}: {e}") from None
    if not 1 <= doc["obs_dim"] <= MAX_SPEC_INT or len(norm.obs_mean) != doc["obs_dim"]:
        raise RunDirError(
            f"{path}: obs_dim {doc['obs_dim']} but {len(norm.obs_mean)} normalisation entries"
        )
    return doc, norm, spec


# ---------------------------------------------------------------------------------------------
# Stage bookkeeping


def is_finished(run_dir: Path, stage: str) -> bool:
    return (Path(run_dir) / stage / "done.json").is_file()


def fingerprint(run_dir: Path, stages: tuple[str, ...]) -> str:
    """A SHA-256 of what a fitted run's policy is made of: run.json, data.json and every file
    of its ``stages`` (weights, labels, tables), checkpoints and stage summaries left out, so
    that a results file can tell whether it was made by these very weights."""
    run = Path(run_dir)
    files = [run / "run.json", run / "data.json"]
    for stage in stages:
        files += sorted(
            p
            for p in (run / stage).rglob("*")
            if p.is_file()
            and "checkpoints" not in p.relative_to(run).parts
            and p.name != "done.json"
        )
    digest = hashlib.sha256()
    for path in files:
        digest.update(path.relative_to(run).as_posix().encode() + b"\0")
        digest.update(hashlib.sha256(path.read_bytes()).digest())
    return digest.hexdigest()


def require_finished(run_dir: Path, stages: tuple[str, ...]) -> None:
    """Refuse a run whose ``stages`` are not all finished."""
    for stage in stages:
        if not is_finished(run_dir, stage):
            raise RunDirError(f"{run_dir} is not fully fitted: stage {stage!r} is unfinished")
        stage_summary(run_dir, stage)  # a table, or refused


def require_earlier(
    run_dir: Path, order: tuple[str, ...], stage: str, coming: tuple[str, ...] = ()
) -> None:
    """Refuse to run ``stage`` before the stages ahead of it in ``order`` (its method's) are
    finished (or, ``coming``, will have run before it in this command)."""
    for earlier in order[: order.index(stage)]:
        if earlier not in coming and not is_finished(run_dir, earlier):
            raise RunDirError(f"stage {stage!r} needs stage {earlier!r} to be finished first")


def check_stage_config(
    run_dir: Path, stage: str, expected: dict[str, Any], required: bool = False
) -> None:
    """Refuse a stage directory that is a symbolic link (its checkpoints are pruned) or that
    was made with another configuration than ``expected`` (the stage's ``config.json``);
    ``required`` (a finished stage, which always has one): a ``config.json`` missing or not
    JSON too."""
    directory = refuse_links(run_dir, run_dir / stage)
    config_path = directory / "config.json"
    if (required or config_path.is_file()) and _with_defaults(
        read_json(config_path, RunDirError)
    ) != _as_json(expected):
        raise RunDirError(
            f"{directory} was made with a different configuration; use a new --out "
            "directory or delete this stage to refit it"
        )


def _with_defaults(recorded: Any) -> Any:
    """A stage's recorded configuration with every option it predates at its default, which is
    what the code that fitted it did: a run fitted before an option existed stays the same
    configuration. A record that does not parse (an unknown key, a bad value) is returned as
    it is, so that the comparison refuses it."""
    if not isinstance(recorded, dict):
        return recorded
    try:
        filled = to_dict(from_dict(FitConfig, recorded))
    except (ConfigError, TypeError, ValueError):
        return recorded
    return _as_json({key: filled[key] for key in recorded})


def begin_stage(run_dir: Path, stage: str, expected: dict[str, Any]) -> bool:
    """True when the stage must run; records the configuration it runs with (``expected``)."""
    check_stage_config(run_dir, stage, expected)
    config_path = run_dir / stage / "config.json"
    if not config_path.is_file():
        atomic_write_json(config_path, expected)
    return not is_finished(run_dir, stage)


def finish_stage(run_dir: Path, stage: str, summary: dict[str, Any]) -> None:
    atomic_write_json(run_dir / stage / "done.json", summary)


def stage_summary(run_dir: Path, stage: str) -> dict[str, Any]:
    """A finished stage's ``done.json`` (a table)."""
    path = Path(run_dir) / stage / "done.json"
    doc = read_json(path)
    if not isinstance(doc, dict):
        raise RunDirError(f"{path}: expected a table, got {type(doc).__name__}")
    return doc


def summary_number(
    run_dir: Path, stage: str, key: str, kind: type = float, default: float | None = None
) -> Any:
    """``done.json``'s ``key`` of a finished stage, checked: a finite number (``kind`` int: an
    integer in [1, MAX_SPEC_INT]); ``default`` where a run from before it lacks the key."""
    summary = stage_summary(run_dir, stage)
    if key not in summary and default is not None:
        return kind(default)
    value = summary.get(key)
    ok = isinstance(value, int | float) and not isinstance(value, bool) and np.isfinite(value)
    if kind is int:
        ok = ok and isinstance(value, int) and 1 <= value <= MAX_SPEC_INT
    if not ok:
        path = Path(run_dir) / stage / "done.json"
        raise RunDirError(f"{path}: {key}: {value!r:.60} is not a valid {kind.__name__}")
    return kind(value)


# ---------------------------------------------------------------------------------------------
# Arrays: the uncertainty labels and the global-return table


def save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, allow_pickle=False, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def load_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise RunDirError(f"missing file: {path}")
    # A torn, edited or foreign file: numpy raises ValueError (object arrays, which would need
    # unpickling; a bad header), zipfile its BadZipFile, a short read EOFError.
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except (ValueError, EOFError, zipfile.BadZipFile) as e:
        raise RunDirError(
            f"{path}: not an npz of plain arrays, torn or edited ({type(e).__name__}: {e}); "
            "fit it again into a new --out"
        ) from None


def load_labels(run_dir: Path) -> dict[str, np.ndarray]:
    """``uncertainty/labels.npz``: u_t, the ensembles' moments and the segmentation, [N] each."""
    return load_npz(Path(run_dir) / "uncertainty" / "labels.npz")


def load_esper_labels(run_dir: Path) -> dict[str, np.ndarray]:
    """``esper/labels.npz``: every step's ESPER cluster and expected-return label, [N] each."""
    return load_npz(Path(run_dir) / "esper" / "labels.npz")


def load_act_labels(run_dir: Path) -> dict[str, np.ndarray]:
    """``act/labels.npz``: every step's ACT advantage label A_t (raw units), [N]."""
    return load_npz(Path(run_dir) / "act" / "labels.npz")


def run_eps(run_dir: Path) -> float:
    """The threshold eps the uncertainty stage resolved."""
    return float(summary_number(run_dir, "uncertainty", "eps"))


def global_condition(packed: PackedDataset, policy: PolicyConfig) -> np.ndarray:
    """[N] the global return UNREST's one-hot encodes, by ``policy.global_return``."""
    if policy.global_return == "window":
        return packed.window_returns(policy.global_return_window)
    return packed.returns(1.0)


# ---------------------------------------------------------------------------------------------
# Models


def spec_from_json(cls: type[T], d: Any, where: str = "spec") -> T:
    """A model spec dataclass from its saved JSON, every field checked (``config.build``)."""
    return build(cls, d, where, max_int=MAX_SPEC_INT)


MODEL_DOCUMENTS: dict[str, tuple[tuple[str, type, type], ...]] = {
    "returns": (("model_a", ReturnModelSpec, ReturnTransformer),
                ("model_s", ReturnModelSpec, ReturnTransformer)),
    "policy": (("policy", DecisionSpec, DecisionTransformer),
               ("policy_uncertain", DecisionSpec, DecisionTransformer)),
    "truncated": (("truncated", ReturnModelSpec, ReturnTransformer),),
}  # fmt: skip
"""Per stage, the models it saves: name, spec class, module class (``check_documents``)."""


def check_documents(
    run_dir: Path, stages: tuple[str, ...], config_cls: type[FitConfig] = FitConfig
) -> FitConfig:
    """Every document of a run of a method with these ``stages`` checked before anything is
    loaded from it (its configuration, read as ``config_cls``; ``run.json``, ``data.json``, each
    finished stage's ``done.json``, each saved model's spec against the header of its weights,
    the predictor's document): an edited run is refused with one line naming the file and the
    key, not met by a traceback or an allocation."""
    run = Path(run_dir)
    config = run_config(run, config_cls)
    _, norm, action = read_data_document(run)
    for stage in stages:
        if not is_finished(run, stage):
            continue
        stage_summary(run, stage)
        for name, spec_cls, module_cls in MODEL_DOCUMENTS.get(stage, ()):
            if not (run / stage / f"{name}.json").is_file():
                continue
            where = run / stage / f"{name}.json"
            doc = load_model_document(run / stage, name)
            spec: Any = spec_from_json(spec_cls, doc["spec"], f"{where}: spec")
            check_module(run / stage, name, functools.partial(module_cls, spec))
            sizes = (spec.obs_dim, spec.act_dim)
            if sizes != (len(norm.obs_mean), action.model_dim):
                raise RunDirError(
                    f"{where}: observations of {sizes[0]} and actions of {sizes[1]}; its "
                    f"data.json has {len(norm.obs_mean)} and {action.model_dim}"
                )
            if stage == "policy" and spec.context != config.policy.context:
                raise RunDirError(
                    f"{where}: context {spec.context}, but run.json's policy.context is "
                    f"{config.policy.context}"
                )
        if stage == "uncertainty":
            run_eps(run)
        if stage == "predictor":
            predictor_document(run / stage)
            summary_number(run, stage, "hold", int, default=1)
    return config


def load_return_model(directory: Path, name: str, device: torch.device) -> ReturnTransformer:
    doc = load_model_document(directory, name)
    spec = spec_from_json(ReturnModelSpec, doc["spec"], f"{directory / name}.json: spec")
    return load_module(directory, name, lambda: ReturnTransformer(spec), device)


def load_decision_model(directory: Path, name: str, device: torch.device) -> DecisionTransformer:
    doc = load_model_document(directory, name)
    spec = spec_from_json(DecisionSpec, doc["spec"], f"{directory / name}.json: spec")
    return load_module(directory, name, lambda: DecisionTransformer(spec), device)

"""``unrest report``: find what a directory holds and draw every figure it has the inputs for.

:func:`build_report` writes the figures of ``unrest.evaluation.figures`` into
``DIR/figures``, with a ``README.md`` listing the figures and the ones it had to skip, and a
``numbers.json`` of the drawn numbers:

* :func:`plot_u_distribution` - the distribution of u_t over a dataset, eps marked (Fig. 7a);
* :func:`plot_label_episodes` - u_t along dataset episodes from the labels (Fig. 5, 7b-c);
* :func:`plot_rollout` / :func:`plot_uncertainty_rollouts` - u_psi along episodes the run's
  planner drives in an env, with a strip of rendered frames underneath (Fig. 5, 7d-e);
* :func:`plot_calibration` - calibration of the return ensembles, the K-member mixture against
  a single member, with RMSE and Gaussian NLL (Fig. 8);
* :func:`plot_segment_lengths` - certain / uncertain part lengths for a grid of eps and c
  (Fig. 9);
* :func:`plot_sensitivity` - a metric (the driving score) against H and eps (Fig. 10), read
  from the results table whose format :func:`read_sensitivity` documents;
* :func:`plot_diagnostics` - the sections of ``unrest diagnose``, where a run holds them.
* :func:`plot_performance_profiles` - per table of a benchmark's ``all_episodes.csv``, the
  share of episodes above each driving score, with bands (``performance_profiles.png`` for
  Table 1, ``performance_profiles_TABLE.png`` for the others).

Every figure function is importable from here as well as from its family's module.
"""

from __future__ import annotations

import fnmatch
import functools
import json
import logging
import math
import re
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import unrest.envs
from unrest.data.io import load_dataset
from unrest.evaluation.figures.calibration import (
    ReturnPredictions,
    calibration_figure,
    calibration_metrics,
    plot_calibration,
    return_predictions,
)
from unrest.evaluation.figures.dataset import (
    part_lengths,
    plot_label_episodes,
    plot_segment_lengths,
    plot_u_distribution,
    run_labels,
    segment_lengths,
    segment_lengths_figure,
    u_distribution_figure,
)
from unrest.evaluation.figures.diagnostics import plot_diagnostics
from unrest.evaluation.figures.profiles import (
    plot_performance_profiles,
    profile_groups,
    read_episode_rows,
)
from unrest.evaluation.figures.rollouts import (
    RolloutTrace,
    choose_frame_steps,
    plot_rollout,
    plot_uncertainty_rollouts,
    rollout_trace,
)
from unrest.evaluation.figures.sensitivity import plot_sensitivity, read_sensitivity
from unrest.methods import checked_run, read_run
from unrest.provenance import provenance
from unrest.runs import (
    is_finished,
    read_data_document,
    read_source,
)

__all__ = [
    "ReturnPredictions",
    "RolloutTrace",
    "build_report",
    "calibration_figure",
    "calibration_metrics",
    "choose_frame_steps",
    "find_dataset",
    "infer_env_id",
    "part_lengths",
    "plot_calibration",
    "plot_diagnostics",
    "plot_label_episodes",
    "plot_rollout",
    "plot_segment_lengths",
    "plot_sensitivity",
    "plot_u_distribution",
    "plot_uncertainty_rollouts",
    "read_sensitivity",
    "return_predictions",
    "rollout_trace",
    "segment_lengths",
    "segment_lengths_figure",
    "u_distribution_figure",
]

log = logging.getLogger("unrest")


_DATASET_SUFFIXES = (".npz", ".hdf5", ".h5")


def _dataset_candidates(directory: Path, run_dir: Path) -> list[Path]:
    """Dataset files near a run: in the report directory and its ``data/``, and in ``data/`` of
    the run directory and of its two parents (``OUT/runs/NAME`` finds ``OUT/data``)."""
    places = [directory / "data", directory, run_dir / "data"]
    places += [parent / "data" for parent in list(run_dir.parents)[:2]]
    recorded = read_source(run_dir)[0]  # the path fit recorded comes first
    seen: list[Path] = [Path(recorded)] if recorded and Path(recorded).exists() else []
    for place in places:
        if not place.is_dir():
            continue
        for p in sorted(place.iterdir()):
            is_file = p.is_file() and p.suffix.lower() in _DATASET_SUFFIXES
            is_minari = p.is_dir() and (p / "data").is_dir()
            if (is_file or is_minari) and p.resolve() not in seen:
                seen.append(p.resolve())
    return seen


def find_dataset(run_dir: Path, directory: Path, cache: dict[Path, Any] | None = None) -> Any:
    """The dataset a run was fitted on: the path its ``source.json`` records, else searched
    near it; None when none matches.

    A candidate matches when its size and normalisation statistics equal the run's
    ``data.json`` (a fitted run stores the dataset's name, not its path).
    """
    doc, _, _ = read_data_document(run_dir)
    cache = {} if cache is None else cache
    for candidate in _dataset_candidates(directory, run_dir):
        try:
            if candidate not in cache:
                cache[candidate] = load_dataset(candidate)
            ds = cache[candidate]
        except Exception:  # not a dataset after all: an unrelated .npz
            cache[candidate] = None
            continue
        if ds is None or len(ds) != doc["n_transitions"] or ds.obs_dim != doc["obs_dim"]:
            continue
        norm = ds.norm_stats().to_json()
        if all(
            np.allclose(np.asarray(norm[k]), np.asarray(doc["norm"][k]), rtol=1e-5, atol=1e-6)
            for k in doc["norm"]
        ):
            return ds
    return None


def infer_env_id(run_dir: Path) -> str | None:
    """The env the run's ``source.json`` records, else the registered env whose id the run's
    dataset is named after (``unrest_Town-v0``)."""
    recorded = read_source(run_dir)[1]
    if recorded:
        return recorded
    name = str(read_data_document(run_dir)[0].get("name", ""))
    for env_id in unrest.envs.env_ids():
        if name in (env_id, env_id.replace("/", "_")):
            return env_id
    return None


def _find_runs(directory: Path, pattern: str | None = None) -> list[Path]:
    """The run itself, or the runs under ``directory/runs`` whose path relative to it matches
    ``pattern`` (fnmatch, e.g. ``unrest/*``; None: all)."""
    if (directory / "run.json").is_file():
        return [directory]
    runs = sorted(p.parent for p in directory.glob("runs/**/run.json"))
    if pattern is None:
        return runs
    return [
        r for r in runs if fnmatch.fnmatch(r.relative_to(directory / "runs").as_posix(), pattern)
    ]


def _slug(directory: Path, run_dir: Path) -> str:
    if run_dir == directory:
        return ""
    rel = (
        run_dir.relative_to(directory / "runs")
        if (directory / "runs") in run_dir.parents
        else run_dir.name
    )
    return re.sub(r"[^A-Za-z0-9.-]+", "_", str(rel)).strip("_") + "_"


def _jsonable(x: Any) -> Any:
    """JSON-ready numbers for ``numbers.json``; long arrays (histograms) become a note."""
    if isinstance(x, np.ndarray):
        x = x.tolist()
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x] if len(x) <= 24 else f"<{len(x)} values>"
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def build_report(
    directory: Path,
    *,
    dataset: Any = None,
    env_id: str | Callable[..., gym.Env] | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    episode_seeds: Iterable[int] = (0,),
    rollouts: bool = True,
    detail_runs: int | None = 1,
    max_steps: int = 1000,
    device: str = "cpu",
    runs: str | None = None,
) -> list[Path]:
    """Write every figure ``directory`` has the inputs for into ``directory / "figures"``.

    ``directory`` is one fitted run (holding ``run.json``) or a results directory with run
    directories under ``runs/`` (any depth) and optionally ``sensitivity.json`` (or ``.csv``,
    :func:`read_sensitivity`). For every UNREST run with finished uncertainty labels: the u
    distribution (Fig. 7a), u along dataset episodes (Fig. 7b-c) and segment lengths (Fig. 9);
    for the first ``detail_runs`` of them (None: all) also the calibration (Fig. 8, needs the
    training dataset: ``dataset``, else a matching file found near the run, see
    :func:`find_dataset`) and, when ``rollouts``, planner rollouts for ``episode_seeds`` in
    ``env_id`` (default: the env the dataset is named after) with rendered frames (Fig. 5, 7).
    ``runs`` (fnmatch on the path under ``runs/``, e.g. ``unrest/*``) keeps the figures to the
    matching runs. Missing inputs skip a figure with a one-line note in ``figures/README.md``
    that names the flag that would draw it; the numbers drawn go to ``figures/numbers.json``
    (with ``runs``: ``README.runs.md`` and ``numbers.runs.json``, so that the full report's
    index is not overwritten by a subset's). Returns the paths of the PNGs written.
    """
    directory = Path(directory)
    if (directory / "run.json").is_file():  # one run: an edited document is an error, not a note
        checked_run(directory)
    pattern = runs
    runs_found = _find_runs(directory, pattern)
    for run_dir in runs_found:
        # The figures read it (the dataset, the env): a garbled one is refused before the
        # first figure is drawn, not after some are.
        read_source(run_dir)
    out = directory / "figures"
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    notes: list[str] = []
    numbers: dict[str, Any] = {}
    if not runs_found:
        where = f" matching {pattern!r}" if pattern else ""
        notes.append(f"no fitted run (run.json){where} in {directory} or under its runs/")
    seeds = list(episode_seeds)
    cache: dict[Path, Any] = {}
    detailed = 0

    def attempt(key: str, filename: str, draw: Callable[[Path], Any]) -> None:
        path = out / filename
        try:
            numbers[key] = _jsonable(draw(path))
        except Exception as e:  # one figure's failure must not lose the others
            log.warning("report: %s failed: %s", filename, e)
            notes.append(f"{filename}: skipped, it failed: {type(e).__name__}: {e}")
            return
        written.append(path)

    for run_dir in runs_found:
        slug = _slug(directory, run_dir)
        name = slug.rstrip("_") or run_dir.name
        try:
            method = read_run(run_dir)[0].method
        except Exception as e:
            notes.append(f"{name}: skipped, cannot read run.json: {e}")
            continue
        if (run_dir / "diagnose.json").is_file():
            diag = json.loads((run_dir / "diagnose.json").read_text())
            attempt(
                f"{name}/diagnostics",
                f"{slug}diagnostics.png",
                functools.partial(plot_diagnostics, diag),
            )
        if method != "unrest":
            notes.append(f"{name}: a {method} run, no uncertainty figures")
            continue
        if not is_finished(run_dir, "uncertainty"):
            notes.append(f"{name}: uncertainty stage unfinished, no uncertainty figures")
            continue
        labels, eps = run_labels(run_dir)
        attempt(
            f"{name}/u_distribution",
            f"{slug}u_distribution.png",
            functools.partial(u_distribution_figure, run_dir),
        )
        attempt(
            f"{name}/dataset_episodes",
            f"{slug}uncertainty_dataset_episodes.png",
            functools.partial(plot_label_episodes, labels, eps),
        )
        attempt(
            f"{name}/segment_lengths",
            f"{slug}segment_lengths.png",
            functools.partial(segment_lengths_figure, run_dir),
        )
        if detail_runs is not None and detailed >= detail_runs:
            continue
        detailed += 1
        data = dataset if dataset is not None else find_dataset(run_dir, directory, cache)
        if data is None:
            notes.append(
                f"{slug}calibration.png: skipped, the run's dataset was not found at the path "
                "it records nor near it (give it with `unrest report --data FILE`)"
            )
        else:
            attempt(
                f"{name}/calibration",
                f"{slug}calibration.png",
                functools.partial(calibration_figure, run_dir, data, device=device),
            )
        if not rollouts:
            notes.append(f"{slug}rollout_seed*.png: rollouts turned off (--rollouts draws them)")
            continue
        env = env_id if env_id is not None else infer_env_id(run_dir)
        if env is None:
            notes.append(
                f"{slug}rollout_seed*.png: skipped, no env id known for this run "
                "(give it with `unrest report --env ENV_ID`)"
            )
            continue
        if not seeds:
            continue
        try:
            results = plot_uncertainty_rollouts(
                run_dir,
                env,
                seeds,
                out,
                env_kwargs=env_kwargs,
                max_steps=max_steps,
                device=device,
                prefix=f"{slug}rollout",
            )
        except Exception as e:
            log.warning("report: rollouts of %s failed: %s", name, e)
            notes.append(f"{slug}rollout_seed*.png: skipped, it failed: {type(e).__name__}: {e}")
            continue
        for r in results:
            written.append(Path(r["path"]))
            numbers[f"{name}/rollout_seed{r['seed']}"] = _jsonable(
                {k: v for k, v in r.items() if k != "path"}
            )
            if not r["frame_steps"]:
                notes.append(f"{Path(r['path']).name}: the env rendered no frames, curve only")

    sensitivity = next(
        (p for p in (directory / "sensitivity.json", directory / "sensitivity.csv") if p.is_file()),
        None,
    )
    if sensitivity is None:
        if not (directory / "run.json").is_file():
            notes.append(
                "sensitivity.png: skipped, no sensitivity.json or sensitivity.csv here "
                "(`unrest benchmark` writes them)"
            )
    else:
        attempt("sensitivity", "sensitivity.png", lambda p: plot_sensitivity(sensitivity, p))

    episodes_csv = directory / "all_episodes.csv"
    if episodes_csv.is_file():
        episode_rows = read_episode_rows(episodes_csv)
        for table, entries in profile_groups(episode_rows).items():
            name = "performance_profiles" + ("" if table == "main" else f"_{table}")
            attempt(
                name,
                f"{name}.png",
                functools.partial(plot_performance_profiles, episode_rows, entries),
            )
    elif not (directory / "run.json").is_file():
        notes.append(
            "performance_profiles.png: skipped, no all_episodes.csv here (`unrest benchmark` "
            "writes it)"
        )

    # A subset (--runs) gets an index of its own: the full report's stays whole.
    suffix = ".runs" if pattern is not None else ""
    command = f"unrest report {directory}" + (f" --runs '{pattern}'" if pattern else "")
    lines = ["# Figures", "", f"Written by `{command}`.", ""]
    lines += [f"- `{p.name}`" for p in written] or ["- (none)"]
    if notes:
        lines += ["", "## Skipped", ""] + [f"- {n}" for n in notes]
    (out / f"README{suffix}.md").write_text("\n".join(lines) + "\n")
    numbers = {"provenance": provenance(), **numbers}  # what software drew these figures
    (out / f"numbers{suffix}.json").write_text(json.dumps(numbers, indent=1, default=str) + "\n")
    return written

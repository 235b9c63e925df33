"""Reading and writing offline datasets as :class:`EpisodeDataset`, by path or format.

Formats
-------
- D4RL arrays, ``.npz`` or ``.hdf5``/``.h5``: every transition of every episode back to back
  (keys ``observations``, ``actions``, ``rewards``, ``terminals``, optional ``timeouts``,
  ``next_observations``, ``infos/<key>`` and the action space); see :mod:`unrest.data.d4rl`.
- Minari datasets: a dataset directory, its ``data/`` directory or ``main_data.hdf5``, or a
  dataset id resolved under the Minari root; never downloaded. See :mod:`unrest.data.minari_io`.

On every load
-------------
Episodes always end terminated or truncated: one that ends neither is marked truncated (it was
cut short). Episodes of fewer than 2 steps are skipped with a warning. Observations and rewards
become float32, Box actions float32 ``[T, act_dim]``, Discrete actions int64 ``[T]``. Anything
malformed raises :class:`DataError` naming the file, the key, the episode (counted from 0 in
file order, skipped episodes included) and the problem. Files are read without unpickling.
These checks, shared by every format, are in :mod:`unrest.data.validation`.
"""

from __future__ import annotations

import os
import resource
import shutil
import stat
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec

from unrest.data.d4rl import D4RL_KEYS, load_d4rl, read_hdf5, read_npz, save_hdf5, save_npz
from unrest.data.episode import ActionSpec, DataError, EpisodeDataset
from unrest.data.minari_io import (
    is_minari_main_file,
    load_minari,
    local_minari_data_dir,
    minari_data_dir,
    minari_root,
    save_minari,
)
from unrest.data.validation import validate_dataset

PathLike = str | os.PathLike[str]
Format = Literal["npz", "hdf5", "minari"]

_WRITERS: dict[Format, Callable[[EpisodeDataset, Path], None]] = {
    "npz": save_npz,
    "hdf5": save_hdf5,
}


class DatasetNotFoundError(DataError, FileNotFoundError):
    """No dataset at the path: both a :class:`DataError` and a :class:`FileNotFoundError`."""


def load_dataset(
    path: PathLike,
    *,
    action_spec: ActionSpec | None = None,
    name: str | None = None,
    keys: Mapping[str, str] | None = None,
) -> EpisodeDataset:
    """Load and validate a D4RL ``.npz``/``.hdf5`` file or a local Minari dataset.

    ``action_spec`` overrides the action space the file declares or implies (Minari: its action
    space; D4RL: the stored ``action_*`` keys, else Discrete with ``n = max + 1`` for 1-D integer
    actions, else a Box spanning the data widened slightly, with a warning that gives it);
    actions are checked against it. ``name`` defaults to the file stem or the Minari dataset
    id. ``keys`` maps a D4RL file's own keys to the D4RL ones (``{"dones": "terminals"}``).
    """
    dataset = _load(Path(path), action_spec, name, dict(keys or {}))
    return replace(dataset, source=str(Path(path).resolve()) if Path(path).exists() else str(path))


def _load(
    p: Path, action_spec: ActionSpec | None, name: str | None, keys: dict[str, str]
) -> EpisodeDataset:
    path = p
    unknown = sorted(
        k for k, v in keys.items() if v not in D4RL_KEYS and not v.startswith("infos/")
    )
    if unknown:
        raise DataError(
            f"--keys {', '.join(f'{k}={keys[k]}' for k in unknown)}: not a D4RL key; the keys "
            f"are {', '.join(D4RL_KEYS)} and infos/NAME"
        )
    if keys and not (p.is_file() and p.suffix.lower() in (".npz", ".hdf5", ".h5")):
        raise DataError(f"{path}: --keys applies to D4RL .npz/.hdf5 files only")
    if p.is_dir():
        return load_minari(minari_data_dir(p), action_spec, name)
    if p.is_file():
        if is_minari_main_file(p):
            return load_minari(p.parent, action_spec, name)
        suffix = p.suffix.lower()
        if suffix == ".npz":
            arrays = read_npz(p, keys)
        elif suffix in (".hdf5", ".h5"):
            arrays = read_hdf5(p, keys)
        else:
            raise DataError(
                f"{p}: unknown dataset format {suffix!r}; expected .npz, .hdf5/.h5 or a Minari "
                "dataset directory"
            )
        return load_d4rl(arrays, str(p), action_spec, name or p.stem)
    if os.path.lexists(p):  # there, but neither a file nor a directory
        raise DataError(f"{p}: {_what_is(p)}, not a dataset file or directory")
    by_id = local_minari_data_dir(str(path))
    if by_id is not None:
        return load_minari(by_id, action_spec, name)
    raise DatasetNotFoundError(
        f"{path}: no such file or directory, and no local Minari dataset with that id under "
        f"{minari_root()}"
    )


def _what_is(path: Path) -> str:
    """What a path that exists but is no file or directory is, for the error naming it."""
    try:
        mode = path.stat().st_mode
    except OSError as e:  # a link whose target is missing, or a loop of links
        return f"a symbolic link that cannot be followed ({e.strerror})"
    if stat.S_ISFIFO(mode):
        return "a named pipe (FIFO)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "a special file"


def save_dataset(
    dataset: EpisodeDataset,
    path: PathLike,
    *,
    format: Format | None = None,
    env_spec: EnvSpec | None = None,
    observation_space: gym.spaces.Box | None = None,
) -> Path:
    """Validate ``dataset`` and write it to ``path``; returns the path written.

    ``format`` defaults from the path: ``.npz`` gives D4RL arrays in an npz (with
    ``next_observations``, ``timeouts`` and the action space, see :mod:`unrest.data.d4rl`),
    ``.hdf5``/``.h5`` the same arrays in an HDF5 file, anything else a Minari dataset
    directory that ``minari.load_dataset`` opens (its id is the path relative to the Minari root
    when the path lies under it, else ``unrest/`` and the directory name, ``-v0`` appended when
    it has no version; ``env_spec`` and ``observation_space``, of the env the data comes from,
    let Minari's ``recover_environment`` rebuild it and give the observation bounds). An
    episode that ends neither terminated nor truncated is written truncated.

    The output is built in a temporary sibling and renamed into place only when complete: a
    failure leaves no partial output and an existing dataset at ``path`` untouched. An existing
    file, or an existing Minari dataset directory (or empty directory), is replaced; any other
    existing directory is refused.
    """
    target = Path(path)
    fmt = format or format_from_path(target)
    if fmt not in (*_WRITERS, "minari"):
        raise DataError(f"{target}: unknown format {fmt!r}; expected npz, hdf5 or minari")
    if fmt != "minari" and target.is_dir():
        raise DataError(f"{target}: is a directory; cannot write a .{fmt} file there")
    validate_dataset(dataset)
    target.parent.mkdir(parents=True, exist_ok=True)
    if fmt != "npz":
        _check_room(dataset, target)
    if fmt == "minari":
        save_minari(dataset, target, env_spec, observation_space)
    else:
        _WRITERS[fmt](dataset, target)
    return target


def _check_room(dataset: EpisodeDataset, target: Path) -> None:
    """Refuse an HDF5 write (D4RL .hdf5, Minari) that would not fit the disk or the process's
    file-size limit: HDF5 crashes the process (a segmentation fault, no error) when it closes
    a file whose write failed, so the room is checked first. The estimate is generous: twice
    the arrays, plus HDF5's metadata per episode (Minari: about 18 KiB each)."""
    arrays = (
        a
        for ep in dataset.episodes
        for a in (ep.observations, ep.actions, ep.rewards, *ep.infos.values())
    )
    need = 2 * sum(a.nbytes for a in arrays) + (32 * dataset.n_episodes + 64) * 1024
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY and need > limit:
        raise DataError(
            f"{target}: writing it takes up to {need:,} bytes, past this process's file-size "
            f"limit of {limit:,} (ulimit -f); raise the limit or write a .npz"
        )
    free = shutil.disk_usage(target.parent).free
    if need > free:
        raise DataError(
            f"{target}: writing it takes up to {need:,} bytes, and its disk has {free:,} free"
        )


def format_from_path(path: Path) -> Format:
    """The format ``save_dataset`` writes to ``path``, or DataError for a suffix of another
    file format (``x.csv``): a Minari directory named like a file is not what was asked for.
    A suffix that starts with a digit is part of a version (``expert-v1.2``), not a format."""
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return "npz"
    if suffix in (".hdf5", ".h5"):
        return "hdf5"
    if suffix[1:2].isalpha():
        raise DataError(
            f"{path}: unknown dataset format {suffix!r}; write a .npz or .hdf5/.h5 file, or a "
            "Minari dataset directory (a path without a suffix)"
        )
    return "minari"


def describe_dataset(dataset: EpisodeDataset) -> dict[str, Any]:
    """Summary of ``dataset`` for ``unrest info``: sizes, action spec, lengths, returns, endings.

    Lengths are in steps, returns are undiscounted sums of rewards, shares are fractions of
    episodes in [0, 1].
    """
    lengths = np.array([len(ep) for ep in dataset.episodes], dtype=np.float64)
    returns = np.array([ep.total_reward for ep in dataset.episodes], dtype=np.float64)

    def stats(values: np.ndarray) -> dict[str, float]:
        return {
            "min": float(values.min()),
            "mean": float(values.mean()),
            "max": float(values.max()),
        }

    return {
        "name": dataset.name,
        "n_episodes": dataset.n_episodes,
        "n_transitions": len(dataset),
        "obs_dim": dataset.obs_dim,
        "action_spec": dataset.action_spec.to_json(),
        "episode_length": stats(lengths),
        "return": stats(returns),
        "share_terminated": float(np.mean([bool(ep.terminations[-1]) for ep in dataset.episodes])),
        "share_truncated": float(np.mean([bool(ep.truncations[-1]) for ep in dataset.episodes])),
    }

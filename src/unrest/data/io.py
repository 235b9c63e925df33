"""Reading, validating and writing offline datasets as :class:`EpisodeDataset`.

Formats
-------
D4RL arrays, ``.npz`` or ``.hdf5``/``.h5``: every transition of every episode back to back,
``N`` rows in all.

- ``observations`` ``[N, obs_dim]``; ``actions`` ``[N, act_dim]`` floats (Box) or ``[N]``
  integers (Discrete); ``rewards`` ``[N]``; ``terminals`` ``[N]`` (0/1); optional ``timeouts``
  ``[N]`` (0/1); optional ``next_observations`` ``[N, obs_dim]``. ``[N, 1]`` rewards and flags
  are accepted and squeezed.
- optional ``infos/<key>`` ``[N, ...]``: per-step extras, read into ``Episode.infos[key]``.
- optional ``action_low``/``action_high`` ``[act_dim]`` or ``action_n`` (a scalar): the action
  space, written by :func:`save_dataset` so that a round trip keeps it.

An episode ends at a row where ``terminals`` or ``timeouts`` is set; the rows after the last
such row form a final episode that counts as truncated. The observation after an episode's
last action is ``next_observations`` at its last row when the file has ``next_observations``;
otherwise the file does not hold it, and the episode's last observation is repeated in its
place (only the first ``T`` observations are used downstream).

Minari datasets: a dataset directory (holding ``data/metadata.json`` and
``data/main_data.hdf5``), its ``data/`` directory itself, or a dataset id such as
``unrest/toy-driving-v0`` resolved under the Minari root (``$MINARI_DATASETS_PATH``, else
``~/.minari/datasets``). Nothing is ever downloaded. Observations must be a flat ``Box``;
actions a flat ``Box`` or a ``Discrete`` starting at 0.

On every load
-------------
Episodes always end terminated or truncated: one that ends neither is marked truncated (it was
cut short). Episodes of fewer than 2 steps are skipped with a warning. Observations and rewards
become float32, Box actions float32 ``[T, act_dim]``, Discrete actions int64 ``[T]``. Anything
malformed raises :class:`DataError` naming the file, the key, the episode (counted from 0 in
file order, skipped episodes included) and the problem. Files are read without unpickling.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import h5py
import numpy as np

from unrest.data.episode import (
    ActionSpec,
    DataError,
    Episode,
    EpisodeDataset,
    action_spec_from_space,
    space_from_action_spec,
)

PathLike = str | os.PathLike[str]
Format = Literal["npz", "hdf5", "minari"]

# A Box action may exceed its bounds by this much (float32 rounding of the bounds and data).
BOX_TOLERANCE = 1e-6
# Episodes shorter than this carry no (state, next state) pair and are skipped on load.
MIN_EPISODE_STEPS = 2

_D4RL_REQUIRED = ("observations", "actions", "rewards", "terminals")
_D4RL_OPTIONAL = ("timeouts", "next_observations", "action_low", "action_high", "action_n")
_INFO_PREFIX = "infos/"
_NUMERIC_KINDS = "biuf"  # bool, signed, unsigned, float: everything else is rejected
_MINARI_DATA = "data"
_MINARI_METADATA = "metadata.json"
_MINARI_MAIN_FILE = "main_data.hdf5"
# Minari's dataset id, ``(namespace/)name-v(version)``, with the version it needs to parse one.
_MINARI_ID = re.compile(r"^(?:[-_\w][-_\w/]*[-_\w]+/)?[-_\w]+?-v\d+$")


class DatasetNotFoundError(DataError, FileNotFoundError):
    """No dataset at the path: both a :class:`DataError` and a :class:`FileNotFoundError`."""


# --------------------------------------------------------------------------------------------
# Loading


def load_dataset(
    path: PathLike, *, action_spec: ActionSpec | None = None, name: str | None = None
) -> EpisodeDataset:
    """Load and validate a D4RL ``.npz``/``.hdf5`` file or a local Minari dataset.

    ``action_spec`` overrides the action space the file declares or implies (Minari: its action
    space; D4RL: the stored ``action_*`` keys, else Discrete with ``n = max + 1`` for 1-D integer
    actions, else a Box spanning the data widened slightly); actions are checked against it.
    ``name`` defaults to the file stem or the Minari dataset id.
    """
    p = Path(path)
    if p.is_dir():
        return _load_minari(_minari_data_dir(p), action_spec, name)
    if p.is_file():
        if p.name == _MINARI_MAIN_FILE and (p.parent / _MINARI_METADATA).is_file():
            return _load_minari(p.parent, action_spec, name)
        suffix = p.suffix.lower()
        if suffix == ".npz":
            arrays = _read_npz(p)
        elif suffix in (".hdf5", ".h5"):
            arrays = _read_hdf5(p)
        else:
            raise DataError(
                f"{p}: unknown dataset format {suffix!r}; expected .npz, .hdf5/.h5 or a Minari "
                "dataset directory"
            )
        return _load_d4rl(arrays, str(p), action_spec, name or p.stem)
    root = minari_root()
    by_id = root / str(path) / _MINARI_DATA
    if _MINARI_ID.match(str(path)) and by_id.is_dir():
        return _load_minari(by_id, action_spec, name)
    raise DatasetNotFoundError(
        f"{path}: no such file or directory, and no local Minari dataset with that id under {root}"
    )


def minari_root() -> Path:
    """Where Minari keeps local datasets; unlike minari's own helper, this creates nothing."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env else Path.home() / ".minari" / "datasets"


@dataclass
class _Flat:
    """All episodes back to back, as the vectorised checks see them.

    Rows are transitions (``N`` in all), episode ``e`` holding rows ``starts[e]`` to
    ``starts[e] + lengths[e] - 1``.
    """

    states: np.ndarray  # [N, obs_dim] float32, the observations acted on
    finals: np.ndarray  # [E, obs_dim] float32, the observation after each episode's last action
    actions: np.ndarray  # [N, act_dim] or [N], as read; converted by _convert_actions
    rewards: np.ndarray  # [N] float32
    starts: np.ndarray  # [E] int64
    lengths: np.ndarray  # [E] int64
    terminated: np.ndarray  # [E] bool, whether each episode ends terminated
    truncated: np.ndarray  # [E] bool
    infos: list[dict[str, np.ndarray]] = field(default_factory=list)  # per episode, [T, ...]


def _locate(flat_starts: np.ndarray, row: int) -> str:
    episode = int(np.searchsorted(flat_starts, row, side="right")) - 1
    return f"episode {episode}, step {row - int(flat_starts[episode])} (row {row})"


def _first_bad_row(bad: np.ndarray) -> int | None:
    """Index of the first row of ``bad`` (``[N, ...]`` bools) with any True, else None."""
    rows = bad.reshape(bad.shape[0], -1).any(axis=1) if bad.ndim > 1 else bad
    if not rows.any():
        return None
    return int(np.argmax(rows))


def _require_numeric(src: str, key: str, array: np.ndarray, where: str = "") -> None:
    if array.dtype.kind not in _NUMERIC_KINDS:
        raise DataError(
            f"{src}: {key}{where}: dtype {array.dtype} is not numeric (need bool, int or float)"
        )


def _float32_unchecked(array: np.ndarray) -> np.ndarray:
    """``array`` as float32; values beyond float32's range become inf, for a check to report."""
    with np.errstate(over="ignore"):
        return array.astype(np.float32, copy=False)


def _as_float32(src: str, key: str, array: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """``array`` as float32, rejecting NaN and inf (values beyond float32's range become inf)."""
    out = _float32_unchecked(array)
    row = _first_bad_row(~np.isfinite(out))
    if row is not None:
        raise DataError(f"{src}: {key}: {_locate(starts, row)}: NaN or infinite value")
    return out


def _check_finals(src: str, key: str, flat: _Flat) -> None:
    bad = ~np.isfinite(flat.finals).all(axis=1)
    if bad.any():
        e = int(np.argmax(bad))
        raise DataError(
            f"{src}: {key}: episode {e}, step {int(flat.lengths[e])} (the observation after the "
            "last action): NaN or infinite value"
        )


def _convert_actions(
    src: str, key: str, actions: np.ndarray, spec: ActionSpec, starts: np.ndarray
) -> np.ndarray:
    """Actions as the episodes store them, checked against ``spec``.

    Returns float32 ``[N, dim]`` for a Box, int64 ``[N]`` for a Discrete spec; raises
    :class:`DataError` naming the first bad episode and step.
    """
    _require_numeric(src, key, actions)
    n = actions.shape[0]
    if spec.is_discrete:
        if actions.ndim == 2 and actions.shape[1] == 1:
            actions = actions[:, 0]
        if actions.ndim != 1:
            raise DataError(f"{src}: {key}: a Discrete action needs shape [N], got {actions.shape}")
        values = actions
        if actions.dtype.kind == "f":
            values = _as_float32(src, key, actions, starts)
            row = _first_bad_row(values != np.round(values))
            if row is not None:
                raise DataError(
                    f"{src}: {key}: {_locate(starts, row)}: Discrete action {values[row]} is not "
                    "a whole number"
                )
        # Range before the cast to int64, which would wrap values beyond its range.
        row = _first_bad_row((values < 0) | (values >= spec.n))
        if row is not None:
            raise DataError(
                f"{src}: {key}: {_locate(starts, row)}: action {values[row]} outside the Discrete "
                f"range 0..{spec.n - 1}"
            )
        return values.astype(np.int64)
    if actions.ndim == 1 and spec.dim == 1:
        actions = actions.reshape(n, 1)
    if actions.ndim != 2 or actions.shape[1] != spec.dim:
        raise DataError(
            f"{src}: {key}: a Box action of dim {spec.dim} needs shape [N, {spec.dim}], got "
            f"{actions.shape}"
        )
    out = _as_float32(src, key, actions, starts)
    low = np.asarray(spec.low) - BOX_TOLERANCE
    high = np.asarray(spec.high) + BOX_TOLERANCE
    row = _first_bad_row((out < low) | (out > high))
    if row is not None:
        dims = np.flatnonzero((out[row] < low) | (out[row] > high))
        raise DataError(
            f"{src}: {key}: {_locate(starts, row)}: action {out[row].tolist()} outside the Box "
            f"bounds in dims {dims.tolist()} (low {list(spec.low)}, high {list(spec.high)})"
        )
    return out


def _episodes_from_flat(src: str, flat: _Flat, actions: np.ndarray) -> list[Episode]:
    """Cut the flat arrays into episodes, skipping (with a warning) those too short to use."""
    lengths = flat.lengths
    short = np.flatnonzero(lengths < MIN_EPISODE_STEPS)
    if short.size == lengths.size:
        raise DataError(
            f"{src}: no episode left: all {lengths.size} episodes are shorter than "
            f"{MIN_EPISODE_STEPS} steps"
        )
    if short.size:
        shown = ", ".join(str(e) for e in short[:20]) + (", ..." if short.size > 20 else "")
        warnings.warn(
            f"{src}: skipped {short.size} of {lengths.size} episodes shorter than "
            f"{MIN_EPISODE_STEPS} steps (episodes {shown})",
            stacklevel=3,
        )
    keep = lengths >= MIN_EPISODE_STEPS
    episodes = []
    for e in np.flatnonzero(keep):
        s, t = int(flat.starts[e]), int(lengths[e])
        observations = np.empty((t + 1, flat.states.shape[1]), dtype=np.float32)
        observations[:t] = flat.states[s : s + t]
        observations[t] = flat.finals[e]
        terminations = np.zeros(t, dtype=bool)
        truncations = np.zeros(t, dtype=bool)
        terminations[-1] = flat.terminated[e]
        # An episode that ends neither terminated nor truncated was cut short: truncated.
        truncations[-1] = flat.truncated[e] or not flat.terminated[e]
        episodes.append(
            Episode(
                observations=observations,
                actions=actions[s : s + t],
                rewards=flat.rewards[s : s + t],
                terminations=terminations,
                truncations=truncations,
                infos=flat.infos[e] if flat.infos else {},
            )
        )
    return episodes


# --------------------------------------------------------------------------------------------
# D4RL arrays


def _wrap_read_errors(
    path: Path, read: Callable[[], dict[str, np.ndarray]]
) -> dict[str, np.ndarray]:
    if path.stat().st_size == 0:
        raise DataError(f"{path}: the file is empty (0 bytes)")
    try:
        return read()
    except DataError:
        raise
    except Exception as e:  # whatever a damaged file makes numpy, zipfile or h5py raise
        raise DataError(
            f"{path}: cannot read the file, truncated or corrupt? ({type(e).__name__}: {e})"
        ) from e


def _wanted(key: str) -> bool:
    return key in _D4RL_REQUIRED or key in _D4RL_OPTIONAL or key.startswith(_INFO_PREFIX)


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    def read() -> dict[str, np.ndarray]:
        loaded = np.load(path, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise DataError(f"{path}: not an .npz archive (a single .npy array?)")
        with loaded as archive:
            arrays = {}
            for key in archive.files:
                if _wanted(key):
                    try:
                        arrays[key] = np.asarray(archive[key])
                    except ValueError as e:  # object arrays refuse to load without pickle
                        raise DataError(f"{path}: {key}: cannot be read ({e})") from e
            return arrays

    return _wrap_read_errors(path, read)


def _read_hdf5(path: Path) -> dict[str, np.ndarray]:
    def read() -> dict[str, np.ndarray]:
        arrays = {}
        with h5py.File(path, "r") as f:
            for key in (*_D4RL_REQUIRED, *_D4RL_OPTIONAL):
                if key in f:
                    arrays[key] = _hdf5_array(path, key, f[key])
            infos = f.get("infos")
            if isinstance(infos, h5py.Group):
                for key, item in infos.items():
                    arrays[_INFO_PREFIX + key] = _hdf5_array(path, _INFO_PREFIX + key, item)
        return arrays

    return _wrap_read_errors(path, read)


def _hdf5_array(path: Path, key: str, item: object) -> np.ndarray:
    if not isinstance(item, h5py.Dataset):
        raise DataError(
            f"{path}: {key}: expected an array (h5py Dataset), got {type(item).__name__}"
        )
    # Check before reading: strings and compounds must not be decoded at all.
    _require_numeric(str(path), key, np.empty(0, dtype=item.dtype))
    return np.asarray(item[()])


def _d4rl_column(src: str, arrays: Mapping[str, np.ndarray], key: str, n: int) -> np.ndarray:
    """A per-row key as ``[N]``, accepting ``[N, 1]``."""
    array = arrays[key]
    _require_numeric(src, key, array)
    if array.ndim == 2 and array.shape[1] == 1:
        array = array[:, 0]
    if array.ndim != 1 or array.shape[0] != n:
        raise DataError(
            f"{src}: {key}: shape {array.shape} does not match observations ({n} rows): need [{n}]"
        )
    return array


def _d4rl_flags(src: str, arrays: Mapping[str, np.ndarray], key: str, n: int) -> np.ndarray:
    if key not in arrays:
        return np.zeros(n, dtype=bool)
    flags = _d4rl_column(src, arrays, key, n)
    bad = (flags != 0) & (flags != 1)
    if bad.any():
        row = int(np.argmax(bad))
        raise DataError(f"{src}: {key}: row {row}: value {flags[row]} is not 0/1 (or a bool)")
    return flags.astype(bool)


def _stored_action_spec(src: str, arrays: Mapping[str, np.ndarray]) -> ActionSpec | None:
    try:
        if "action_n" in arrays:
            n = arrays["action_n"]
            _require_numeric(src, "action_n", n)
            if n.shape != () or n.dtype.kind not in "iu":
                raise DataError(f"{src}: action_n: need an integer scalar, got {n.dtype} {n.shape}")
            return ActionSpec(kind="discrete", dim=1, n=int(n))
        if "action_low" in arrays or "action_high" in arrays:
            bounds = []
            for key in ("action_low", "action_high"):
                if key not in arrays:
                    raise DataError(f"{src}: {key}: missing (the file has only one Box bound)")
                _require_numeric(src, key, arrays[key])
                if arrays[key].ndim != 1:
                    raise DataError(f"{src}: {key}: need shape [act_dim], got {arrays[key].shape}")
                bounds.append(tuple(float(v) for v in arrays[key]))
            return ActionSpec(kind="box", dim=len(bounds[0]), low=bounds[0], high=bounds[1])
    except DataError as e:
        message = str(e)
        raise DataError(message if message.startswith(src) else f"{src}: {message}") from e
    return None


def _infer_action_spec(src: str, actions: np.ndarray, starts: np.ndarray) -> ActionSpec:
    """Discrete ``n = max + 1`` for integer ``[N]`` actions, else a Box around the data."""
    _require_numeric(src, "actions", actions)
    if actions.dtype.kind in "biu" and (actions.ndim == 1 or actions.shape[1:] == (1,)):
        return ActionSpec(kind="discrete", dim=1, n=max(2, int(actions.max()) + 1))
    if actions.ndim == 1:
        actions = actions.reshape(-1, 1)
    if actions.ndim != 2:
        raise DataError(f"{src}: actions: need shape [N, act_dim] or [N], got {actions.shape}")
    values = _as_float32(src, "actions", actions, starts).astype(np.float64)
    low, high = values.min(axis=0), values.max(axis=0)
    # Widen so that the data sits strictly inside and a constant dimension still has low < high.
    pad = 1e-3 * (high - low) + 1e-6 * np.maximum(1.0, np.maximum(np.abs(low), np.abs(high)))
    return ActionSpec(
        kind="box",
        dim=values.shape[1],
        low=tuple(float(v) for v in low - pad),
        high=tuple(float(v) for v in high + pad),
    )


def _load_d4rl(
    arrays: dict[str, np.ndarray], src: str, action_spec: ActionSpec | None, name: str
) -> EpisodeDataset:
    missing = [key for key in _D4RL_REQUIRED if key not in arrays]
    if missing:
        raise DataError(f"{src}: missing key(s) {', '.join(missing)} (has {sorted(arrays)})")
    observations = arrays["observations"]
    _require_numeric(src, "observations", observations)
    if observations.ndim != 2:
        raise DataError(f"{src}: observations: need shape [N, obs_dim], got {observations.shape}")
    n, obs_dim = observations.shape
    if n == 0:
        raise DataError(f"{src}: observations: no transitions (0 rows), no episode")
    rewards = _d4rl_column(src, arrays, "rewards", n)
    terminals = _d4rl_flags(src, arrays, "terminals", n)
    timeouts = _d4rl_flags(src, arrays, "timeouts", n)
    actions = arrays["actions"]
    _require_numeric(src, "actions", actions)
    if actions.ndim not in (1, 2) or actions.shape[0] != n:
        raise DataError(
            f"{src}: actions: shape {actions.shape} does not fit observations ({n} rows): need "
            f"[{n}, act_dim] or [{n}]"
        )
    infos = {key: arrays[key] for key in arrays if key.startswith(_INFO_PREFIX)}
    for key, info in infos.items():
        _require_numeric(src, key, info)
        if info.ndim == 0 or info.shape[0] != n:
            raise DataError(
                f"{src}: {key}: shape {info.shape} does not match observations ({n} rows)"
            )

    ends = np.flatnonzero(terminals | timeouts)
    partial = ends.size == 0 or ends[-1] != n - 1
    if partial:
        ends = np.append(ends, n - 1)
    starts = np.concatenate([[0], ends[:-1] + 1]).astype(np.int64)
    truncated = timeouts[ends]
    truncated[-1] |= partial

    states = _as_float32(src, "observations", observations, starts)
    if "next_observations" in arrays:
        next_observations = arrays["next_observations"]
        _require_numeric(src, "next_observations", next_observations)
        if next_observations.shape != observations.shape:
            raise DataError(
                f"{src}: next_observations: shape {next_observations.shape} differs from "
                f"observations {observations.shape}"
            )
        finals = _as_float32(src, "next_observations", next_observations, starts)[ends]
    else:
        finals = states[ends]
    flat = _Flat(
        states=states,
        finals=finals,
        actions=actions,
        rewards=_as_float32(src, "rewards", rewards, starts),
        starts=starts,
        lengths=ends - starts + 1,
        terminated=terminals[ends],
        truncated=truncated,
    )
    if infos:
        flat.infos = [
            {key[len(_INFO_PREFIX) :]: info[s : e + 1] for key, info in infos.items()}
            for s, e in zip(starts, ends, strict=True)
        ]
    spec = (
        action_spec or _stored_action_spec(src, arrays) or _infer_action_spec(src, actions, starts)
    )
    converted = _convert_actions(src, "actions", actions, spec, starts)
    return EpisodeDataset(
        episodes=tuple(_episodes_from_flat(src, flat, converted)),
        obs_dim=int(obs_dim),
        action_spec=spec,
        name=name,
    )


# --------------------------------------------------------------------------------------------
# Minari


def _minari_data_dir(path: Path) -> Path:
    if (path / _MINARI_DATA).is_dir():
        return path / _MINARI_DATA
    if (path / _MINARI_METADATA).exists() or (path / _MINARI_MAIN_FILE).exists():
        return path
    raise DataError(
        f"{path}: a directory but not a Minari dataset: expected {_MINARI_DATA}/{_MINARI_METADATA} "
        f"and {_MINARI_DATA}/{_MINARI_MAIN_FILE} (or those two files directly)"
    )


def _read_minari_metadata(data_dir: Path) -> dict[str, Any]:
    path = data_dir / _MINARI_METADATA
    if not path.is_file():
        raise DataError(f"{path}: missing: a Minari dataset needs its metadata file")
    try:
        metadata = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"{path}: broken metadata, not valid JSON ({e})") from e
    if not isinstance(metadata, dict):
        raise DataError(f"{path}: broken metadata: expected a JSON object")
    for key in ("dataset_id", "minari_version", "data_format"):
        if not isinstance(metadata.get(key), str):
            raise DataError(f"{path}: broken metadata: key {key!r} missing or not a string")
    if "observation_space" not in metadata or "action_space" not in metadata:
        raise DataError(
            f"{path}: broken metadata: keys 'observation_space' and 'action_space' are needed "
            "(recreating them from an env spec would mean building the env)"
        )
    if metadata["data_format"] == "hdf5" and not (data_dir / _MINARI_MAIN_FILE).is_file():
        raise DataError(f"{data_dir / _MINARI_MAIN_FILE}: missing: the Minari data file")
    return metadata


def _minari_observation_dim(src: str, space: gym.Space[Any]) -> int:
    if isinstance(space, gym.spaces.Dict):
        raise DataError(
            f"{src}: observation space is a Dict ({list(space.spaces)}); only flat Box "
            "observations are supported (flatten them, e.g. with FlattenObservation, first)"
        )
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise DataError(
            f"{src}: observation space {space}: only flat Box observations, shape [obs_dim], "
            "are supported"
        )
    return int(space.shape[0])


def _minari_episode_arrays(
    src: str, index: int, episode: Any, obs_dim: int
) -> tuple[np.ndarray, ...]:
    """(observations, actions, rewards, terminations, truncations) of one episode, checked."""
    where = f" episode {index}"
    arrays = []
    for key in ("observations", "actions", "rewards", "terminations", "truncations"):
        value = getattr(episode, key)
        if not isinstance(value, np.ndarray):
            raise DataError(f"{src}: {key}:{where}: expected an array, got {type(value).__name__}")
        _require_numeric(src, key, value, f":{where}")
        arrays.append(value)
    observations, actions, rewards, terminations, truncations = arrays
    t = rewards.shape[0] if rewards.ndim == 1 else -1
    if t < 1:
        raise DataError(f"{src}: rewards:{where}: need shape [T] with T >= 1, got {rewards.shape}")
    if observations.ndim != 2:
        raise DataError(
            f"{src}: observations:{where}: need shape [T + 1, obs_dim], got {observations.shape}"
        )
    if observations.shape[1] != obs_dim:
        raise DataError(
            f"{src}: observations:{where}: obs dim {observations.shape[1]} differs from "
            f"{obs_dim} (the observation space and the episodes before)"
        )
    if observations.shape[0] != t + 1:
        raise DataError(
            f"{src}: observations:{where}: {observations.shape[0]} rows, need T + 1 = {t + 1}"
        )
    if actions.ndim not in (1, 2) or actions.shape[0] != t:
        raise DataError(
            f"{src}: actions:{where}: shape {actions.shape}, need [{t}, act_dim] or [{t}]"
        )
    for key, flags in (("terminations", terminations), ("truncations", truncations)):
        if flags.shape != (t,):
            raise DataError(f"{src}: {key}:{where}: shape {flags.shape}, need [{t}]")
        early = np.flatnonzero(flags[:-1])
        if early.size:
            raise DataError(
                f"{src}: {key}:{where}, step {early[0]}: set before the last step {t - 1}"
            )
    return observations, actions, rewards, terminations, truncations


def _minari_infos(infos: object, t: int) -> dict[str, np.ndarray]:
    """The flat numeric per-step infos of an episode, as ``[T, ...]`` arrays.

    Minari's collector records the reset info too, ``T + 1`` rows: its first row is dropped so
    that row ``t`` is the info of step ``t``. Nested or non-numeric infos are left out.
    """
    if not isinstance(infos, dict):
        return {}
    out = {}
    for key, value in infos.items():
        if isinstance(value, np.ndarray) and value.dtype.kind in _NUMERIC_KINDS and value.ndim:
            if value.shape[0] == t + 1:
                out[key] = value[1:]
            elif value.shape[0] == t:
                out[key] = value
    return out


def _iterate_checked(src: str, episodes: Iterator[Any]) -> Iterator[tuple[int, Any]]:
    """``enumerate(episodes)``, turning a failure to read episode ``i`` into a DataError."""
    index = 0
    while True:
        try:
            episode = next(episodes)
        except StopIteration:
            return
        except Exception as e:  # h5py/minari errors on a damaged data file
            raise DataError(
                f"{src}: episode {index}: cannot be read ({type(e).__name__}: {e})"
            ) from e
        yield index, episode
        index += 1


def _load_minari(
    data_dir: Path, action_spec: ActionSpec | None, name: str | None
) -> EpisodeDataset:
    from minari import MinariDataset

    metadata = _read_minari_metadata(data_dir)
    src = str(data_dir.parent if data_dir.name == _MINARI_DATA else data_dir)
    try:
        minari_dataset = MinariDataset(data_dir)
    except Exception as e:  # minari asserts and raises freely on bad metadata
        raise DataError(
            f"{data_dir / _MINARI_METADATA}: broken metadata, Minari cannot open the dataset "
            f"({type(e).__name__}: {e})"
        ) from e
    obs_dim = _minari_observation_dim(src, minari_dataset.observation_space)
    try:
        spec = action_spec or action_spec_from_space(minari_dataset.action_space)
    except DataError as e:
        raise DataError(f"{src}: {e}") from e

    episodes = [episode for _, episode in _iterate_checked(src, minari_dataset.iterate_episodes())]
    per_episode = [_minari_episode_arrays(src, i, e, obs_dim) for i, e in enumerate(episodes)]
    if not per_episode:
        raise DataError(f"{src}: the dataset holds no episode")
    observations, actions, rewards, terminations, truncations = zip(*per_episode, strict=True)
    lengths = np.array([r.shape[0] for r in rewards], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    flat = _Flat(
        states=_as_float32(
            src, "observations", np.concatenate([o[:-1] for o in observations]), starts
        ),
        finals=_float32_unchecked(np.stack([o[-1] for o in observations])),
        actions=np.concatenate(actions),
        rewards=_as_float32(src, "rewards", np.concatenate(rewards), starts),
        starts=starts,
        lengths=lengths,
        terminated=np.array([bool(f[-1]) for f in terminations]),
        truncated=np.array([bool(f[-1]) for f in truncations]),
    )
    _check_finals(src, "observations", flat)
    converted = _convert_actions(src, "actions", flat.actions, spec, starts)
    flat.infos = [_minari_infos(e.infos, int(t)) for e, t in zip(episodes, lengths, strict=True)]
    return EpisodeDataset(
        episodes=tuple(_episodes_from_flat(src, flat, converted)),
        obs_dim=obs_dim,
        action_spec=spec,
        name=name or str(metadata["dataset_id"]),
    )


# --------------------------------------------------------------------------------------------
# Writing


def validate_dataset(dataset: EpisodeDataset) -> None:
    """Check ``dataset`` against the :class:`Episode` contract and its action spec.

    Shapes and dtypes per episode, then (vectorised over all transitions) NaN/inf in
    observations, actions and rewards and actions outside the spec; raises :class:`DataError`
    naming the key and episode. :func:`save_dataset` runs this before writing anything.
    """
    src, spec, obs_dim = dataset.name, dataset.action_spec, dataset.obs_dim
    for i, ep in enumerate(dataset.episodes):
        where = f" episode {i}"
        arrays = {
            "observations": ep.observations,
            "actions": ep.actions,
            "rewards": ep.rewards,
            "terminations": ep.terminations,
            "truncations": ep.truncations,
        }
        for key, value in arrays.items():
            if not isinstance(value, np.ndarray):
                raise DataError(
                    f"{src}: {key}:{where}: expected an array, got {type(value).__name__}"
                )
            _require_numeric(src, key, value, f":{where}")
        t = ep.rewards.shape[0] if ep.rewards.ndim == 1 else 0
        if t < 1:
            raise DataError(
                f"{src}: rewards:{where}: need shape [T] with T >= 1, got {ep.rewards.shape}"
            )
        if ep.observations.shape != (t + 1, obs_dim):
            raise DataError(
                f"{src}: observations:{where}: shape {ep.observations.shape}, need "
                f"[T + 1, obs_dim] = [{t + 1}, {obs_dim}]"
            )
        want = (t,) if spec.is_discrete else (t, spec.dim)
        if ep.actions.shape != want:
            raise DataError(f"{src}: actions:{where}: shape {ep.actions.shape}, need {list(want)}")
        for key in ("terminations", "truncations"):
            flags = arrays[key]
            if flags.shape != (t,) or flags.dtype != np.bool_:
                raise DataError(
                    f"{src}: {key}:{where}: need bool [{t}], got {flags.dtype} {flags.shape}"
                )
            early = np.flatnonzero(flags[:-1])
            if early.size:
                raise DataError(f"{src}: {key}:{where}, step {early[0]}: set before the last step")
        for key, info in ep.infos.items():
            if not isinstance(info, np.ndarray) or info.ndim == 0 or info.shape[0] != t:
                raise DataError(f"{src}: infos/{key}:{where}: need an array [{t}, ...]")
            _require_numeric(src, f"infos/{key}", info, f":{where}")
    lengths = np.array([len(ep) for ep in dataset.episodes], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    flat = _Flat(
        states=_as_float32(
            src, "observations", np.concatenate([ep.states for ep in dataset.episodes]), starts
        ),
        finals=np.stack([ep.observations[-1] for ep in dataset.episodes]),
        actions=np.concatenate([ep.actions for ep in dataset.episodes]),
        rewards=_as_float32(
            src, "rewards", np.concatenate([ep.rewards for ep in dataset.episodes]), starts
        ),
        starts=starts,
        lengths=lengths,
        terminated=np.zeros(lengths.size, dtype=bool),
        truncated=np.zeros(lengths.size, dtype=bool),
    )
    _check_finals(src, "observations", flat)
    _convert_actions(src, "actions", flat.actions, spec, starts)


def save_dataset(dataset: EpisodeDataset, path: PathLike, *, format: Format | None = None) -> Path:
    """Validate ``dataset`` and write it to ``path``; returns the path written.

    ``format`` defaults from the path: ``.npz`` gives D4RL arrays in an npz (with
    ``next_observations``, ``timeouts`` and the action space, see the module docstring),
    ``.hdf5``/``.h5`` the same arrays in an HDF5 file, anything else a Minari dataset
    directory that ``minari.load_dataset`` opens (its id is the path relative to the Minari root
    when the path lies under it, else the directory name, ``-v0`` appended when it has no
    version). An episode that ends neither terminated nor truncated is written truncated.

    The output is built in a temporary sibling and renamed into place only when complete: a
    failure leaves no partial output and an existing dataset at ``path`` untouched. An existing
    file, or an existing Minari dataset directory (or empty directory), is replaced; any other
    existing directory is refused.
    """
    target = Path(path)
    fmt = format or _format_from_path(target)
    if fmt not in ("npz", "hdf5", "minari"):
        raise DataError(f"{target}: unknown format {fmt!r}; expected npz, hdf5 or minari")
    if fmt != "minari" and target.is_dir():
        raise DataError(f"{target}: is a directory; cannot write a .{fmt} file there")
    validate_dataset(dataset)
    target.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "minari":
        _replace_dir(target, lambda tmp: _write_minari(dataset, tmp, _minari_id_for(target)))
    else:
        writer = _write_npz if fmt == "npz" else _write_hdf5
        _replace_file(target, lambda tmp: writer(_d4rl_arrays(dataset), tmp))
    return target


def _format_from_path(path: Path) -> Format:
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return "npz"
    if suffix in (".hdf5", ".h5"):
        return "hdf5"
    return "minari"


def _d4rl_arrays(dataset: EpisodeDataset) -> dict[str, np.ndarray]:
    episodes = dataset.episodes
    # Every episode ends with a flag (_truncations), else it would merge with the next on load.
    terminals = np.concatenate([ep.terminations for ep in episodes])
    timeouts = np.concatenate([_truncations(ep) for ep in episodes])
    arrays = {
        "observations": np.concatenate([ep.states for ep in episodes]),
        "next_observations": np.concatenate([ep.observations[1:] for ep in episodes]),
        "actions": np.concatenate([ep.actions for ep in episodes]),
        "rewards": np.concatenate([ep.rewards for ep in episodes]),
        "terminals": terminals,
        "timeouts": timeouts,
    }
    spec = dataset.action_spec
    if spec.is_discrete:
        arrays["action_n"] = np.asarray(spec.n, dtype=np.int64)
    else:
        arrays["action_low"] = np.asarray(spec.low, dtype=np.float64)
        arrays["action_high"] = np.asarray(spec.high, dtype=np.float64)
    common = set.intersection(*(set(ep.infos) for ep in episodes))
    dropped = set().union(*(set(ep.infos) for ep in episodes)) - common
    if dropped:
        warnings.warn(
            f"{dataset.name}: infos {sorted(dropped)} are missing from some episodes and are not "
            "written (D4RL arrays need them on every row)",
            stacklevel=3,
        )
    for key in sorted(common):
        arrays[_INFO_PREFIX + key] = np.concatenate([ep.infos[key] for ep in episodes])
    return arrays


def _write_npz(arrays: dict[str, np.ndarray], tmp: Path) -> None:
    # A file object, not a name: np.savez would append ".npz" to a temporary name.
    with open(tmp, "wb") as f:
        savez: Callable[..., None] = np.savez  # its stubs type **kwds as its own bool options
        savez(f, allow_pickle=False, **arrays)
        f.flush()
        os.fsync(f.fileno())


def _write_hdf5(arrays: dict[str, np.ndarray], tmp: Path) -> None:
    with h5py.File(tmp, "w") as f:
        for key, array in arrays.items():
            f.create_dataset(key, data=array)  # "infos/<key>" creates the infos group


def _replace_file(target: Path, write: Callable[[Path], None]) -> None:
    fd, name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _replace_dir(target: Path, write: Callable[[Path], None]) -> None:
    if target.exists() and not _is_replaceable_dir(target):
        raise DataError(
            f"{target}: exists and is not a Minari dataset or an empty directory; refusing to "
            "replace it"
        )
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp"))
    try:
        write(tmp)
        if target.exists():
            # rename() may replace only an empty directory: move the old dataset aside first,
            # and put it back if the new one cannot take its place.
            old = Path(
                tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".old")
            )
            os.replace(target, old)
            try:
                os.replace(tmp, target)
            except BaseException:
                os.replace(old, target)
                raise
            shutil.rmtree(old)
        else:
            os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _is_replaceable_dir(path: Path) -> bool:
    if not path.is_dir():
        return False
    return not any(path.iterdir()) or (path / _MINARI_DATA / _MINARI_METADATA).is_file()


def _minari_id_for(target: Path) -> str:
    try:
        rel = target.resolve().relative_to(minari_root().resolve()).as_posix()
    except ValueError:
        rel = target.name
    if _MINARI_ID.match(rel):
        return rel
    base = re.sub(r"[^-\w]", "_", target.name) or "dataset"
    return base if _MINARI_ID.match(base) else f"{base}-v0"


def _truncations(ep: Episode) -> np.ndarray:
    """``ep.truncations``, set at the last step if the episode ends neither way (cut short)."""
    truncations = ep.truncations.copy()
    truncations[-1] |= not ep.terminations[-1]
    return truncations


def _write_minari(dataset: EpisodeDataset, tmp: Path, dataset_id: str) -> None:
    """Write through Minari's storage API: no env, no collector (which would need JAX)."""
    import minari
    from minari.data_collector import EpisodeBuffer
    from minari.dataset.minari_storage import MinariStorage

    storage = MinariStorage.new(
        tmp / _MINARI_DATA,
        observation_space=gym.spaces.Box(-np.inf, np.inf, (dataset.obs_dim,), np.float32),
        action_space=space_from_action_spec(dataset.action_spec),
        data_format="hdf5",
    )
    storage.update_metadata(
        {
            "dataset_id": dataset_id,
            "minari_version": minari.__version__,
            "algorithm_name": "unrest",
            "description": f"{dataset.name}, written by unrest",
        }
    )
    storage.update_episodes(
        [
            EpisodeBuffer(
                id=i,
                observations=ep.observations,
                actions=ep.actions,
                rewards=ep.rewards,
                terminations=ep.terminations,
                truncations=_truncations(ep),
                infos=dict(ep.infos) or None,
            )
            for i, ep in enumerate(dataset.episodes)
        ]
    )


# --------------------------------------------------------------------------------------------
# Summary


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

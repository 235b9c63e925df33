"""Malformed datasets: each read by `info` and by `fit` (which must not create its run)."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np

from tests.reliability.hostile.kit import FIT, Base, Case, _copy, _nothing, _with_data


def _npz(edit: Callable[[dict[str, np.ndarray]], None]) -> Callable[[Path, Base], None]:
    def setup(d: Path, b: Base) -> None:
        with np.load(b.npz) as f:
            arrays = {k: f[k] for k in f.files}
        edit(arrays)
        np.savez(d / "data.npz", **arrays)  # type: ignore[arg-type]

    return setup


def _bytes(make: Callable[[bytes], bytes], src: str = "npz", name: str = "data.npz"):
    def setup(d: Path, b: Base) -> None:
        (d / name).write_bytes(make(getattr(b, src).read_bytes()))

    return setup


def _drop(key: str) -> Callable[[dict[str, np.ndarray]], None]:
    return lambda a: a.pop(key)


def _set(
    key: str, f: Callable[[np.ndarray], np.ndarray]
) -> Callable[[dict[str, np.ndarray]], None]:
    def edit(a: dict[str, np.ndarray]) -> None:
        a[key] = f(a[key])

    return edit


def _poison(value: float) -> Callable[[np.ndarray], np.ndarray]:
    def f(x: np.ndarray) -> np.ndarray:
        x = x.astype(np.float32).copy()
        x.flat[len(x.flat) // 2] = value
        return x

    return f


def _all(edit: Callable[[dict[str, np.ndarray]], None]) -> Callable[[dict[str, np.ndarray]], None]:
    """The edit applied to every per-step array (to make the whole dataset empty, say)."""

    def each(a: dict[str, np.ndarray]) -> None:
        for k in list(a):
            if k not in ("action_low", "action_high", "env_id"):
                edit({k: a[k]})
                a[k] = a[k][:0]

    return each


NPZ_EDITS: dict[str, tuple[Callable[[dict[str, np.ndarray]], None], str]] = {
    **{
        f"no {k}": (_drop(k), "refuse") for k in ("observations", "actions", "rewards", "terminals")
    },
    "no timeouts": (_drop("timeouts"), "accept"),  # D4RL files without timeouts exist
    "no infos": (_drop("infos/revealed"), "accept"),
    **{
        f"nan in {k}": (_set(k, _poison(np.nan)), "refuse")
        for k in ("observations", "actions", "rewards")
    },
    **{f"inf in {k}": (_set(k, _poison(np.inf)), "refuse") for k in ("observations", "rewards")},
    "observations as strings": (_set("observations", lambda x: x.astype(str)), "refuse"),
    "rewards complex": (_set("rewards", lambda x: x.astype(np.complex64)), "refuse"),
    "terminals as 0.5": (_set("terminals", lambda x: np.full(x.shape, 0.5)), "refuse"),
    "rewards one short": (_set("rewards", lambda x: x[:-1]), "refuse"),
    "actions one short": (_set("actions", lambda x: x[:-1]), "refuse"),
    "observations 1-d": (_set("observations", lambda x: x[:, 0]), "refuse"),
    "actions 3-d": (_set("actions", lambda x: x[:, :, None]), "refuse"),
    "rewards 2-d": (_set("rewards", lambda x: np.stack([x, x], 1)), "refuse"),
    "action bounds of another dim": (_set("action_low", lambda x: np.zeros(3)), "refuse"),
    "action low above high": (_set("action_low", lambda x: x + 10), "refuse"),
    "empty": (_all(lambda _: None), "refuse"),
    "no episode ends": (
        lambda a: a.update(
            terminals=np.zeros_like(a["terminals"]), timeouts=np.zeros_like(a["timeouts"])
        ),
        "refuse",
    ),
}

BYTE_EDITS: dict[str, tuple[Callable[[Path, Base], None], str]] = {
    "npz truncated to half": (_bytes(lambda x: x[: len(x) // 2]), "data.npz"),
    "npz of 100 bytes": (_bytes(lambda x: x[:100]), "data.npz"),
    "npz of 0 bytes": (_bytes(lambda _: b""), "data.npz"),
    "npz of random bytes": (_bytes(lambda _: os.urandom(4096)), "data.npz"),
    "npz that is text": (_bytes(lambda _: b"observations,actions\n1,2\n"), "data.npz"),
    "pickled object npz": (
        lambda d, _: np.savez(d / "data.npz", observations=np.array([{"a": 1}], dtype=object)),
        "data.npz",
    ),
    "hdf5 truncated": (_bytes(lambda x: x[: len(x) // 2], "h5", "data.hdf5"), "data.hdf5"),
    "hdf5 of 0 bytes": (_bytes(lambda _: b"", "h5", "data.hdf5"), "data.hdf5"),
    "csv file": (lambda d, _: (d / "data.csv").write_text("a,b\n1,2\n"), "data.csv"),
    "directory of junk": (
        lambda d, _: (d / "dd").mkdir() or (d / "dd" / "x").write_text("x"),
        "dd",
    ),
    "empty directory": (lambda d, _: (d / "dd").mkdir(), "dd"),
    "missing file": (_nothing, "nope.npz"),
    "unknown minari id": (_nothing, "someone/not-a-dataset-v0"),
}


def _h5(edit: Callable[[h5py.File], None]) -> Callable[[Path, Base], None]:
    def setup(d: Path, b: Base) -> None:
        _copy(b.h5, d / "data.hdf5")
        with h5py.File(d / "data.hdf5", "r+") as f:
            edit(f)

    return setup


def _h5_group(f: h5py.File) -> None:
    del f["observations"]
    f.create_group("observations")


H5_EDITS: dict[str, Callable[[h5py.File], None]] = {
    "hdf5 no rewards": lambda f: f.__delitem__("rewards"),
    "hdf5 observations a group": _h5_group,
    "hdf5 actions strings": lambda f: (
        f.__delitem__("actions"),
        f.create_dataset("actions", data=[b"x"] * 3),
    ),
}


def _minari(edit: Callable[[Path], None]) -> Callable[[Path, Base], None]:
    def setup(d: Path, b: Base) -> None:
        _copy(b.minari, d / "mds")
        edit(d / "mds" / "data")

    return setup


MINARI_EDITS: dict[str, Callable[[Path], None]] = {
    "minari no metadata": lambda p: (p / "metadata.json").unlink(),
    "minari metadata torn": lambda p: (p / "metadata.json").write_text('{"dataset_id": '),
    "minari metadata a list": lambda p: (p / "metadata.json").write_text("[]"),
    "minari no main data": lambda p: (p / "main_data.hdf5").unlink(),
    "minari main data truncated": lambda p: (p / "main_data.hdf5").write_bytes(
        (p / "main_data.hdf5").read_bytes()[:2000]
    ),
}

FLAG_EDITS: dict[str, tuple[str, ...]] = {
    "keys without =": ("--keys", "dones"),
    "keys empty name": ("--keys", "=terminals"),
    "keys unknown d4rl name": ("--keys", "foo=rewards"),
    "keys to a missing key": ("--keys", "rewards=nope"),
    "action low not numbers": ("--action-low", "a", "--action-high", "1"),
    "action low alone": ("--action-low", "-1"),
    "action bounds of 2 dims": ("--action-low", "-1,-1", "--action-high", "1,1"),
    "action low nan": ("--action-low", "nan", "--action-high", "1"),
    "action low above high flag": ("--action-low", "2", "--action-high", "1"),
}


def datasets() -> list[Case]:
    made: list[tuple[str, Callable[[Path, Base], None], str, str, tuple[str, ...]]] = []
    for name, (edit, expect) in NPZ_EDITS.items():
        made.append((name, _npz(edit), "data.npz", expect, ()))
    for name, (setup, path) in BYTE_EDITS.items():
        made.append((name, setup, path, "refuse", ()))
    for name, edit_h5 in H5_EDITS.items():
        made.append((name, _h5(edit_h5), "data.hdf5", "refuse", ()))
    for name, edit_dir in MINARI_EDITS.items():
        made.append((name, _minari(edit_dir), "mds", "refuse", ()))
    for name, flags in FLAG_EDITS.items():
        made.append((name, _with_data, "data.npz", "refuse", flags))
    cases = []
    for name, setup, path, expect, flags in made:
        cases.append(
            Case("dataset", f"info: {name}", setup, ("info", "--data", path, *flags), expect)
        )
        # An accepted fit writes its run; only refusals must leave the directory as it was.
        cases.append(
            Case(
                "dataset",
                f"fit: {name}",
                setup,
                (*FIT, "--data", path, "--out", "new", *flags),
                expect,
                creates=("new", "new/**"),
            )
        )
    return cases

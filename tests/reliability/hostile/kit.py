"""The hostile corpus's building blocks: the shared artefacts, a case, and setup helpers.

Hostile inputs for the CLI come in six families, each case with its outcome decided up front.

A case builds its files in an empty directory (the command's working directory) from a few
shared artefacts made once (``Base``), then names the argv to run. ``expect`` is "refuse" (the
house rule: one ``error:`` line, exit 2, nothing touched) or "accept" (the input is odd but
legitimate, so exit 0 is right); it is fixed here, never from what the probe saw.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import h5py
import numpy as np
from typer.testing import CliRunner

from unrest.cli import app

ENV = "unrest/ToyDriving-v0"
COLLECT_ONE = ("collect", "--env", ENV, "--episodes", "1", "--out")
"""One episode of the toy env collected into the path that follows."""
# Fits of a malformed dataset must refuse before the first step; one step keeps an accepted
# fit cheap where the data is legitimately odd.
FIT = ("fit", "--method", "dt", "--preset", "tiny", "--steps", "1", "--device", "cpu", "--quiet")
EVAL_RUN = ("evaluate", "--run", "run", "--env", ENV, "--episodes", "1", "--out", "ev.jsonl")
EVAL_EXPERT = ("evaluate", "--policy", "expert", "--env", ENV, "--quiet")


class Base:
    """The shared artefacts, each made once on first use under ``root`` (so a subset of the
    corpus pays only for what it reads): a collected dataset (.npz, .hdf5, Minari), a fitted dt
    run, and a finished results file of two expert episodes with its summary."""

    def __init__(self, root: Path) -> None:
        self.root = root

    @staticmethod
    def _cli(*argv: str | Path) -> None:
        result = CliRunner().invoke(app, [str(a) for a in argv])
        assert result.exit_code == 0, result.output

    @cached_property
    def npz(self) -> Path:
        self._cli(
            "collect", "--env", ENV, "--episodes", "4", "--out", self.root / "toy.npz", "--quiet"
        )
        return self.root / "toy.npz"

    @cached_property
    def h5(self) -> Path:
        path = self.root / "toy.hdf5"
        with np.load(self.npz) as f, h5py.File(path, "w") as h:
            for key in f.files:
                h.create_dataset(key, data=f[key])
        return path

    @cached_property
    def minari(self) -> Path:
        self._cli("collect", "--env", ENV, "--episodes", "2", "--out", self.root / "mds", "--quiet")
        return self.root / "mds"

    @cached_property
    def run(self) -> Path:
        self._cli(
            *FIT[:6],
            "4",
            *FIT[7:],
            "--data",
            self.npz,
            "--out",
            self.root / "run",
            "--set",
            "policy.train.checkpoint_every=2",
        )
        return self.root / "run"

    @cached_property
    def results(self) -> Path:
        self._cli(*EVAL_EXPERT, "--episodes", "2", "--out", self.root / "ev.jsonl")
        return self.root / "ev.jsonl"


@dataclass(frozen=True)
class Case:
    family: str
    name: str
    setup: Callable[[Path, Base], None]
    argv: tuple[str, ...]
    expect: str = "refuse"
    # Globs (relative to the case dir) the command may create or change when it succeeds.
    creates: tuple[str, ...] = ()
    # RLIMIT_FSIZE in bytes while the command runs (a full disk without root's way round it).
    fsize: int | None = None


def _nothing(_: Path, __: Base) -> None:
    pass


def _copy(src: Path, dst: Path) -> None:
    if src.is_dir():
        shutil.copytree(src, dst, symlinks=True)
    else:
        shutil.copy2(src, dst)


def _with_data(d: Path, b: Base) -> None:
    _copy(b.npz, d / "data.npz")


def _with_run(d: Path, b: Base) -> None:
    _copy(b.run, d / "run")


def _with_results(d: Path, b: Base) -> None:
    _copy(b.results, d / "ev.jsonl")
    _copy(b.results.with_suffix(".summary.json"), d / "ev.summary.json")


def _both(setup: Callable[[Path, Base], None]) -> Callable[[Path, Base], None]:
    def both(d: Path, b: Base) -> None:
        setup(d, b)
        _with_data(d, b)

    return both

"""Hostile inputs for the CLI, in six families, each case with the outcome decided up front.

A case builds its files in an empty directory (the command's working directory) from a few
shared artefacts made once (``Base``), then names the argv to run. ``expect`` is "refuse" (the
house rule: one ``error:`` line, exit 2, nothing touched) or "accept" (the input is odd but
legitimate, so exit 0 is right); it is fixed here, never from what the probe saw.
"""

from __future__ import annotations

import json
import os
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
        self._cli(*FIT[:6], "4", *FIT[7:], "--data", self.npz, "--out", self.root / "run",
                  "--set", "policy.train.checkpoint_every=2")  # fmt: skip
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


def _npz(edit: Callable[[dict[str, np.ndarray]], None]) -> Callable[[Path, Base], None]:
    def setup(d: Path, b: Base) -> None:
        with np.load(b.npz) as f:
            arrays = {k: f[k] for k in f.files}
        edit(arrays)
        np.savez(d / "data.npz", **arrays)  # type: ignore[arg-type]

    return setup


def _bytes(make: Callable[[bytes], bytes], src: str = "npz", name: str = "data.npz"):  # noqa: ANN202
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


# --- malformed datasets: each read by `info` and by `fit` (which must not create its run) ---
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


def _datasets() -> list[Case]:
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
            Case("dataset", f"fit: {name}", setup, (*FIT, "--data", path, "--out", "new", *flags),
                 expect, creates=("new", "new/**"))
        )  # fmt: skip
    return cases


# --- run directories edited by hand: `evaluate --run` must refuse before any episode ---
def _json_edit(rel: str, edit: Callable[[dict], object]) -> Callable[[Path, Base], None]:
    def setup(d: Path, b: Base) -> None:
        _with_run(d, b)
        path = d / "run" / rel
        doc = json.loads(path.read_text())
        new = edit(doc)
        path.write_text(json.dumps(doc if new is None else new))

    return setup


def _file_edit(rel: str, edit: Callable[[Path], None]) -> Callable[[Path, Base], None]:
    def setup(d: Path, b: Base) -> None:
        _with_run(d, b)
        edit(d / "run" / rel)

    return setup


DOCS = ("run.json", "data.json", "policy/done.json", "policy/config.json", "policy/policy.json")
RUN_EDITS: dict[str, Callable[[Path, Base], None]] = {
    **{f"{r} deleted": _file_edit(r, Path.unlink) for r in DOCS},
    **{f"{r} empty": _file_edit(r, lambda p: p.write_text("")) for r in DOCS},
    **{f"{r} torn": _file_edit(r, lambda p: p.write_text(p.read_text()[:40])) for r in DOCS},
    **{f"{r} a list": _file_edit(r, lambda p: p.write_text("[]")) for r in DOCS},
    **{f"{r} null": _file_edit(r, lambda p: p.write_text("null")) for r in DOCS},
    **{f"{r} binary": _file_edit(r, lambda p: p.write_bytes(b"\xff\xfe\x00")) for r in DOCS},
    "run.json no config": _json_edit("run.json", lambda d: d.pop("config")),
    "run.json format 999": _json_edit("run.json", lambda d: d.update(format=999)),
    "run.json format a string": _json_edit("run.json", lambda d: d.update(format="2")),
    "run.json config a string": _json_edit("run.json", lambda d: d.update(config="x")),
    "run.json policy hidden negative": _json_edit(
        "run.json", lambda d: d["config"]["policy"].update(hidden=[-4])
    ),
    "data.json obs_dim 99": _json_edit("data.json", lambda d: d.update(obs_dim=99)),
    "data.json obs_dim a string": _json_edit("data.json", lambda d: d.update(obs_dim="six")),
    "data.json no norm": _json_edit("data.json", lambda d: d.pop("norm")),
    "data.json no action_spec": _json_edit("data.json", lambda d: d.pop("action_spec")),
    "data.json action_spec kind odd": _json_edit(
        "data.json", lambda d: d["action_spec"].update(kind="weird")
    ),
    "config.json method nope": _json_edit("policy/config.json", lambda d: d.update(method="nope")),
    "policy.json format 999": _json_edit(
        "policy/policy.json", lambda d: d.update(format_version=999)
    ),
    "policy.json no spec": _json_edit("policy/policy.json", lambda d: d.pop("spec")),
    "weights deleted": _file_edit("policy/policy.safetensors", Path.unlink),
    "weights empty": _file_edit("policy/policy.safetensors", lambda p: p.write_bytes(b"")),
    "weights truncated": _file_edit(
        "policy/policy.safetensors", lambda p: p.write_bytes(p.read_bytes()[:300])
    ),
    "weights random bytes": _file_edit(
        "policy/policy.safetensors", lambda p: p.write_bytes(os.urandom(2000))
    ),
    "weights a dangling link": _file_edit(
        "policy/policy.safetensors", lambda p: (p.unlink(), p.symlink_to("gone.safetensors"))
    ),
    "weights a directory": _file_edit(
        "policy/policy.safetensors", lambda p: (p.unlink(), p.mkdir())
    ),
    "stage dir renamed": _file_edit("policy", lambda p: p.rename(p.with_name("policy.old"))),
    "stage dir a file": _file_edit("policy", lambda p: (shutil.rmtree(p), p.write_text("x"))),
    "run.json a link to /dev/null": _file_edit(
        "run.json", lambda p: (p.unlink(), p.symlink_to("/dev/null"))
    ),
    "run dir emptied": lambda d, _: (d / "run").mkdir(),
    "run dir a file": lambda d, _: (d / "run").write_text("x"),
    "run dir missing": _nothing,
    "run dir a dangling link": lambda d, _: (d / "run").symlink_to("elsewhere"),
}
# Documents evaluate has no use for: losing them is not a reason to refuse.
RUN_ACCEPTS: dict[str, Callable[[Path, Base], None]] = {
    "provenance.json deleted": _file_edit("provenance.json", Path.unlink),
    "tensorboard logs deleted": _file_edit("policy/tensorboard", shutil.rmtree),
}


def _runs() -> list[Case]:
    cases = [Case("run", f"evaluate: {n}", s, EVAL_RUN) for n, s in RUN_EDITS.items()]
    cases += [
        Case("run", f"evaluate: {n}", s, EVAL_RUN, "accept", creates=("ev.*",))
        for n, s in RUN_ACCEPTS.items()
    ]
    # Resuming a fit over an edited run must not retrain over, or next to, what it cannot read.
    for name in (
        "run.json torn",
        "data.json obs_dim 99",
        "policy/config.json a list",
        "weights truncated",
    ):
        cases.append(
            Case(
                "run",
                f"fit resume: {name}",
                RUN_EDITS[name],
                (*FIT, "--data", "data.npz", "--out", "run"),
            )
        )
    for name in ("run.json torn", "weights truncated", "run dir a file"):
        cases.append(
            Case(
                "run",
                f"diagnose: {name}",
                RUN_EDITS[name],
                ("diagnose", "run", "--data", "data.npz"),
            )
        )
        cases.append(
            Case("run", f"report: {name}", RUN_EDITS[name], ("report", "run", "--no-rollouts"))
        )
    return [
        Case(
            c.family,
            c.name,
            _both(c.setup) if "data.npz" in c.argv else c.setup,
            c.argv,
            c.expect,
            c.creates,
        )
        for c in cases
    ]


def _both(setup: Callable[[Path, Base], None]) -> Callable[[Path, Base], None]:
    def both(d: Path, b: Base) -> None:
        setup(d, b)
        _with_data(d, b)

    return both


# --- results files: resuming `evaluate --episodes 3` over an edited file of two episodes ---
def _results(edit: Callable[[Path, Path], None]) -> Callable[[Path, Base], None]:
    def setup(d: Path, b: Base) -> None:
        _with_results(d, b)
        edit(d / "ev.jsonl", d / "ev.summary.json")

    return setup


def _rows(edit: Callable[[list[dict]], object]) -> Callable[[Path, Path], None]:
    def f(out: Path, _: Path) -> None:
        rows = [json.loads(line) for line in out.read_text().splitlines()]
        edit(rows)
        out.write_text("".join(json.dumps(r) + "\n" for r in rows))

    return f


def _summary(edit: Callable[[dict], object]) -> Callable[[Path, Path], None]:
    def f(_: Path, s: Path) -> None:
        doc = json.loads(s.read_text())
        edit(doc)
        s.write_text(json.dumps(doc))

    return f


RESULT_EDITS: dict[str, Callable[[Path, Path], None]] = {
    "torn last row": lambda o, _: o.write_bytes(o.read_bytes()[:-30]),
    "a row of nulls": lambda o, _: o.write_text(o.read_text() + "null\n"),
    "a row of another env": _rows(lambda r: r.append({**r[0], "episode": 2, "env": "CartPole-v1"})),
    "duplicate episode": _rows(lambda r: r.append(dict(r[0]))),
    "episode 1e9": _rows(lambda r: r.append({**r[0], "episode": 10**9})),
    "episode a float": _rows(lambda r: r.append({**r[0], "episode": 2.5})),
    "return a string": _rows(lambda r: r[1].update({"return": "high"})),
    "return NaN": lambda o, _: o.write_text(
        o.read_text().replace('"return": 0', '"return": NaN', 1)
    ),
    "rows reordered": _rows(lambda r: r.reverse()),
    "row missing length": _rows(lambda r: r[1].pop("length")),
    "results a directory": lambda o, s: (o.unlink(), o.mkdir()),
    "results a dangling link": lambda o, _: (o.unlink(), o.symlink_to("gone.jsonl")),
    "summary of other episodes": _summary(lambda d: d.update(episodes=7)),
    "summary of another env": _summary(lambda d: d.update(env="CartPole-v1")),
    "summary format 99": _summary(lambda d: d.update(format=99)),
    "summary a list": lambda _, s: s.write_text("[]"),
    "summary empty": lambda _, s: s.write_text(""),
    "summary a directory": lambda _, s: (s.unlink(), s.mkdir()),
    "summary made_by seed changed": _summary(lambda d: d["made_by"].update(seed=5)),
}


def _results_cases() -> list[Case]:
    argv = (*EVAL_EXPERT, "--episodes", "3", "--out", "ev.jsonl")
    cases = [Case("results", n, _results(e), argv) for n, e in RESULT_EDITS.items()]
    # Asking for no more episodes than are done must change nothing and succeed.
    cases.append(Case("results", "intact, already finished", _with_results,
                      (*EVAL_EXPERT, "--episodes", "2", "--out", "ev.jsonl"), "accept",
                      creates=("ev.*",)))  # fmt: skip
    cases.append(Case("results", "report on a results file", _with_results, ("report", "ev.jsonl")))
    return cases


# --- resource faults: where the output cannot go ---
def _fifo(d: Path, _: Base) -> None:
    os.mkfifo(d / "pipe")


def _blocker(d: Path, _: Base) -> None:
    (d / "file").write_text("a regular file, not a directory\n")


OUTS: dict[str, tuple[Callable[[Path, Base], None], str, str]] = {
    # name: (setup, path for a .npz/.jsonl out, path for a run dir out)
    "under a regular file": (_blocker, "file/x", "file/run"),
    "a FIFO": (_fifo, "pipe", "pipe"),
    "/dev/full": (_nothing, "/dev/full", "/dev/full/run"),
    "an existing directory": (lambda d, _: (d / "dd").mkdir(), "dd", "dd/.."),
}


def _resources() -> list[Case]:
    cases = []
    for name, (setup, out, run_out) in OUTS.items():
        npz = out if out.startswith("/") or name != "an existing directory" else "dd"
        cases += [
            Case("resource", f"collect out {name}", setup,
                 ("collect", "--env", ENV, "--episodes", "1", "--out", npz + (".npz" if "file/" in npz else ""), "--quiet")),
            Case("resource", f"evaluate out {name}", setup, (*EVAL_EXPERT, "--episodes", "1", "--out", out)),
            Case("resource", f"fit out {name}", _both(setup), (*FIT, "--data", "data.npz", "--out", run_out)),
        ]  # fmt: skip
    small = 2000  # bytes: smaller than any dataset or results file these commands write
    cases += [
        Case("resource", "collect with a 2 kB file-size limit", _nothing,
             ("collect", "--env", ENV, "--episodes", "2", "--out", "c.npz", "--quiet"), fsize=small),
        Case("resource", "evaluate with a 2 kB file-size limit", _nothing,
             (*EVAL_EXPERT, "--episodes", "3", "--out", "ev.jsonl"), fsize=small),
        Case("resource", "fit with a 2 kB file-size limit", _with_data,
             (*FIT, "--data", "data.npz", "--out", "new"), fsize=small),
        Case("resource", "diagnose out under a regular file", _both(lambda d, b: (_with_run(d, b), _blocker(d, b))),
             ("diagnose", "run", "--data", "data.npz", "--episodes", "1", "--windows", "5", "--out", "file/d.json")),
    ]  # fmt: skip
    return cases


# --- absurd arguments ---
NUMERIC: dict[str, tuple[str, ...]] = {
    "collect --episodes": ("collect", "--env", ENV, "--out", "c.npz", "--quiet", "--episodes"),
    "collect --workers": (
        "collect",
        "--env",
        ENV,
        "--out",
        "c.npz",
        "--episodes",
        "1",
        "--workers",
    ),
    "collect --seed": ("collect", "--env", ENV, "--out", "c.npz", "--episodes", "1", "--seed"),
    "evaluate --episodes": (*EVAL_EXPERT, "--out", "ev.jsonl", "--episodes"),
    "evaluate --n-envs": (*EVAL_EXPERT, "--out", "ev.jsonl", "--episodes", "1", "--n-envs"),
    "evaluate --episode-timeout": (
        *EVAL_EXPERT,
        "--out",
        "ev.jsonl",
        "--episodes",
        "1",
        "--episode-timeout",
    ),
    "fit --steps": (
        "fit",
        "--data",
        "data.npz",
        "--out",
        "new",
        "--method",
        "dt",
        "--preset",
        "tiny",
        "--steps",
    ),
    "fit --nproc": (*FIT, "--data", "data.npz", "--out", "new", "--nproc"),
}
BAD_NUMBERS = ("-1", "0", "nan", "ten", "1e400", "99999999999999999999999")
# Not probed in-process: accepted, a huge process or env count would fork or allocate without
# bound and take the probe down with it.
UNSAFE = {"collect --workers", "evaluate --n-envs", "fit --nproc"}

SET_BAD = (
    "policy.train.steps", "=3", "nope.key=1", "policy.train.steps=\"many\"", "policy.train.steps=-5",
    "policy.train.lr=NaN", "policy.hidden=[0]", "policy.train.batch_size=0", "policy={",
    "policy.train.steps=1e400",
)  # fmt: skip
ENV_KWARGS_BAD = ("{", "[]", "null", '"x"', '{"no_such_kwarg": 1}', "{'single': 'quotes'}")


def _arguments() -> list[Case]:
    cases = []
    for flag, argv in NUMERIC.items():
        for value in BAD_NUMBERS:
            if (flag == "collect --seed" and value == "0") or (flag in UNSAFE and len(value) > 9):
                continue  # seed 0 is the default, not absurd
            cases.append(Case("argument", f"{flag} {value}", _with_data, (*argv, value)))
    for value in SET_BAD:
        cases.append(Case("argument", f"fit --set {value}", _with_data,
                          (*FIT, "--data", "data.npz", "--out", "new", "--set", value)))  # fmt: skip
    for value in ("guided=maybe", "eta=-3", "nope=1", "eta"):
        cases.append(
            Case("argument", f"evaluate --set {value}", _with_run, (*EVAL_RUN, "--set", value))
        )
    for value in ENV_KWARGS_BAD:
        cases.append(
            Case(
                "argument",
                f"collect --env-kwargs {value}",
                _nothing,
                (
                    "collect",
                    "--env",
                    ENV,
                    "--episodes",
                    "1",
                    "--out",
                    "c.npz",
                    "--env-kwargs",
                    value,
                ),
            )
        )
        cases.append(Case("argument", f"evaluate --env-kwargs {value}", _nothing,
                          (*EVAL_EXPERT, "--episodes", "1", "--out", "ev.jsonl", "--env-kwargs", value)))  # fmt: skip
    for flag, value in (
        ("--method", "nope"),
        ("--preset", "huge"),
        ("--device", "tpu:9"),
        ("--config", "missing.json"),
    ):
        cases.append(Case("argument", f"fit {flag} {value}", _with_data,
                          ("fit", "--data", "data.npz", "--out", "new", "--method", "dt", "--preset", "tiny",
                           "--steps", "1", flag, value)))  # fmt: skip
    cases.append(Case("argument", "fit --config of a list", lambda d, b: (_with_data(d, b), (d / "c.json").write_text("[]")),
                      (*FIT, "--data", "data.npz", "--out", "new", "--config", "c.json")))  # fmt: skip
    for env in ("NoSuchEnv-v0", "unrest/ToyDriving-v99", "", "CartPole-v1"):
        cases.append(Case("argument", f"collect --env {env!r}", _nothing,
                          ("collect", "--env", env, "--episodes", "1", "--out", "c.npz")))  # fmt: skip
    cases.append(Case("argument", "evaluate --policy nope", _nothing,
                      ("evaluate", "--policy", "nope", "--env", ENV, "--out", "ev.jsonl")))  # fmt: skip
    cases.append(Case("argument", "evaluate --env of another obs space", _with_run,
                      ("evaluate", "--run", "run", "--env", "CartPole-v1", "--episodes", "1", "--out", "ev.jsonl")))  # fmt: skip
    cases.append(
        Case("argument", "report --seeds x", _with_run, ("report", "run", "--seeds", "x,y"))
    )
    return cases


# --- a new user's first commands ---
def _new_user() -> list[Case]:
    return [
        Case("new-user", "fit without --data", _nothing, ("fit", "--out", "run")),
        Case("new-user", "fit data missing", _nothing, (*FIT, "--data", "data.npz", "--out", "run")),
        Case("new-user", "info data missing", _nothing, ("info", "--data", "data.npz")),
        Case("new-user", "evaluate before fit", _nothing, (*EVAL_RUN,)),
        Case("new-user", "evaluate with no --run", _nothing,
             ("evaluate", "--env", ENV, "--episodes", "1", "--out", "ev.jsonl")),
        Case("new-user", "evaluate on the dataset as run", _with_data,
             ("evaluate", "--run", "data.npz", "--env", ENV, "--episodes", "1", "--out", "ev.jsonl")),
        Case("new-user", "report on nothing", _nothing, ("report", ".")),
        Case("new-user", "report on a missing dir", _nothing, ("report", "runs")),
        Case("new-user", "diagnose before fit", _with_data, ("diagnose", "run", "--data", "data.npz")),
        Case("new-user", "diagnose without --data", _with_run, ("diagnose", "run")),
        Case("new-user", "fit out is the dataset", _with_data, (*FIT, "--data", "data.npz", "--out", "data.npz")),
        Case("new-user", "collect over the dataset", _with_data,
             ("collect", "--env", ENV, "--episodes", "1", "--out", "data.npz", "--quiet")),
        Case("new-user", "evaluate out over the dataset", _with_data,
             (*EVAL_EXPERT, "--episodes", "1", "--out", "data.npz")),
        Case("new-user", "benchmark with no args", _nothing, ("benchmark",)),
        Case("new-user", "unknown command", _nothing, ("train",)),
    ]  # fmt: skip


def corpus() -> list[Case]:
    return _datasets() + _runs() + _results_cases() + _resources() + _arguments() + _new_user()

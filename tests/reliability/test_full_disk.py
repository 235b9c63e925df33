"""A full disk: writes that fail after N bytes leave nothing torn and give one error line."""

from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import Any, BinaryIO

import pytest

import unrest.data.d4rl
import unrest.engine.checkpoint
import unrest.evaluation.evaluate
from tests.pipeline.test_cli import TINY, invoke
from unrest.evaluation.evaluate import finished_episodes

ENV = "unrest/ToyDriving-v0"
ENOSPC = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


class FullDisk:
    """An unbuffered file that takes ``budget`` more bytes, then raises ENOSPC (a short write
    first, as a filling disk does)."""

    def __init__(self, f: BinaryIO, budget: int) -> None:
        self.f, self.budget = f, budget

    def write(self, data: bytes | memoryview) -> int:
        if self.budget <= 0:
            raise ENOSPC
        n = self.f.write(bytes(data[: self.budget])) or 0
        self.budget -= n
        return n

    def fileno(self) -> int:
        return self.f.fileno()

    def close(self) -> None:
        self.f.close()


def expert(out: Path, episodes: int = 4) -> tuple[int, str]:
    return invoke(
        "evaluate", "--policy", "expert", "--env", ENV, "--episodes", episodes, "--out", out,
        "--n-envs", 1, "--quiet",
    )  # fmt: skip


def test_a_full_disk_cuts_the_results_back_to_the_last_complete_row(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "eval.jsonl"
    assert expert(out, 1)[0] == 0
    row = len(out.read_bytes())
    out.unlink()
    real = unrest.evaluation.evaluate.open_rows
    monkeypatch.setattr(
        unrest.evaluation.evaluate, "open_rows", lambda p: FullDisk(real(p), row + row // 2)
    )
    code, output = expert(out)
    assert code == 2 and output.startswith("error:"), output
    assert "eval.jsonl" in output and "No space left" in output and "Traceback" not in output
    assert out.read_bytes().endswith(b"\n") and list(finished_episodes(out)) == [0]

    monkeypatch.undo()
    code, output = expert(out)
    assert code == 0, output
    assert sorted(finished_episodes(out)) == [0, 1, 2, 3]
    assert len(out.read_text().splitlines()) == 4  # no episode lost, no row glued onto another


def test_a_torn_last_line_is_dropped_on_resume(tmp_path: Path, caplog: Any) -> None:
    out = tmp_path / "eval.jsonl"
    assert expert(out, 2)[0] == 0
    with out.open("a") as f:
        f.write('{"episode": 2, "ret')  # a kill or a full disk, before this version
    code, output = expert(out)
    assert code == 0, output
    assert "dropped a torn last line" in caplog.text
    lines = out.read_text().splitlines()
    assert len(lines) == 4 and sorted(finished_episodes(out)) == [0, 1, 2, 3]


def fills_up(budget: int) -> Any:
    """A writer of ``tmp`` that writes ``budget`` bytes of it, then finds the disk full."""

    def write(*args: Any) -> None:
        tmp = next(Path(a) for a in args if isinstance(a, str | Path) and ".tmp" in str(a))
        tmp.write_bytes(b"\0" * budget)
        raise ENOSPC

    return write


@pytest.mark.parametrize("suffix, writer", [(".npz", "_write_npz"), (".hdf5", "_write_hdf5")])
def test_a_full_disk_while_writing_a_dataset(
    suffix: str, writer: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(unrest.data.d4rl, writer, fills_up(100))
    out = tmp_path / f"toy{suffix}"
    code, output = invoke("collect", "--env", ENV, "--episodes", 2, "--out", out, "--quiet")
    assert code == 2, output
    assert output.strip() == f"error: {out}: No space left on device"
    assert list(tmp_path.iterdir()) == []  # nothing half-written, no temporary file left


def test_a_full_disk_while_fitting(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data = tmp_path / "toy.npz"
    assert invoke("collect", "--env", ENV, "--episodes", 8, "--out", data, "--quiet")[0] == 0
    monkeypatch.setattr(unrest.engine.checkpoint, "save_file", fills_up(1000))
    run = tmp_path / "run"
    code, output = invoke("fit", "--data", data, "--out", run, "--method", "bc", *TINY)
    assert code == 2, output
    assert output.startswith(f"error: {run}") and "No space left on device" in output, output
    assert len(output.strip().splitlines()) == 1
    assert not [p for p in run.rglob("*") if ".tmp" in p.name]

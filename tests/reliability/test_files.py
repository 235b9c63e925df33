"""What unrest writes: modes that follow the umask, and strict JSON."""

from __future__ import annotations

import json
import os
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import BOX_SPEC, random_dataset
from unrest.data.io import save_dataset
from unrest.engine.checkpoint import load_model_document
from unrest.files import (
    CheckpointError,
    DocumentError,
    atomic_write_json,
    finite_or_none,
    read_json,
)
from unrest.runs import RunDirError, stage_summary


@pytest.fixture(params=[0o022, 0o002, 0o077])
def umask(request: pytest.FixtureRequest) -> Iterator[int]:
    old = os.umask(request.param)
    try:
        yield request.param
    finally:
        os.umask(old)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_written_files_and_directories_follow_the_umask(tmp_path: Path, umask: int) -> None:
    atomic_write_json(tmp_path / "doc.json", {"a": 1})
    assert mode(tmp_path / "doc.json") == 0o666 & ~umask
    dataset = random_dataset(0, [5, 6], 3, BOX_SPEC)
    for name in ("data.npz", "data.hdf5"):
        save_dataset(dataset, tmp_path / name)
        assert mode(tmp_path / name) == 0o666 & ~umask
    save_dataset(dataset, tmp_path / "minari")
    assert mode(tmp_path / "minari") == 0o777 & ~umask


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_json_documents_are_strict(tmp_path: Path, value: float) -> None:
    with pytest.raises(ValueError, match="non-finite"):
        atomic_write_json(tmp_path / "doc.json", {"loss": value})
    assert not (tmp_path / "doc.json").exists()
    atomic_write_json(tmp_path / "doc.json", finite_or_none({"share": [0.5, value]}))
    assert json.loads((tmp_path / "doc.json").read_text()) == {"share": [0.5, None]}


def test_a_broken_document_is_a_document_error_and_a_checkpoints_a_checkpoint_error(
    tmp_path: Path,
) -> None:
    # run.json and the other run documents are no checkpoints; a checkpoint's refusals, like
    # the run directory's, are document errors still (the CLI's one error line catches those).
    assert issubclass(CheckpointError, DocumentError) and issubclass(RunDirError, DocumentError)
    (tmp_path / "run.json").write_text("{torn")
    for path, message in ((tmp_path / "run.json", "not valid JSON"), (tmp_path / "x", "missing")):
        with pytest.raises(DocumentError, match=message) as refused:
            read_json(path)
        assert type(refused.value) is DocumentError
        with pytest.raises(CheckpointError, match=message):
            read_json(path, CheckpointError)
    with pytest.raises(DocumentError) as refused:
        stage_summary(tmp_path, "policy")  # no done.json
    assert not isinstance(refused.value, CheckpointError)
    (tmp_path / "model.json").write_text("{torn")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_model_document(tmp_path, "model")

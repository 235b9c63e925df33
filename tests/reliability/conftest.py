"""Shared by the run-directory reliability tests: a small dataset and the CLI in-process."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from tests.conftest import BOX_SPEC, random_dataset
from unrest.cli import app
from unrest.data.io import save_dataset

# A one-stage method with a checkpoint every 2 of its 4 steps: fast, and it prunes.
FIT_DT = [
    "fit", "--method", "dt", "--preset", "tiny", "--steps", "4", "--device", "cpu", "--quiet",
    "--set", "policy.train.checkpoint_every=2",
]  # fmt: skip


def invoke(*args: str | Path) -> tuple[int, str]:
    """The CLI's exit code and output (stderr included)."""
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


@pytest.fixture(scope="session")
def small_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("data") / "small.npz"
    save_dataset(random_dataset(0, [12] * 6, 3, BOX_SPEC, name="small"), path)
    return path

"""A refused fit changes nothing: every check runs before the first write."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import BOX_SPEC, random_dataset
from tests.reliability.conftest import FIT_DT, invoke
from unrest.data.io import save_dataset


def snapshot(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` and its bytes."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def dt_run(small_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "dt"
    code, output = invoke(*FIT_DT, "--data", small_data, "--out", run)
    assert code == 0, output
    return run


def test_a_refit_with_another_configuration_rewrites_nothing(
    small_data: Path, dt_run: Path
) -> None:
    before = snapshot(dt_run)
    code, output = invoke(
        *FIT_DT, "--data", small_data, "--out", dt_run,
        "--set", "planner.eta=0.9", "--set", "policy.context=5",
    )  # fmt: skip
    assert code == 2, output
    assert "different configuration" in output
    assert snapshot(dt_run) == before


def test_a_refit_on_other_data_rewrites_nothing(dt_run: Path, tmp_path: Path) -> None:
    other = tmp_path / "other.npz"
    save_dataset(random_dataset(1, [12] * 6, 3, BOX_SPEC, name="other"), other)
    before = snapshot(dt_run)
    code, output = invoke(*FIT_DT, "--data", other, "--out", dt_run, "--set", "planner.eta=0.9")
    assert code == 2, output
    assert "other data" in output
    assert snapshot(dt_run) == before


def test_a_stage_whose_earlier_stages_are_unfinished_creates_no_run(
    small_data: Path, tmp_path: Path
) -> None:
    run = tmp_path / "run"
    code, output = invoke(
        "policy", "--data", small_data, "--out", run, "--preset", "tiny", "--quiet"
    )
    assert code == 2, output
    assert "needs stage 'returns'" in output
    assert not run.exists()

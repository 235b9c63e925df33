"""A run directory holding a symbolic link: fit refuses it and deletes nothing it points to."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.reliability.conftest import FIT_DT, invoke


@pytest.mark.parametrize("link", ["policy/checkpoints", "policy", "policy/logs"])
def test_fit_never_writes_or_prunes_through_a_link(
    small_data: Path, tmp_path: Path, link: str
) -> None:
    elsewhere = tmp_path / "users_folder"
    (elsewhere / "policy").mkdir(parents=True)
    (elsewhere / "policy" / "notes.txt").write_text("keep me")
    (elsewhere / "notes.txt").write_text("keep me too")
    run = tmp_path / "run"
    (run / link).parent.mkdir(parents=True, exist_ok=True)
    (run / link).symlink_to(elsewhere, target_is_directory=True)
    code, output = invoke(*FIT_DT, "--data", small_data, "--out", run)
    assert code == 2, output
    assert output.startswith("error: ") and "symbolic link" in output
    assert len(output.strip().splitlines()) == 1
    assert sorted(p.relative_to(elsewhere).as_posix() for p in elsewhere.rglob("*")) == [
        "notes.txt",
        "policy",
        "policy/notes.txt",
    ]

"""Ctrl-C: one line and the shell's status for SIGINT, never a traceback."""

from __future__ import annotations

from pathlib import Path

import pytest

import unrest.data.io
from tests.reliability.conftest import invoke


def test_ctrl_c_prints_one_line_and_exits_130(
    small_data: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(unrest.data.io, "describe_dataset", interrupted)
    code, output = invoke("info", "--data", small_data)
    assert code == 130
    assert output == "interrupted; re-run the same command to resume\n"

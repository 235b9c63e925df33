"""The lock (requirements.txt, requirements-torch.txt) agrees with pyproject.toml, and the check
names every drift."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _check_lock() -> ModuleType:
    spec = importlib.util.spec_from_file_location("check_lock", ROOT / "scripts" / "check_lock.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("check_lock", module)
    spec.loader.exec_module(module)
    return module


check_lock = _check_lock()


def test_the_committed_lock_agrees_with_pyproject() -> None:
    lock, torch = check_lock.LOCK, check_lock.TORCH
    assert check_lock.drifts(ROOT / "pyproject.toml", lock, torch, False) == []


def _write(tmp_path: Path, deps: str, lock: str, torch: str = "torch==2.13.0\n") -> list[str]:
    (tmp_path / "pyproject.toml").write_text(
        f'[project]\nname = "x"\ndependencies = [{deps}]\n'
        '[project.optional-dependencies]\ndev = ["pytest>=8"]\n'
    )
    (tmp_path / "lock.txt").write_text(lock)
    (tmp_path / "torch.txt").write_text(torch)
    return check_lock.drifts(
        tmp_path / "pyproject.toml", tmp_path / "lock.txt", tmp_path / "torch.txt", False
    )


HASHED = "numpy==2.4.6 \\\n    --hash=sha256:00\npytest==9.2.0 \\\n    --hash=sha256:11\n"


def test_an_agreeing_lock_has_no_drift(tmp_path: Path) -> None:
    assert _write(tmp_path, '"torch>=2.2", "numpy>=1.26"', HASHED) == []


@pytest.mark.parametrize(
    ("deps", "lock", "torch", "names"),
    [
        ('"torch>=2.2", "numpy>=1.26", "scipy>=1.11"', HASHED, "torch==2.13.0\n", "scipy>=1.11"),
        ('"torch>=2.2", "numpy<2"', HASHED, "torch==2.13.0\n", "the lock pins 2.4.6"),
        ('"torch>=2.14"', HASHED, "torch==2.13.0\n", "torch>=2.14"),
        ('"numpy>=1.26"', "numpy==2.4.6\npytest==9.2.0\n", "torch==2.13.0\n", "without a hash"),
        ('"numpy>=1.26"', HASHED + "torch==2.13.0 \\\n    --hash=sha256:22\n", "", "torch"),
    ],
    ids=["a new dependency", "a narrowed range", "torch's range", "no hash", "torch misplaced"],
)
def test_each_drift_is_named(tmp_path: Path, deps: str, lock: str, torch: str, names: str) -> None:
    problems = _write(tmp_path, deps, lock, torch)
    assert problems and any(names in p for p in problems), problems


def test_the_running_environment_is_the_locked_one() -> None:
    """`make test` runs in the venv the lock made; a stale venv is named, package by package."""
    installed = check_lock.drifts(ROOT / "pyproject.toml", check_lock.LOCK, check_lock.TORCH, True)
    assert installed == []

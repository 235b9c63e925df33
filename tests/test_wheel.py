"""The package as a user installs it: a built wheel holds the town maps and works on its own."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The wheel built from this checkout, and a directory it was installed into (no deps:
    they come from the test's environment)."""
    tmp = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(tmp), str(ROOT)],
        check=True, capture_output=True,
    )  # fmt: skip
    wheel = next(tmp.glob("unrest-*.whl"))
    target = tmp / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target),
         str(wheel)],
        check=True, capture_output=True,
    )  # fmt: skip
    return wheel, target


def run_installed(target: Path, code: str) -> str:
    """Run Python with the installed copy first on the path, away from the checkout."""
    env = {**os.environ, "PYTHONPATH": str(target), "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=target.parent, env=env, capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def test_the_wheel_holds_every_town_map(installed: tuple[Path, Path]) -> None:
    wheel, _ = installed
    names = zipfile.ZipFile(wheel).namelist()
    maps = sorted(p.name for p in (ROOT / "src/unrest/envs/town/nets").glob("*.net.xml.gz"))
    assert maps
    for name in maps:
        assert f"unrest/envs/town/nets/{name}" in names, name


def test_the_installed_package_runs_without_the_checkout(installed: tuple[Path, Path]) -> None:
    _, target = installed
    out = run_installed(
        target,
        "import unrest, gymnasium as gym, unrest.envs\n"
        "from typer.testing import CliRunner\n"
        "from unrest.cli import app\n"
        f"assert unrest.__file__.startswith({str(target)!r}), unrest.__file__\n"
        "result = CliRunner().invoke(app, ['demo', '--help'])\n"
        "assert result.exit_code == 0 and '--out' in result.output, result.output\n"
        "env = gym.make('unrest/Town-v0')\n"
        "obs, _ = env.reset(seed=0)\n"
        "env.step(env.action_space.sample())\n"
        "env.close()\n"
        "print('ok', obs.shape)\n",
    )
    assert out.startswith("ok")

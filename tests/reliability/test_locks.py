"""Two commands on one run directory or one results file: the second fails at once, naming
the process that holds it, and writes nothing."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.reliability.conftest import FIT_DT, invoke

# Another process: takes the lock of ``argv[1]`` the way ``unrest fit`` or ``unrest evaluate``
# does, says so, and holds it until killed.
HOLDER = """
import sys, time
from pathlib import Path
from unrest.files import exclusive_lock
with exclusive_lock(Path(sys.argv[1]), "held"):
    print("locked", flush=True)
    time.sleep(600)
"""


@pytest.fixture
def holder(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[tuple[Path, int]]:
    lock = tmp_path / request.param
    process = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(lock), "--the-holder"], stdout=subprocess.PIPE
    )
    try:
        assert process.stdout is not None and process.stdout.readline() == b"locked\n"
        yield lock, process.pid
    finally:
        process.kill()
        process.wait()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("holder", ["run/.lock"], indirect=True)
def test_a_second_fit_on_a_run_directory_fails_at_once(
    small_data: Path, holder: tuple[Path, int]
) -> None:
    lock, pid = holder
    t0 = time.monotonic()
    code, output = invoke(*FIT_DT, "--data", small_data, "--out", lock.parent)
    assert code == 2, output
    assert output.startswith(f"error: run directory {lock.parent} is in use by pid {pid} (")
    assert "--the-holder" in output and len(output.strip().splitlines()) == 1
    assert time.monotonic() - t0 < 30
    assert sorted(p.name for p in lock.parent.iterdir()) == [".lock"]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("holder", ["x.jsonl.lock"], indirect=True)
def test_a_second_evaluation_into_a_results_file_fails_at_once(holder: tuple[Path, int]) -> None:
    lock, pid = holder
    out = lock.with_name("x.jsonl")
    code, output = invoke(
        "evaluate", "--policy", "expert", "--env", "unrest/ToyDriving-v0", "--episodes", "1",
        "--out", out, "--quiet",
    )  # fmt: skip
    assert code == 2, output
    assert output.startswith(f"error: results file {out} is in use by pid {pid} (")
    assert not out.exists()


def test_the_lock_is_released_when_the_command_ends(small_data: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    for _ in range(2):  # the second would be refused if the first had kept the lock
        code, output = invoke(*FIT_DT, "--data", small_data, "--out", run)
        assert code == 0, output

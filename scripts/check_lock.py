"""Check that pyproject.toml and the lock agree; exit 1 naming each drift.

The lock agrees with pyproject when every requirement of the package (its dependencies and
every extra) is pinned there at a version its range admits, torch in requirements-torch.txt
and everything else in requirements.txt, and every pin of requirements.txt carries a hash. With
``--installed``, the virtual environment running this script must also hold exactly the
locked versions (the CPU or CUDA build of the pinned torch both count).

`make lock` re-makes the lock; tests/test_lock.py runs this check in `make test`.
"""

from __future__ import annotations

import argparse
import re
import sys
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements.txt"
TORCH = ROOT / "requirements-torch.txt"
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s\\;]+)")


def read_pins(path: Path) -> dict[str, tuple[str, bool]]:
    """Each pinned package of a requirements file: its version and whether a hash follows."""
    pins: dict[str, tuple[str, bool]] = {}
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        match = PIN.match(line)
        if match:
            hashed = i + 1 < len(lines) and lines[i + 1].strip().startswith("--hash=")
            pins[canonicalize_name(match[1])] = (match[2], hashed)
    return pins


def requirements(pyproject: Path) -> list[Requirement]:
    """The package's dependencies and those of every extra."""
    project = tomllib.loads(pyproject.read_text())["project"]
    texts = list(project["dependencies"])
    for extra in project.get("optional-dependencies", {}).values():
        texts += extra
    return [Requirement(t) for t in texts]


def drifts(pyproject: Path, lock: Path, torch: Path, installed: bool) -> list[str]:
    """Every disagreement between pyproject, the lock and (``installed``) this environment."""
    problems: list[str] = []
    locked, torch_pins = read_pins(lock), read_pins(torch)
    if set(torch_pins) != {"torch"}:
        problems.append(f"{torch.name}: expected exactly one pin, torch==VERSION")
    problems += [f"{lock.name}: {name} is pinned without a hash" for name, (_, h) in
                 locked.items() if not h]  # fmt: skip
    if "torch" in locked:
        problems.append(f"{lock.name}: torch belongs in {torch.name} (two builds, one version)")
    pins = {**locked, **torch_pins}
    for req in requirements(pyproject):
        name = canonicalize_name(req.name)
        if name not in pins:
            problems.append(f"{req} is in pyproject.toml but not in the lock")
        elif not req.specifier.contains(Version(pins[name][0]), prereleases=True):
            problems.append(f"{req} is in pyproject.toml but the lock pins {pins[name][0]}")
    if installed:
        for name, (version, _) in pins.items():
            try:
                found = metadata.version(name)
            except metadata.PackageNotFoundError:
                problems.append(f"{name}=={version} is locked but not installed")
                continue
            if Version(found).public != Version(version).public:
                problems.append(f"{name}=={version} is locked but {found} is installed")
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--installed", action="store_true", help="also compare the running environment"
    )
    args = parser.parse_args(argv)
    problems = drifts(ROOT / "pyproject.toml", LOCK, TORCH, args.installed)
    for problem in problems:
        print(f"lock drift: {problem}; run `make lock`", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())

"""What made a file of ours: the code (the git commit, and whether the tree had changes), the
lock it was installed from (the SHA-256 of its lock files, ``LOCK_FILES``) and the versions
installed, so that a run directory or a results folder names the exact software behind it.

Every format we write carries a version (``RUN_FORMAT`` in ``unrest.runs``, ``RESULTS_FORMAT``
in ``unrest.evaluation.results``, ``SUITE_FORMAT`` in the benchmark's ``suite.json``); an older
one is refused with the line :func:`format_problem` writes, naming the file, its format and ours.

A package installed from a wheel has neither a checkout nor a lock beside it: both are then
recorded as ``None``, the versions still are.
"""

from __future__ import annotations

import functools
import hashlib
import platform
import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

from unrest._version import __version__

SOURCE_ROOT = Path(__file__).resolve().parents[2]
"""The checkout holding this package when it is installed editable (else site-packages)."""

LOCK_FILES = ("requirements.txt", "requirements-torch.txt")


def format_problem(path: Path, found: Any, expected: int, what: str, remedy: str) -> str | None:
    """The refusal of ``path`` when its recorded format is not ``expected`` (``found`` None: a
    file from before formats were versioned), else None; the caller raises its own error."""
    if found == expected:
        return None
    described = (
        "no format (made before formats were versioned)" if found is None else f"format {found!r}"
    )
    return f"{path}: a {what} of {described}; this unrest reads format {expected}: {remedy}"


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(
            # No optional locks: `git status` would otherwise refresh the index under
            # index.lock, colliding with the user's own git commands, and a git killed mid-write
            # (SIGXFSZ past a file-size limit) would leave the lock behind.
            ["git", "--no-optional-locks", "-C", str(SOURCE_ROOT), *args],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def git_commit() -> dict[str, Any] | None:
    """The checkout's commit and whether tracked files differ from it; None outside one."""
    if not (SOURCE_ROOT / ".git").exists():
        return None
    commit = _git("rev-parse", "HEAD")
    if not commit:
        return None
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": bool(status)}


def lock_sha256() -> str | None:
    """The SHA-256 of the lock files, in ``LOCK_FILES``' order; None without them."""
    paths = [SOURCE_ROOT / name for name in LOCK_FILES]
    if not all(p.is_file() for p in paths):
        return None
    digest = hashlib.sha256()
    for path in paths:
        digest.update(path.read_bytes())
    return digest.hexdigest()


def package_versions() -> dict[str, str]:
    """The installed version of each of the package's requirements (every extra's included,
    those not installed left out)."""
    try:
        requirements = metadata.requires("unrest") or []
    except metadata.PackageNotFoundError:  # a source tree on sys.path, not installed
        requirements = []
    versions = {}
    for text in requirements:
        match = re.match(r"[A-Za-z0-9][A-Za-z0-9._-]*", text)
        if match is None:
            continue
        try:
            versions[match[0]] = metadata.version(match[0])
        except metadata.PackageNotFoundError:
            continue
    return dict(sorted(versions.items()))


@functools.cache
def provenance() -> dict[str, Any]:
    """The record written beside a run or a results folder (computed once per process)."""
    return {
        "unrest": __version__,
        "git": git_commit(),
        "lock_sha256": lock_sha256(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "packages": package_versions(),
    }

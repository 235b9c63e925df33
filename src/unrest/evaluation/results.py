"""The JSONL results file of an evaluation and the summary beside it: who made them, reading the
rows back, and appending one row so that a full disk never leaves a torn one.

The summary (``NAME.summary.json``) records under ``made_by`` what made the rows: the env id
and kwargs, the base seed, the row labels and the policy (a run's directory, a hash of its
weights and the planner settings; or the expert). It is written before the first episode runs,
so a results file of ours always has one, and a resume under another setting is refused
naming what differs: rows resume by episode index alone, and another policy's rows would
otherwise be reported under the new labels. The number of episodes is recorded but not
compared: episode ``i`` always uses seed ``seed + i``, so a longer or shorter run resumes the
same sequence. The summary also records its format (``RESULTS_FORMAT``; a summary of
another is refused) and ``unrest.provenance``: the commit, the lock and the versions.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any, BinaryIO

from unrest.files import atomic_write_json
from unrest.provenance import format_problem, provenance

log = logging.getLogger(__name__)

MADE_BY = "made_by"
"""The summary key that records what made a results file; its presence marks the summary ours."""


RESULTS_FORMAT = 2
"""The version of the results file and its summary (1: those from before formats were
versioned, whose summary has no ``format`` key)."""


class ResultsError(ValueError):
    """A results file that is not ours, from another setting, malformed, or unwritable."""


def summary_head() -> dict[str, Any]:
    """The keys every summary of ours starts with: its format and what software made it."""
    return {"format": RESULTS_FORMAT, "provenance": provenance()}


def summary_path(out: Path) -> Path:
    return out.with_suffix(".summary.json")


def _read_lines(path: Path) -> tuple[list[str], bool]:
    """The complete lines of ``path`` and whether its last line is torn: unterminated and not
    a JSON document (an append cut short, by a full disk or a kill)."""
    try:
        text = path.read_text()
    except UnicodeDecodeError as e:
        raise ResultsError(f"{path}: not a results file of `unrest evaluate` ({e})") from e
    lines = text.split("\n")
    last = lines.pop()  # "" when the file ends with a newline
    if not last:
        return lines, False
    try:
        json.loads(last)
    except json.JSONDecodeError:
        return lines, True
    return [*lines, last], False


def finished_episodes(path: Path) -> dict[int, dict[str, Any]]:
    """Episodes already in a JSONL results file (failed ones included; a later row of an
    episode supersedes an earlier one); a torn last line is left out. A line that is not one
    of our rows raises :class:`ResultsError` naming it."""
    done: dict[int, dict[str, Any]] = {}
    if not path.is_file():
        return done
    lines, _ = _read_lines(path)
    for number, line in enumerate(lines, 1):
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            row = None
        episode = row.get("episode") if isinstance(row, dict) else None
        if not isinstance(episode, int) or isinstance(episode, bool) or episode < 0:
            raise ResultsError(
                f"{path}: line {number} is not a result row of `unrest evaluate` "
                f"({line[:60]!r}); choose another --out"
            )
        done[episode] = row
    return done


def drop_torn_line(path: Path) -> None:
    """Cut a torn last line off ``path`` (saying so), so the next row starts a line of its own."""
    if not path.is_file():
        return
    lines, torn = _read_lines(path)
    if torn:
        keep = sum(len(line.encode()) + 1 for line in lines)
        with path.open("r+b") as f:
            f.truncate(keep)
        log.warning("%s: dropped a torn last line (an interrupted write); resuming", path)


def _ours(summary: Path) -> dict[str, Any] | None:
    """The summary's record of what made the results file, None when there is no summary;
    a file there that is not our summary is refused (and never overwritten)."""
    if not summary.exists():
        return None
    try:
        doc = json.loads(summary.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        doc = None
    if not (isinstance(doc, dict) and isinstance(doc.get(MADE_BY), dict)):
        raise ResultsError(
            f"{summary}: exists and is not the summary of `unrest evaluate`; refusing to "
            "overwrite it: choose another --out"
        )
    remedy = "evaluate into another --out, or delete the results file and its summary"
    problem = format_problem(summary, doc.get("format"), RESULTS_FORMAT, "results summary", remedy)
    if problem:
        raise ResultsError(problem)
    return doc[MADE_BY]


def _differences(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    names = []
    for key in sorted(set(old) | set(new)):
        if key == "episodes" and not prefix:
            continue  # a longer or shorter run resumes the same sequence of seeds
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            names += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            names.append(f"{prefix}{key} {json.dumps(a)} -> {json.dumps(b)}")
    return names


def claim(out: Path, made_by: dict[str, Any], header: dict[str, Any]) -> None:
    """Check, before any episode runs, that ``out`` may take rows of ``made_by``: a new file,
    or one of ours made by the same setting (its torn last line dropped); then record
    ``made_by`` in the summary beside it."""
    made_by = json.loads(json.dumps(made_by))  # as the summary will read back
    if out.is_dir():
        raise ResultsError(f"{out}: is a directory; --out needs a JSONL file")
    recorded = _ours(summary_path(out))
    has_rows = out.is_file() and out.stat().st_size > 0
    if has_rows and recorded is None:
        raise ResultsError(
            f"{out}: exists and is not a results file of `unrest evaluate` (no summary beside "
            "it); choose another --out"
        )
    if has_rows and recorded is not None:
        differs = _differences(recorded, made_by)
        if differs:
            raise ResultsError(
                f"{out}: holds results of another setting ({'; '.join(differs)}); choose "
                "another --out, or delete it and its summary"
            )
        drop_torn_line(out)
        finished_episodes(out)  # refuse rows not ours before any episode runs
    if recorded != made_by or not has_rows:
        atomic_write_json(summary_path(out), {**header, MADE_BY: made_by})


def open_rows(path: Path) -> BinaryIO:
    """``path`` opened to append rows, unbuffered: a row is on its way to disk, or not at all."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return open(path, "ab", buffering=0)


def append_row(f: BinaryIO, path: Path, row: dict[str, Any]) -> None:
    """Append one row to ``f`` (from :func:`open_rows`): one write (repeated only after a short
    one), synced; a write that fails (a full disk) is cut back to the last complete row and
    raised as a :class:`ResultsError` naming the file, so no later row is glued onto a torn one."""
    data = memoryview((json.dumps(row) + "\n").encode())
    start = os.lseek(f.fileno(), 0, os.SEEK_END)
    try:
        while data:
            data = data[f.write(data) or 0 :]
        os.fsync(f.fileno())
    except OSError as e:
        os.ftruncate(f.fileno(), start)
        raise ResultsError(
            f"{path}: cannot write episode {row.get('episode')}'s result ({e.strerror or e}); "
            "the file is cut back to its last complete row, and re-running resumes it"
        ) from e

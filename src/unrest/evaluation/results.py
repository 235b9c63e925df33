"""The JSONL results file of an evaluation and the summary beside it: who made them, reading the
rows back, and appending one row so that a full disk never leaves a torn one.

The summary (``NAME.summary.json``) names its results file (``results``: ``NAME.json`` and
``NAME.jsonl`` would share it, so a summary that names another file is refused, never taken
over) and records under ``made_by`` what made the rows: the env id and kwargs, the base seed,
the row labels and the policy (a run's directory, a hash of its weights and the planner
settings; or the expert). It is written before the first episode runs, so a results file of
ours always has one, and a resume under another setting is refused naming what differs: rows
resume by episode index alone, and another policy's rows would otherwise be reported under the
new labels. The number of episodes is recorded but not compared: episode ``i`` always uses
seed ``seed + i``, so a longer or shorter run resumes the same sequence, and a row whose seed
is not ``seed + i`` is refused as not ours (an edit), as are a second row of a finished episode
(only a failed one is run again), a return that is not a finite number, and a summary whose
counts or head (env, seed, labels) disagree with its rows or its ``made_by``. Rows come in the
order episodes finish, not by index. The summary also records its format
(``RESULTS_FORMAT``; a summary of another is refused) and ``unrest.provenance``: the commit,
the lock and the versions.
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path
from typing import Any, BinaryIO, TypeGuard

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


RESULTS = "results"
"""The summary key naming the results file it belongs to (summaries from before it name none)."""

ROW_KEYS = ("seed", "return", "length")
"""What every finished row of ours holds beside its episode; a failed row holds only the seed."""


def summary_path(out: Path) -> Path:
    return out.with_suffix(".summary.json")


def write_summary(out: Path, doc: dict[str, Any]) -> None:
    """Write ``out``'s summary, naming ``out`` as the results file it belongs to."""
    atomic_write_json(summary_path(out), {**doc, RESULTS: out.name})


def _summary_doc(summary: Path) -> dict[str, Any] | None:
    """The summary's document when it is one of ours (it has ``made_by``), else None."""
    try:
        doc = json.loads(summary.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return doc if isinstance(doc, dict) and isinstance(doc.get(MADE_BY), dict) else None


def _owner(out: Path, doc: dict[str, Any]) -> str:
    """The name of the results file ``doc`` (``out``'s summary) belongs to. A summary from
    before summaries named their file belongs to ``out`` unless a sibling that shares it holds
    rows (``a.jsonl`` beside ``a.json``): then it is that sibling's."""
    named = doc.get(RESULTS)
    if isinstance(named, str):
        return named
    summary = summary_path(out)
    claimants = sorted(
        p.name
        for p in out.parent.iterdir()
        if p not in (out, summary)
        and summary_path(p) == summary
        and p.is_file()
        and p.stat().st_size > 0
    )
    return claimants[0] if claimants else out.name


def _recorded(path: Path) -> tuple[int | None, str | None]:
    """The seed of episode 0 of ``path`` and the rules its env judged by (an env with rules,
    the town), from its summary's ``made_by``; None where the summary is missing, not ours, or
    another file's, or records none."""
    summary = summary_path(path)
    doc = _summary_doc(summary) if summary.is_file() else None
    if doc is None or _owner(path, doc) != path.name:
        return None, None
    seed = doc[MADE_BY].get("seed")
    kwargs = doc[MADE_BY].get("env_kwargs")
    rules = kwargs.get("rules") if isinstance(kwargs, dict) else None
    return (seed if _is_int(seed) else None), (rules if isinstance(rules, str) else None)


def _is_int(value: Any) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool)


def _row_problem(row: Any, base: int | None, rules: str | None = None) -> str | None:
    """Why ``row`` is not a row of ours (a file's edited or foreign line: one judged by other
    rules than the file's among them), else None."""
    if not isinstance(row, dict):
        return "not a JSON object"
    episode = row.get("episode")
    if not _is_int(episode) or episode < 0:
        return "no episode index"
    needed = ROW_KEYS[:1] if row.get("failed") is True else ROW_KEYS
    missing = [k for k in needed if k not in row]
    if missing:
        return f"episode {episode} lacks {', '.join(missing)}"
    if not _is_int(row["seed"]):
        return f"episode {episode}'s seed {row['seed']!r} is not a whole number"
    if base is not None and row["seed"] != base + episode:
        return (
            f"episode {episode} has seed {row['seed']}, but the file's episode i has seed "
            f"{base} + i"
        )
    if rules is not None and row.get("rules", rules) != rules:
        return f"episode {episode} was judged by the {row['rules']} rules, the file's by {rules}"
    if "return" in needed and not _is_finite_number(row["return"]):
        return f"episode {episode}'s return {row['return']!r} is not a finite number"
    if "length" in needed and not (_is_int(row["length"]) and row["length"] >= 0):
        return f"episode {episode}'s length {row['length']!r} is not a whole number of steps"
    return None


def _is_finite_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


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
    """Episodes already in a JSONL results file (failed ones included; a later row of a failed
    episode, its retry, supersedes it); a torn last line is left out. Rows come in the order
    episodes finished, not by index. A line that is not one of our rows raises
    :class:`ResultsError` naming it: not JSON, lacking a field every row holds (``ROW_KEYS``),
    a return that is not a finite number, an edited one whose seed is not the summary's
    ``seed`` + episode, one judged by other rules than the summary's (``made_by``'s env
    kwargs), or a second row of an episode that had finished (never run again)."""
    done: dict[int, dict[str, Any]] = {}
    if not path.is_file():
        return done
    lines, _ = _read_lines(path)
    base, rules = _recorded(path)
    for number, line in enumerate(lines, 1):
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            row = None
        problem = _row_problem(row, base, rules)
        if problem is None and done.get(row["episode"], {"failed": True}).get("failed") is not True:
            problem = f"episode {row['episode']} again, after the row of its finished run"
        if problem:
            raise ResultsError(
                f"{path}: line {number} is not a result row of `unrest evaluate` ({problem}: "
                f"{line[:60]!r}); remove the line, or choose another --out"
            )
        done[row["episode"]] = row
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


def _ours(out: Path) -> dict[str, Any] | None:
    """The record of what made ``out``, from its summary; None when there is no summary. A file
    there that is not our summary, or is another results file's, is refused (and never
    overwritten)."""
    summary = summary_path(out)
    if not summary.exists():
        return None
    doc = _summary_doc(summary)
    if doc is None:
        raise ResultsError(
            f"{summary}: exists and is not the summary of `unrest evaluate`; refusing to "
            "overwrite it: choose another --out"
        )
    owner = _owner(out, doc)
    if owner != out.name:
        raise ResultsError(
            f"{summary}: is the summary of the results file {owner}, not of {out.name}; "
            "refusing to overwrite it: choose another --out"
        )
    remedy = "evaluate into another --out, or delete the results file and its summary"
    problem = format_problem(summary, doc.get("format"), RESULTS_FORMAT, "results summary", remedy)
    if problem:
        raise ResultsError(problem)
    made_by = doc[MADE_BY]
    # The head repeats made_by's env, seed and labels: an edit of one would report the rows
    # under what did not make them.
    head = {"env": made_by.get("env"), "seed": made_by.get("seed")}
    if isinstance(made_by.get("label"), dict):
        head.update(made_by["label"])
    for key, value in head.items():
        # Summaries written before 2026-12-22 aggregate a numeric label over their rows too.
        legacy = isinstance(value, int | float) and doc.get(key) == {"mean": value, "std": 0.0}
        if key in doc and doc[key] != value and not legacy:
            raise ResultsError(
                f"{summary}: says {key} {json.dumps(doc[key])}, but its {MADE_BY} records "
                f"{json.dumps(value)}; {remedy}"
            )
    return dict(made_by)


def _check_counts(out: Path, done: dict[int, dict[str, Any]]) -> None:
    """Refuse a summary whose counts (``episodes`` finished and ``failed``, written when a run
    ends) are not those of the rows it summarises, the first ``made_by.episodes`` of them."""
    doc = _summary_doc(summary_path(out)) or {}
    asked, finished, failed = doc[MADE_BY].get("episodes"), doc.get("episodes"), doc.get("failed")
    if not (_is_int(asked) and _is_int(finished) and _is_int(failed)):
        return  # a run under way: its counts are written when it ends
    rows = [row for i, row in done.items() if i < asked]
    ok = sum(row.get("failed") is not True for row in rows)
    # A retry of a failed episode, killed before the summary, finishes more than it counted.
    if finished + failed != len(rows) or finished > ok:
        raise ResultsError(
            f"{summary_path(out)}: counts {finished} finished and {failed} failed episodes, "
            f"but {out} holds {ok} and {len(rows) - ok} of the first {asked}; evaluate into "
            "another --out, or delete the results file and its summary"
        )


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


def check_claim(out: Path, made_by: dict[str, Any]) -> None:
    """Every refusal of ``claim``, writing nothing: run before the file's lock is taken, so
    that a refused command leaves not even a lock file."""
    if out.is_dir():
        raise ResultsError(f"{out}: is a directory; --out needs a JSONL file")
    # A FIFO would block the first write, a device swallow or refuse it, and a dangling link
    # create a file elsewhere: rows go only to a regular file, or a new one.
    if (out.exists() and not out.is_file()) or (out.is_symlink() and not out.exists()):
        raise ResultsError(f"{out}: is not a regular file (a FIFO, device or dangling link)")
    recorded = _ours(out)
    has_rows = out.is_file() and out.stat().st_size > 0
    if has_rows and recorded is None:
        raise ResultsError(
            f"{out}: exists and is not a results file of `unrest evaluate` (no summary beside "
            "it); choose another --out"
        )
    if has_rows and recorded is not None:
        differs = _differences(recorded, json.loads(json.dumps(made_by)))
        if differs:
            raise ResultsError(
                f"{out}: holds results of another setting ({'; '.join(differs)}); choose "
                "another --out, or delete it and its summary"
            )
        _check_counts(out, finished_episodes(out))  # rows not ours: before any episode runs


def claim(out: Path, made_by: dict[str, Any], header: dict[str, Any]) -> None:
    """Check (``check_claim``), before any episode runs, that ``out`` may take rows of
    ``made_by``: a new file, or one of ours made by the same setting; then drop its torn last
    line and record ``made_by`` in the summary beside it."""
    check_claim(out, made_by)
    made_by = json.loads(json.dumps(made_by))  # as the summary will read back
    drop_torn_line(out)
    if _ours(out) != made_by or not (out.is_file() and out.stat().st_size > 0):
        write_summary(out, {**header, MADE_BY: made_by})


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

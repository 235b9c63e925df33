"""Every fenced snippet of the README and of docs/ runs as written.

A page's blocks run in order in one fresh directory, as a reader would type them: Python blocks
by ``exec`` in one namespace per page, shell blocks line by line, each ``unrest ...`` line in
this process through typer's CliRunner (the console script's ``app``). A block that cannot run
fails its page's test, naming the page and line; the only exceptions are the set-up commands
in ``SETUP_COMMANDS``, each with the reason it is not run here.
"""

from __future__ import annotations

import re
import shlex
import traceback
from dataclasses import dataclass
from pathlib import Path

import pytest
from typer.testing import CliRunner

from unrest.cli import app
from unrest.methods import registered, unregister

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]

PYTHON = {"python"}
SHELL = {"bash", "sh", "shell", "console"}
# A diff is an edit to the source: it is checked, not run (``check_diff``).
DIFF = {"diff"}

# Set-up of a machine, not a step of the package's use; each is run elsewhere.
SETUP_COMMANDS = {
    "make demo": "set-up, then minutes of SUMO driving; CI runs the set-up through make test",
    "make test": "CI's own command (.ci/run), which runs this test",
    "make lock": "re-resolves the lock (requirements*.txt) against the package index",
    "make docs": "the strict docs build, which make test runs before pytest",
}

_FENCE = re.compile(r"^```([^\n`]*)\n(.*?)^```[ \t]*$", re.M | re.S)


@dataclass(frozen=True)
class Block:
    page: Path
    line: int  # of the block's first line of code, 1-based
    lang: str
    code: str

    def where(self, offset: int = 0) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line + offset}"


def blocks(page: Path) -> list[Block]:
    text = page.read_text()
    return [
        Block(page, text.count("\n", 0, m.start(2)) + 1, m[1].strip(), m[2])
        for m in _FENCE.finditer(text)
    ]


def shell_commands(block: Block) -> list[tuple[int, str]]:
    """(line offset, command) of a shell block: continuations joined, comments and a
    console's output lines dropped, the ``$`` prompt removed."""
    commands: list[tuple[int, str]] = []
    pending: tuple[int, str] | None = None
    for offset, raw in enumerate(block.code.splitlines()):
        line = raw.rstrip()
        if pending is None:
            if block.lang == "console":
                if not line.startswith("$ "):
                    continue
                line = line[2:]
            pending = (offset, "")
        pending = (pending[0], pending[1] + line.removesuffix("\\"))
        if not line.endswith("\\"):
            if shlex.split(pending[1], comments=True):
                commands.append(pending)
            pending = None
    return commands


def run_shell(block: Block, runner: CliRunner) -> None:
    for offset, command in shell_commands(block):
        words = shlex.split(command, comments=True)
        where = block.where(offset)
        if " ".join(words) in SETUP_COMMANDS:
            continue
        if words[0] != "unrest":
            pytest.fail(
                f"{where}: cannot run {command!r}: a shell block may hold `unrest ...` "
                f"commands and the set-up commands {sorted(SETUP_COMMANDS)}"
            )
        result = runner.invoke(app, words[1:])
        if result.exit_code != 0:
            # A command's own exit (an error: line) says enough; anything else, its traceback.
            exception = result.exception
            detail = (
                ""
                if isinstance(exception, SystemExit)
                else "".join(traceback.format_exception(exception))
            )
            pytest.fail(f"{where}: {command!r} exited {result.exit_code}\n{result.output}{detail}")


def run_python(block: Block, namespace: dict[str, object]) -> None:
    # Leading newlines put the block's lines at their line numbers in the page, so a traceback
    # points into the Markdown file.
    # dont_inherit: a page's code runs without this file's ``from __future__`` imports.
    code = compile("\n" * (block.line - 1) + block.code, str(block.page), "exec", dont_inherit=True)
    try:
        exec(code, namespace)
    except Exception:
        pytest.fail(f"{block.where()}: the Python block raised\n{traceback.format_exc()}")


def check_diff(block: Block) -> None:
    """The file a diff edits exists, and the lines it keeps or removes are lines of it."""
    header = re.search(r"^--- a/(\S+)$", block.code, re.M)
    if header is None:
        pytest.fail(f"{block.where()}: a diff block names its file (--- a/PATH)")
    target = ROOT / header[1]
    if not target.is_file():
        pytest.fail(f"{block.where()}: the diff edits {header[1]}, which is not a file")
    lines = set(target.read_text().splitlines())
    for offset, line in enumerate(block.code.splitlines()):
        kept_or_removed = line.startswith((" ", "-")) and not line.startswith("---")
        if kept_or_removed and line[1:] not in lines:
            pytest.fail(f"{block.where(offset)}: {header[1]} has no line {line[1:]!r}")


PAGES_WITH_BLOCKS = [page for page in PAGES if blocks(page)]


@pytest.mark.parametrize(
    "page", PAGES_WITH_BLOCKS, ids=[str(p.relative_to(ROOT)) for p in PAGES_WITH_BLOCKS]
)
def test_snippets_run(page: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    namespace: dict[str, object] = {"__name__": "__docs__"}  # the module of a page's classes
    methods = set(registered())
    try:
        for block in blocks(page):
            if block.lang in PYTHON:
                run_python(block, namespace)
            elif block.lang in SHELL:
                run_shell(block, runner)
            elif block.lang in DIFF:
                check_diff(block)
            else:
                pytest.fail(
                    f"{block.where()}: a block in {block.lang or 'no language'!r} cannot be "
                    f"run; use one of {sorted(PYTHON | SHELL | DIFF)}"
                )
    finally:  # a page's own method leaves the registry as the other tests know it
        for name in set(registered()) - methods:
            unregister(name)


def test_readme_is_short() -> None:
    # The README is the way in; the reference lives in docs/.
    lines = len((ROOT / "README.md").read_text().splitlines())
    assert lines <= 100, f"README.md has {lines} lines; move the detail into docs/"


def test_shell_commands_are_split_as_a_shell_would() -> None:
    block = Block(ROOT / "README.md", 1, "console", "$ unrest fit \\\n  --seed 1  # why\nout\n")
    assert shell_commands(block) == [(0, "unrest fit   --seed 1  # why")]


@pytest.mark.parametrize(
    ("lang", "code", "says"),
    [
        ("sh", "unrest info --data missing.npz\n", "exited 2"),
        ("sh", "# a comment\nls data\n", "cannot run 'ls data'"),
        ("python", "x = 1\nraise ValueError('no')\n", "ValueError: no"),
    ],
)
def test_a_failing_block_names_its_page_and_line(
    lang: str, code: str, says: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    block = Block(ROOT / "docs" / "usage.md", 40, lang, code)
    with pytest.raises(pytest.fail.Exception) as failure:
        if lang == "python":
            run_python(block, {})
        else:
            run_shell(block, CliRunner())
    where = "docs/usage.md:41" if code.startswith("#") else "docs/usage.md:40"
    assert where in str(failure.value) and says in str(failure.value)


def test_a_diff_must_match_the_file_it_edits() -> None:
    edit = "--- a/src/unrest/envs/__init__.py\n+++ b/src/unrest/envs/__init__.py\n"
    check_diff(
        Block(
            ROOT / "README.md",
            1,
            "diff",
            edit + ' _ENVS: dict[str, tuple[str, str]] = {\n+    "x": ("a:b", "a:c"),\n',
        )
    )
    with pytest.raises(pytest.fail.Exception, match=r"README\.md:3: .* has no line"):
        check_diff(Block(ROOT / "README.md", 1, "diff", edit + " no such line\n"))

"""The ``unrest`` command line: collect -> fit (or one stage) -> evaluate, plus info, diagnose,
demo, benchmark and report; one module per family of commands, each registering on ``app``.

Every failure a user can cause is printed as one ``error:`` line and exits with status 2,
without a traceback (``unrest.cli.app.guard``).
"""

from __future__ import annotations

import logging
import sys

import typer

from unrest.cli.app import app

# Imported for their commands, in the order ``--help`` lists them: the loop, then the suites.
# isort: off
from unrest.cli import data, fit, evaluate, suite  # noqa: F401
# isort: on

# The click command behind ``app``, for the generated CLI reference (docs/cli.md, mkdocs-click).
click_command = typer.main.get_command(app)


def main() -> None:  # pragma: no cover - the console script
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    app()


__all__ = ["app", "click_command", "main"]

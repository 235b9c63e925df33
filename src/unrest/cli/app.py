"""The ``unrest`` Typer app: the error guard every command wears and the thread-policy callback.

Every failure a user can cause (a malformed dataset, a bad flag or config value, a run
directory from another configuration, an unsafe file) is printed as one ``error:`` line and
exits with status 2, without a traceback.
"""

from __future__ import annotations

import errno
import functools
import sys
from collections.abc import Callable, Sequence
from typing import Annotated, Any

import typer

# Typer vendors its own click: its refusals are these classes, not the click package's.
from typer._click.exceptions import ClickException, NoArgsIsHelpError
from typer.core import TyperGroup

from unrest.config import ConfigError, FitConfig, field_help


class _OneLineUsageErrors(TyperGroup):
    """Click's own refusals (a missing option, a value out of range, an unknown command) as the
    one ``error:`` line of every other user error, not a usage banner and a boxed message."""

    def main(
        self,
        args: Sequence[str] | None = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        windows_expand_args: bool = True,
        **extra: Any,
    ) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, False, windows_expand_args, **extra)
        try:
            # Not standalone, click raises its errors here and returns (not exits) an exit code.
            code = super().main(args, prog_name, complete_var, False, windows_expand_args, **extra)
        except NoArgsIsHelpError as e:  # the help is already printed
            sys.exit(e.exit_code)
        except ClickException as e:
            typer.echo(f"error: {e.format_message()}", err=True)
            sys.exit(e.exit_code)
        except typer.Abort:
            typer.echo("Aborted!", err=True)
            sys.exit(1)
        sys.exit(code if isinstance(code, int) else 0)


app = typer.Typer(
    cls=_OneLineUsageErrors,
    add_completion=False,
    no_args_is_help=True,
    help="UNREST: uncertainty-aware decision transformers for offline RL in stochastic "
    "environments. The loop: collect -> fit -> evaluate.",
)

_KEYS_HELP = "\n\n".join(f"{key}: {text}" for key, text in field_help(FitConfig).items())
CONFIG_EPILOG = "Configuration keys for --set KEY=VALUE and --config FILE:\n\n" + _KEYS_HELP


# A full disk, a read-only filesystem or a directory without write permission: the user's
# to fix, not a bug, so one line naming the path rather than a traceback.
# A file over the size limit (RLIMIT_FSIZE: Python ignores SIGXFSZ, so the write fails with
# EFBIG) is the same. So is a file where a directory belongs (ENOTDIR, EEXIST from mkdir) or
# the reverse (EISDIR): a run directory's folder replaced by a file.
_DISK_ERRNOS = frozenset(
    {
        errno.ENOSPC,
        errno.EROFS,
        errno.EACCES,
        errno.EDQUOT,
        errno.EFBIG,
        errno.ENOTDIR,
        errno.EEXIST,
        errno.EISDIR,
    }
)


def _user_errors() -> tuple[type[BaseException], ...]:
    from unrest.data.episode import DataError
    from unrest.evaluation.results import ResultsError
    from unrest.files import DocumentError, LockedError, UnsafePathError

    return (
        ConfigError,
        DataError,
        DocumentError,  # and its kinds: CheckpointError, runs.RunDirError
        UnsafePathError,
        LockedError,
        ResultsError,
        FileNotFoundError,
        KeyError,
    )


RESUMES = "interrupted; re-run the same command to resume"


def guard(fn: Callable[..., Any], interrupted: str = RESUMES) -> Callable[..., Any]:
    """Turn user errors into one clear line and exit status 2, and Ctrl-C into the line
    ``interrupted`` and the shell's status for SIGINT, 130 (the default line for the commands
    that resume where they were interrupted)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except KeyboardInterrupt:
            typer.echo(interrupted, err=True)
            raise typer.Exit(code=130) from None
        except _user_errors() as e:
            message = e.args[0] if isinstance(e, KeyError) and e.args else e
            typer.echo(f"error: {message}", err=True)
            raise typer.Exit(code=2) from None
        except OSError as e:
            if e.errno not in _DISK_ERRNOS:
                raise
            typer.echo(f"error: {e.filename or 'a file'}: {e.strerror}", err=True)
            raise typer.Exit(code=2) from None

    return wrapper


THREADS_HELP = (
    "torch threads of this command. 0: the policy, per model: 1 for small models (the tiny "
    "preset: parameters x batch < 5e7) or on one core, else the cores this process gets "
    "(affinity, cgroup quota) that other processes leave idle (a 0.25 s sample of /proc/stat, "
    "else the 1-minute load average), "
    "at most 8; UNREST_THREADS, then OMP_NUM_THREADS, override the policy. A count is capped "
    "at the cores this process gets. -1: torch's "
    "default (one per CPU)."
)


@app.callback()
@guard
def _threads(
    threads: Annotated[int, typer.Option("--threads", min=-1, help=THREADS_HELP)] = 0,
) -> None:
    """Set the thread policy before any command's work (a trainer refines it per model)."""
    from unrest.threads import apply_thread_policy

    try:
        apply_thread_policy(requested=threads)
    except ValueError as e:  # a bad UNREST_THREADS
        raise ConfigError(str(e)) from None

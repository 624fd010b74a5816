"""The typer app, its global options (--version, --debug) and the error handling shared by every command.

* a mistake of the user (a bad value, path, dataset, checkpoint; a network that refuses) is one
  line ``error: ...`` on stderr and exit status 2, never a traceback;
* anything else is a bug: ``internal error: ...`` with a hint to rerun with ``--debug``, exit 1;
* ``--debug`` (or ``EDGE_EMU_DEBUG=1``) prints the traceback behind either.
"""

from __future__ import annotations

import functools
import json
import logging
import sys
import traceback
from typing import Any, Callable

import typer
from rich.console import Console
from rich.table import Table
from typer._click.exceptions import ClickException, NoArgsIsHelpError  # typer >= 0.29 carries its own click
from typer.core import TyperGroup

console = Console(stderr=False)
err_console = Console(stderr=True)
_debug = [False]


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def note(text: str) -> None:
    """A line for the user on stderr (what was resolved, a warning), never wrapped."""
    err_console.print(text, highlight=False, soft_wrap=True)


def error_line(text: str, kind: str = "error") -> None:
    """``kind: text`` as one line on stderr (never wrapped at the terminal's width)."""
    err_console.print(f"[red]{kind}:[/red] {_one_line(text)}", highlight=False, soft_wrap=True)


class _Group(TyperGroup):
    """Usage errors (a typo in a choice, a missing option) as one line, like every other error."""

    def main(self, *args: Any, standalone_mode: bool = True, **kwargs: Any) -> Any:
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            rv = super().main(*args, standalone_mode=False, **kwargs)
        except NoArgsIsHelpError as exc:
            exc.show()
            sys.exit(exc.exit_code)
        except ClickException as exc:
            where = f" (see {exc.ctx.command_path} --help)" if getattr(exc, "ctx", None) else ""
            error_line(exc.format_message().replace("Value error, ", "") + where)
            sys.exit(exc.exit_code)
        except typer.Abort:
            err_console.print("aborted")
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)


app = typer.Typer(cls=_Group, add_completion=False, no_args_is_help=True,
                  help="Emulate semantic edge inference systems and adapt them to new places without labels (DASEIN).")


def _print_version(given: bool) -> None:
    if given:
        from .. import __version__

        console.print(f"edge-emu {__version__}", highlight=False)
        raise typer.Exit()


@app.callback()
def _global(
    version: bool = typer.Option(False, "--version", is_eager=True, callback=_print_version,
                                 help="Print the version and exit"),
    debug: bool = typer.Option(False, "--debug", envvar="EDGE_EMU_DEBUG",
                               help="Print the traceback behind an error [env: EDGE_EMU_DEBUG=1]"),
) -> None:
    _debug[0] = debug


def user_errors() -> tuple[type[BaseException], ...]:
    """What a user's input or environment causes (everything else is a bug)."""
    from ..channels.schedule import ScheduleError
    from ..checkpoint import CheckpointError
    from ..config import ConfigError
    from ..data import DatasetError
    from ..models import WeightsError
    from ..transport import SettingError, TransportError

    return (ConfigError, DatasetError, WeightsError, CheckpointError, ScheduleError, TransportError, SettingError,
            OSError)


def friendly(fn: Callable) -> Callable:
    """User errors -> `error: <one line>`, exit 2; anything else -> `internal error: ...`, exit 1."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any):
        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except KeyboardInterrupt:
            err_console.print("interrupted")
            raise typer.Exit(130)
        except Exception as exc:  # noqa: BLE001  (sorted below: the user's or a bug)
            if _debug[0]:
                err_console.print(traceback.format_exc(), highlight=False, markup=False)
            msg = _one_line(exc) or type(exc).__name__
            if isinstance(exc, user_errors()):
                error_line(msg)
                raise typer.Exit(2)
            error_line(f"{type(exc).__name__}: {msg} (a bug; rerun with --debug or EDGE_EMU_DEBUG=1 for the traceback)",
                       "internal error")
            raise typer.Exit(1)

    return wrapper


def log_level(verbose: bool = False) -> int:
    """INFO with -v and whenever stderr is not a terminal (CI, nohup, a pipe: the log is the progress)."""
    return logging.INFO if verbose or not sys.stderr.isatty() else logging.WARNING


def setup_logging(verbose: bool = False) -> None:
    logging.basicConfig(level=log_level(verbose), stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")


def print_table(title: str, rows: list[dict[str, Any]], columns: list[str] | None = None) -> None:
    if not rows:
        return
    columns = columns or list(rows[0].keys())
    t = Table(title=title)
    for c in columns:
        t.add_column(c)
    for r in rows:
        t.add_row(*[f"{r.get(c):.4f}" if isinstance(r.get(c), float) else str(r.get(c, "")) for c in columns])
    console.print(t)


def print_json(obj: Any) -> None:
    console.print_json(json.dumps(obj))

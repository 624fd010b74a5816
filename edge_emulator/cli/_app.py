"""The typer app and the one-line error handling shared by every command."""

from __future__ import annotations

import functools
import json
import logging
import sys
from typing import Any, Callable

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Emulate semantic edge inference systems and adapt them to new places without labels (DASEIN).")
console = Console(stderr=False)
err_console = Console(stderr=True)


def user_errors() -> tuple[type[BaseException], ...]:
    from ..cache import FeatureSet  # noqa: F401  (import check)
    from ..checkpoint import CheckpointError
    from ..config import ConfigError
    from ..data import DatasetError
    from ..models import WeightsError

    return (ConfigError, DatasetError, WeightsError, CheckpointError, FileNotFoundError, ValueError)


def friendly(fn: Callable) -> Callable:
    """Turn user errors into `error: <one line>` and exit 2."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any):
        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except KeyboardInterrupt:
            err_console.print("interrupted")
            raise typer.Exit(130)
        except user_errors() as exc:
            msg = " ".join(str(exc).split()) or type(exc).__name__
            err_console.print(f"[red]error:[/red] {msg}", highlight=False)
            raise typer.Exit(2)

    return wrapper


def setup_logging(verbose: bool = False) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")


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

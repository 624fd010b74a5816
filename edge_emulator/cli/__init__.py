"""`edge-emu`: the command-line interface (typer).

Each command lives in its own module and registers itself on ``app``. Every command turns the
errors a user can cause (bad paths, unknown names, values out of range) into one line on stderr
and exit status 2, never a traceback.
"""

from __future__ import annotations

from ._app import app
from . import train as _train  # noqa: F401  (registers commands)

for _optional in ("adapt", "experiment", "emulator", "bench"):
    try:
        __import__(f"{__name__}.{_optional}")
    except ModuleNotFoundError as _exc:  # a command module not written yet
        if _exc.name != f"{__name__}.{_optional}":
            raise


def main() -> None:
    app()


__all__ = ["app", "main"]

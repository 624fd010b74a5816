"""`edge-emu`: the command-line interface (typer).

Each command lives in its own module and registers itself on ``app``. Every command turns the
errors a user can cause (bad paths, unknown names, values out of range) into one line on stderr
and exit status 2, never a traceback.
"""

from __future__ import annotations

from ._app import app
from . import adapt as _adapt  # noqa: F401  (each module registers its commands)
from . import dashboard as _dashboard  # noqa: F401
from . import emulator as _emulator  # noqa: F401
from . import experiment as _experiment  # noqa: F401
from . import train as _train  # noqa: F401


def main() -> None:
    app()


__all__ = ["app", "main"]

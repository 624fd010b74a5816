"""Progress bars for long work (rich), silent when output is not a terminal."""

from __future__ import annotations

import sys
from contextlib import contextmanager
from typing import Iterator

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


class Bar:
    def __init__(self, progress: Progress | None, task) -> None:
        self._p, self._t = progress, task

    def __call__(self, done: int, total: int | None = None, **fields) -> None:
        if self._p is not None:
            self._p.update(self._t, completed=done, total=total, **({"info": fields["info"]} if "info" in fields else {}))


@contextmanager
def progress_bar(description: str, total: int, enabled: bool | None = None) -> Iterator[Bar]:
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        yield Bar(None, None)
        return
    cols = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            TimeRemainingColumn(), TextColumn("{task.fields[info]}")]
    with Progress(*cols, transient=False) as p:
        yield Bar(p, p.add_task(description, total=total, info=""))

"""Progress of long work: a rich bar on a terminal, plain lines otherwise (CI, nohup, a pipe).

Plain mode prints ``description: done/total (info), elapsed`` to stderr at most every
``PLAIN_EVERY_S`` seconds and once at the end, and stays silent for work shorter than that.
"""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from typing import Iterator

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

PLAIN_EVERY_S = 15.0


class Bar:
    def __init__(self, progress: Progress | None, task, description: str = "", total: int | None = None,
                 plain: bool = False) -> None:
        self._p, self._t = progress, task
        self._desc, self._total, self._plain = description, total, plain
        self._t0 = self._last = time.monotonic()
        self._done, self._info = 0, ""

    def __call__(self, done: int, total: int | None = None, **fields) -> None:
        if self._p is not None:
            self._p.update(self._t, completed=done, total=total, **({"info": fields["info"]} if "info" in fields else {}))
            return
        self._done, self._total = done, total if total is not None else self._total
        self._info = str(fields.get("info", self._info))
        now = time.monotonic()
        if self._plain and now - self._last >= PLAIN_EVERY_S:
            self._last = now
            self.line()

    def line(self) -> None:
        info = f" ({self._info})" if self._info else ""
        print(f"{self._desc}: {self._done}/{self._total}{info}, {time.monotonic() - self._t0:.0f} s",
              file=sys.stderr, flush=True)

    def finish(self) -> None:
        if self._plain and time.monotonic() - self._t0 >= PLAIN_EVERY_S:
            self.line()


@contextmanager
def progress_bar(description: str, total: int, enabled: bool | None = None) -> Iterator[Bar]:
    """``enabled``: None = a bar on a terminal, plain lines otherwise; False = silent; True = a bar."""
    if enabled is None and not sys.stderr.isatty():
        bar = Bar(None, None, description, total, plain=True)
        yield bar
        bar.finish()
        return
    if not enabled and enabled is not None:
        yield Bar(None, None)
        return
    cols = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            TimeRemainingColumn(), TextColumn("{task.fields[info]}")]
    with Progress(*cols, transient=False) as p:
        yield Bar(p, p.add_task(description, total=total, info=""))

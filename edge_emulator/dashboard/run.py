"""``edge-emu dashboard``: watch a running system from anywhere its router can be reached.

Opens a client session (``--connect``, the deploy configs' TLS through ``--zenoh-config``), a
:class:`~edge_emulator.emulator.monitor.Monitor` feeding a :class:`.state.DashboardState`, and
serves the page until stopped. Devices, the adapter, even the router may restart meanwhile: the
session reconnects and re-declares its subscribers, the page keeps its history.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

from ..transport import KeySpace, ZenohConfig, open_session
from .state import DashboardState
from .web import DashboardServer


@dataclass
class DashboardOptions:
    connect: list[str] = field(default_factory=list)
    system: str = "default"
    host: str = "127.0.0.1"
    port: int = 8765
    window: int = 100
    extra_json5: str | None = None  # the --zenoh-config document (TLS identity ...)


def serve(o: DashboardOptions, stop: threading.Event, say=print) -> None:
    """Serve the dashboard of system ``o.system`` until ``stop`` is set."""
    from ..emulator.monitor import Monitor

    ks = KeySpace(o.system)
    cfg = ZenohConfig(connect=list(o.connect), extra_json5=o.extra_json5)
    state = DashboardState(o.system, window=o.window)
    with DashboardServer(state, o.host, o.port) as server:
        say(f"dashboard: {server.url} (connecting to {', '.join(cfg.endpoints()[0])})")
        with open_session(cfg) as session:
            monitor = Monitor(session, ks, 0, o.window, listener=state.feed, rejects=state.own_rejects)
            try:
                say(f"watching system {o.system!r}; Ctrl-C stops")
                while not stop.wait(0.5):
                    pass
            finally:
                monitor.close()

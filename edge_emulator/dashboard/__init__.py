"""The live web dashboard of a running system (``edge-emu up --dashboard``, ``edge-emu dashboard``).

It is a Zenoh client like any other: the emulator's :class:`~edge_emulator.emulator.monitor.Monitor`
subscribes and decodes, :class:`.state.DashboardState` aggregates, :class:`.web.DashboardServer`
serves the page (``static/``, JavaScript bundled, nothing from the internet) and streams snapshots
with Server-Sent Events. A top layer: nothing else in the package imports it.
"""

from .rounds import AdapterState, Outcome, RoundTracker
from .state import DashboardState
from .web import DashboardServer

__all__ = ["AdapterState", "DashboardServer", "DashboardState", "Outcome", "RoundTracker"]

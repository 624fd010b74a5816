"""`edge-emu dashboard`: the live web page of a running system, from any host that reaches its router.

The options ``--dashboard-host`` / ``--dashboard-port`` are declared here once; ``up --dashboard``
takes the same two.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path
from typing import Annotated, Any, Iterator, List, Optional

import typer

from ..config import ConfigError
from ._app import app, console, friendly

DEFAULT_DASHBOARD_PORT = 8765
DashboardHostOpt = Annotated[str, typer.Option(
    "--dashboard-host", help="Address the dashboard's web page listens on (it has no login: keep it on loopback "
                             "unless the network is trusted)")]
DashboardPortOpt = Annotated[int, typer.Option(
    "--dashboard-port", help="Port of the dashboard's web page (0: a free one)")]


def check_dashboard_host(host: str, port: int) -> None:
    """Refuse a bad port (one line); warn when the page is served off loopback."""
    from ..dashboard.web import is_loopback

    if not 0 <= port <= 65535:
        raise ConfigError(f"--dashboard-port must be within 0..65535, got {port}")
    if not host:
        raise ConfigError("--dashboard-host must not be empty")
    if not is_loopback(host):
        logging.getLogger(__name__).warning("the dashboard on %s is reachable off this host, without a login", host)


@contextlib.contextmanager
def up_dashboard(enabled: bool, host: str, port: int, system: str, window: int, say) -> Iterator[dict[str, Any]]:
    """``up --dashboard``: the page served while ``up`` runs; yields ``run_up``'s extra arguments
    (the monitor's listener and refusal counter), ``{}`` when not enabled."""
    if not enabled:
        yield {}
        return
    from ..dashboard import DashboardServer, DashboardState

    check_dashboard_host(host, port)
    state = DashboardState(system, window=window)
    with DashboardServer(state, host, port) as server:
        say(f"dashboard: {server.url}")
        yield {"listener": state.feed, "rejects": state.own_rejects}


@app.command()
@friendly
def dashboard(
    connect: List[str] = typer.Option([], "--connect", help="Router endpoint(s), e.g. tls/10.0.0.1:7447 (default tcp/127.0.0.1:7447)"),
    system: str = typer.Option("default", "--system", help="System id (key prefix edge/<system>)"),
    zenoh_config: Optional[Path] = typer.Option(None, "--zenoh-config", help="Extra Zenoh settings (json5), e.g. the monitor identity's mutual TLS from deploy/gen-certs.sh; default: $EDGE_EMU_ZENOH_CONFIG"),
    dashboard_host: DashboardHostOpt = "127.0.0.1",
    dashboard_port: DashboardPortOpt = DEFAULT_DASHBOARD_PORT,
    window: int = typer.Option(100, "--window", help="Accuracy over the last N labeled frames"),
    insecure: bool = typer.Option(False, "--insecure", help="Allow a plain (unencrypted) router endpoint off loopback"),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Serve a live web page of a running system: devices, links, server, adaptation rounds, accuracy."""
    import os
    import signal
    import threading

    from ..dashboard.run import DashboardOptions, serve
    from ..emulator.common import zenoh_extra_json5
    from ..transport import KeySpace, TransportError, parse_endpoint
    from .emulator import check_exposure

    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    for ep in connect:
        parse_endpoint(ep)
    KeySpace(system)  # a bad system id: one line, before any work
    if window < 1:
        raise ConfigError(f"--window must be >= 1, got {window}")
    check_dashboard_host(dashboard_host, dashboard_port)
    if zenoh_config is not None:
        if not zenoh_config.is_file():
            raise FileNotFoundError(f"zenoh config not found: {zenoh_config}")
        os.environ["EDGE_EMU_ZENOH_CONFIG"] = str(zenoh_config.resolve())
    check_exposure("dashboard", list(connect), insecure=insecure)
    stop = threading.Event()
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda signum, frame: stop.set())
    try:
        serve(DashboardOptions(connect=list(connect), system=system, host=dashboard_host, port=dashboard_port,
                               window=window, extra_json5=zenoh_extra_json5()), stop,
              say=lambda s: console.print(s, highlight=False))
    except TransportError as exc:
        raise ConfigError(str(exc)) from None

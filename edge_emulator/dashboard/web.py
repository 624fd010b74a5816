"""The dashboard's web server: one page, its bundled files, and the snapshots it streams.

Starlette routes served by uvicorn on a thread of the calling process:

* ``/``: the page (``static/index.html``); ``/static/...``: its script, style and the vendored
  uPlot (``static/uplot/``, see its ``VERSION``); nothing is loaded from anywhere else (the
  ``Content-Security-Policy`` header says so to the browser too);
* ``/events``: Server-Sent Events, one snapshot (:meth:`DashboardState.snapshot`) every
  ``period_s`` (the browser's ``EventSource`` reconnects by itself);
* ``/api/snapshot``: the current snapshot, once (for scripts and tests).

Binds 127.0.0.1 unless given another host: the page has no authentication.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import logging
import socket
import threading
from pathlib import Path

from ..config import ConfigError
from .state import DashboardState

log = logging.getLogger(__name__)

STATIC = Path(__file__).resolve().parent / "static"
CSP = ("default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data:; "
       "connect-src 'self'; font-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def bind(host: str, port: int) -> socket.socket:
    """A listening socket on ``host:port`` (0: a free port); ``ValueError`` (one line) if taken."""
    if not 0 <= int(port) <= 65535:
        raise ConfigError(f"dashboard port must be within 0..65535, got {port}")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, int(port)))
    except OSError as exc:
        sock.close()
        raise ConfigError(f"cannot serve the dashboard on {host}:{port}: {exc.strerror}") from None
    sock.listen(64)
    return sock


def make_app(state: DashboardState, stop: threading.Event, period_s: float = 0.5):
    """The Starlette application of ``state``'s page."""
    from starlette.applications import Starlette
    from starlette.middleware import Middleware
    from starlette.middleware.base import BaseHTTPMiddleware
    from starlette.responses import FileResponse, JSONResponse, StreamingResponse
    from starlette.routing import Mount, Route
    from starlette.staticfiles import StaticFiles

    def dumps(obj) -> str:
        return json.dumps(obj, allow_nan=False, separators=(",", ":"))

    async def index(request):
        return FileResponse(STATIC / "index.html", media_type="text/html")

    async def snapshot(request):
        return JSONResponse(state.snapshot())

    async def events(request):
        async def stream():
            yield "retry: 1000\n\n"
            while not stop.is_set():
                yield f"data: {dumps(state.snapshot())}\n\n"
                await asyncio.sleep(period_s)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    async def headers(request, call_next):
        response = await call_next(request)
        response.headers["Content-Security-Policy"] = CSP
        response.headers["X-Content-Type-Options"] = "nosniff"
        return response

    return Starlette(routes=[Route("/", index), Route("/api/snapshot", snapshot), Route("/events", events),
                             Mount("/static", StaticFiles(directory=STATIC), name="static")],
                     middleware=[Middleware(BaseHTTPMiddleware, dispatch=headers)])


class DashboardServer:
    """Serves ``state``'s page on ``host:port`` from a background thread until :meth:`stop`."""

    def __init__(self, state: DashboardState, host: str = "127.0.0.1", port: int = 8765, period_s: float = 0.5) -> None:
        if not 0.05 <= period_s <= 1.0:
            raise ConfigError(f"the dashboard's update period must be within 0.05..1 s, got {period_s}")
        self.state, self.host, self.period_s = state, host, float(period_s)
        self._sock = bind(host, port)
        self.port = self._sock.getsockname()[1]
        self._stop = threading.Event()
        self._server = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def start(self, timeout_s: float = 10.0) -> "DashboardServer":
        import uvicorn

        config = uvicorn.Config(make_app(self.state, self._stop, self.period_s), log_level="warning",
                                lifespan="off", timeout_graceful_shutdown=2, access_log=False)
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [self._sock]},
                                        name="dashboard", daemon=True)
        self._thread.start()
        for _ in range(int(timeout_s / 0.05)):
            if self._server.started or not self._thread.is_alive():
                break
            self._stop.wait(0.05)
        if not self._server.started:
            self.stop()
            raise RuntimeError(f"the dashboard did not start on {self.url}")
        log.info("dashboard on %s", self.url)
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(5.0)
        try:
            self._sock.close()
        except OSError:
            pass

    def __enter__(self) -> "DashboardServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

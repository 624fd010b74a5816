"""Zenoh session configuration and helpers.

Topology: one Zenoh *router* (a Python session opened with ``mode="router"`` is the router;
there is no separate ``zenohd``), the device / server / adapter processes as *clients*
connecting to it.  Multicast scouting is off unless asked for, so nothing leaves the
configured endpoints.

Reconnection (measured with eclipse-zenoh 1.10 on loopback): a client whose router goes
away keeps retrying the configured ``connect`` endpoints in the background, re-declares its
subscribers, publishers and liveliness tokens when the router is back, and puts made after
that arrive again.  What the generated config sets for that:

* clients: ``connect/exit_on_failure: false`` and ``connect/timeout_ms`` =
  ``ZenohConfig.connect_timeout_ms`` (default 10 s): how long :func:`open_session` waits for
  the *first* connection before raising (``-1`` waits forever, ``0`` fails at once, which is
  zenoh's client default).  Peers / routers keep zenoh's default (connect in the background).
* ``connect/retry``: ``period_init_ms=ZenohConfig.retry_init_ms`` (250), ``period_max_ms=
  retry_max_ms`` (1000), factor 2: the backoff of both the first connect and reconnects.
  Zenoh's default (1000 -> 4000 ms) also reconnects, just up to 4 s later.
* ``scouting/delay: 0`` for a router without multicast scouting (zenoh otherwise waits 500 ms
  in ``open``, for scouting answers that cannot come).
* ``transport/link/rx/max_message_size`` = ``ZenohConfig.max_message_bytes`` (64 MiB, zenoh's
  default is 1 GiB): the largest message a session accepts from a link (a weight bundle is a few
  MiB at most); the message decoders cap each kind far below (``MAX_PAYLOAD_BYTES``).

Anything else goes through ``ZenohConfig.extra_json5``: a JSON5 document in zenoh's own config
format, merged over the generated config (its settings win).
"""

from __future__ import annotations

import json
import logging
import re
import socket
import threading
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import zenoh

from .keys import SettingError

__all__ = [
    "DEFAULT_ROUTER_ENDPOINT",
    "MAX_MESSAGE_BYTES",
    "Endpoint",
    "TransportError",
    "ZenohConfig",
    "build_config",
    "free_port",
    "open_session",
    "parse_endpoint",
    "run_router",
]

log = logging.getLogger(__name__)

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
MAX_MESSAGE_BYTES = 64 << 20  # zenoh's receive limit per message (its default: 1 GiB)
MODES = ("client", "peer", "router")
PROTOCOLS = ("tcp", "udp", "tls", "quic")


class TransportError(RuntimeError):
    """A session could not be opened (bad config, router unreachable, port taken)."""


# --------------------------------------------------------------------------- endpoints
class Endpoint(NamedTuple):
    proto: str
    host: str
    port: int
    suffix: str = ""  # zenoh endpoint metadata / config ("?..." / "#..."), kept verbatim

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.proto}/{host}:{self.port}{self.suffix}"


_ENDPOINT_RE = re.compile(
    r"^(?P<proto>[a-z0-9]+)/(?:\[(?P<v6>[0-9A-Fa-f:.%a-zA-Z]+)\]|(?P<host>[^/\[\]:#?\s]+)):"
    r"(?P<port>[0-9]{1,5})(?P<suffix>[?#]\S*)?$"
)


def parse_endpoint(text: str) -> Endpoint:
    """Validate ``"tcp/HOST:PORT"`` (``[v6]`` hosts, udp/tls/quic also allowed).

    Raises ``ValueError`` with a one-line message on anything else.
    """
    if not isinstance(text, str):
        raise SettingError(f"endpoint must be a string like 'tcp/127.0.0.1:7447', got {type(text).__name__}")
    s = text.strip()
    m = _ENDPOINT_RE.match(s)
    if m is None:
        hint = f" (did you mean 'tcp/{s}'?)" if "/" not in s and ":" in s else ""
        raise SettingError(f"bad endpoint {text!r}: expected PROTO/HOST:PORT, e.g. 'tcp/127.0.0.1:7447'{hint}")
    proto = m["proto"]
    if proto not in PROTOCOLS:
        raise SettingError(f"bad endpoint {text!r}: protocol {proto!r} not one of {'/'.join(PROTOCOLS)}")
    port = int(m["port"])
    if port > 65535:
        raise SettingError(f"bad endpoint {text!r}: port {port} out of range 0..65535")
    host = m["v6"] if m["v6"] is not None else m["host"]
    return Endpoint(proto, host, port, m["suffix"] or "")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (bind to port 0, read it back, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


# --------------------------------------------------------------------------- config
@dataclass
class ZenohConfig:
    """What a process needs to join the emulator's Zenoh network.

    ``connect`` / ``listen`` are endpoint strings (``tcp/HOST:PORT``).  A router with no
    ``listen`` listens on :data:`DEFAULT_ROUTER_ENDPOINT`; a client with no ``connect``
    connects there.
    """

    mode: str = "client"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    scouting_multicast: bool = False
    extra_json5: str | None = None
    connect_timeout_ms: int = 10_000
    retry_init_ms: int = 250
    retry_max_ms: int = 1_000
    max_message_bytes: int = MAX_MESSAGE_BYTES

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise SettingError(f"zenoh mode must be one of {'/'.join(MODES)}, got {self.mode!r}")
        if isinstance(self.connect, str) or isinstance(self.listen, str):
            raise SettingError("ZenohConfig.connect / listen must be lists of endpoint strings")
        for ep in [*self.connect, *self.listen]:
            parse_endpoint(ep)
        if self.connect_timeout_ms < -1:
            raise SettingError(f"connect_timeout_ms must be >= -1 (-1 = wait forever), got {self.connect_timeout_ms}")
        if not (0 < self.retry_init_ms <= self.retry_max_ms):
            raise SettingError("need 0 < retry_init_ms <= retry_max_ms")
        if not 65536 <= self.max_message_bytes <= (1 << 30):
            raise SettingError(f"max_message_bytes must be within 64 KiB .. 1 GiB, got {self.max_message_bytes}")

    def endpoints(self) -> tuple[list[str], list[str]]:
        """(connect, listen) with the mode's defaults filled in."""
        connect = [str(parse_endpoint(e)) for e in self.connect]
        listen = [str(parse_endpoint(e)) for e in self.listen]
        if self.mode == "router" and not listen:
            listen = [DEFAULT_ROUTER_ENDPOINT]
        if self.mode == "client" and not connect:
            connect = [DEFAULT_ROUTER_ENDPOINT]
        return connect, listen


def _leaf_diff(new, base, path: str, out: dict[str, object]) -> None:
    if isinstance(new, dict) and isinstance(base, dict):
        for k, v in new.items():
            _leaf_diff(v, base.get(k), f"{path}/{k}" if path else k, out)
    elif new != base:
        out[path] = new


def _extra_overrides(extra_json5: str) -> dict[str, object]:
    """Settings of a zenoh JSON5 config document that differ from zenoh's defaults, as
    ``{"a/b/c": value}``.  zenoh parses (and validates) the JSON5 itself."""
    try:
        extra = zenoh.Config.from_json5(extra_json5)
    except Exception as e:  # zenoh.ZError
        raise SettingError(f"bad extra_json5 zenoh config: {str(e).splitlines()[0]}") from None
    out: dict[str, object] = {}
    _leaf_diff(json.loads(str(extra)), json.loads(str(zenoh.Config())), "", out)
    return out


def build_config(cfg: ZenohConfig) -> zenoh.Config:
    """The ``zenoh.Config`` for ``cfg`` (see module docstring for what is set and why)."""
    connect, listen = cfg.endpoints()
    scouting: dict[str, object] = {"multicast": {"enabled": bool(cfg.scouting_multicast)}}
    if cfg.mode == "router" and not cfg.scouting_multicast:
        scouting["delay"] = 0
    doc = {
        "mode": cfg.mode,
        "connect": {
            "endpoints": connect,
            "retry": {
                "period_init_ms": cfg.retry_init_ms,
                "period_max_ms": cfg.retry_max_ms,
                "period_increase_factor": 2,
            },
        },
        "listen": {"endpoints": listen},
        "scouting": scouting,
        "transport": {"link": {"rx": {"max_message_size": int(cfg.max_message_bytes)}}},
    }
    if cfg.mode == "client":  # peers / routers keep zenoh's "connect in the background forever"
        doc["connect"].update(timeout_ms=cfg.connect_timeout_ms, exit_on_failure=False)
    conf = zenoh.Config.from_json5(json.dumps(doc))
    if cfg.extra_json5:
        for key, value in _extra_overrides(cfg.extra_json5).items():
            conf.insert_json5(key, json.dumps(value))
    return conf


def open_session(cfg: ZenohConfig | None = None) -> zenoh.Session:
    """Open a session; raises :class:`TransportError` (one line) if zenoh refuses.

    The caller must close it (``with open_session(cfg) as s:`` or ``s.close()``): a process
    with callback subscribers that exits without closing hangs.
    """
    cfg = cfg or ZenohConfig()
    conf = build_config(cfg)
    connect, listen = cfg.endpoints()
    try:
        return zenoh.open(conf)
    except Exception as e:  # zenoh.ZError
        first = str(e).split(" at /")[0].splitlines()[0] if str(e) else type(e).__name__
        where = f"connect={connect} listen={listen}"
        raise TransportError(f"cannot open zenoh {cfg.mode} session ({where}): {first}") from None


def run_router(
    listen: str = DEFAULT_ROUTER_ENDPOINT,
    stop_event: threading.Event | None = None,
    *,
    extra_json5: str | None = None,
    on_ready: Callable[[zenoh.Session], None] | None = None,
    poll_s: float = 0.5,
) -> None:
    """Be the Zenoh router on ``listen`` until ``stop_event`` is set (or Ctrl-C)."""
    ep = str(parse_endpoint(listen))
    stop_event = stop_event or threading.Event()
    session = open_session(ZenohConfig(mode="router", listen=[ep], extra_json5=extra_json5))
    try:
        log.info("zenoh router %s listening on %s", session.zid(), ep)
        if on_ready is not None:
            on_ready(session)
        while not stop_event.wait(poll_s):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
        log.info("zenoh router on %s stopped", ep)

"""Thin Zenoh helpers shared by the process mains: liveliness tracking, fetching the latest
rollout from the adaptation service's queryable, and reliable publishers."""

from __future__ import annotations

import logging
import threading
from typing import Any, Callable

import zenoh

from ..transport import KeySpace, WireError, parse_key, safe_callback

log = logging.getLogger(__name__)


def block_publisher(session, key: str, priority=None):
    kw = {"congestion_control": zenoh.CongestionControl.BLOCK}
    if priority is not None:
        kw["priority"] = priority
    return session.declare_publisher(key, **kw)


class AliveTracker:
    """Who is up: ``{role: set(ids)}`` from the liveliness tokens under ``alive/**``.

    Bounded: at most ``max_ids`` ids per role; a token beyond that is refused
    (``too_many_ids``, counted) until one of the known ids goes down."""

    def __init__(self, session, ks: KeySpace, rejects, on_change: Callable[[str, str, bool], None] | None = None,
                 max_ids: int = 256) -> None:
        self._lock = threading.Lock()
        self.max_ids = int(max_ids)
        self.up: dict[str, set[str]] = {}
        self.on_change = on_change
        self._sub = session.liveliness().declare_subscriber(
            ks.alive_all(), safe_callback(self._on, rejects, name="liveliness"), history=True)

    def _on(self, sample) -> None:
        p = parse_key(str(sample.key_expr))
        up = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            ids = self.up.setdefault(p.role, set())
            if up and p.id not in ids and len(ids) >= self.max_ids:
                raise WireError("too_many_ids", f"more than {self.max_ids} {p.role} tokens; {p.id!r} ignored")
            (ids.add if up else ids.discard)(p.id)
        if self.on_change is not None:
            self.on_change(p.role, p.id, up)

    def ids(self, role: str) -> set[str]:
        with self._lock:
            return set(self.up.get(role, ()))

    def devices(self) -> set[int]:
        return {int(i) for i in self.ids("device") if i.isdigit()}

    def undeclare(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # noqa: BLE001
            pass


def fetch(session, selector: str, handle: Callable[[Any, str], Any], timeout: float = 2.0) -> int:
    """``get`` the selector; pass each reply's payload and key to ``handle``; number of replies."""
    n = 0
    try:
        replies = session.get(selector, timeout=timeout)
        for reply in replies:
            ok = reply.ok
            if ok is None:
                continue
            n += 1
            handle(ok.payload, str(ok.key_expr))
    except Exception as exc:  # noqa: BLE001 - no queryable, router away: nothing to fetch
        log.debug("get %s failed: %s", selector, exc)
    return n

"""Thin Zenoh helpers shared by the process mains: liveliness tracking, fetching the latest
rollout from the adaptation service's queryable (once, :func:`fetch`, and for ever,
:class:`RolloutPoller`), and reliable publishers."""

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


class RolloutPoller:
    """Keeps a party on the current rollout whatever it missed (it restarted while the adaptation
    service was down, a commit was lost): every ``period_s`` (and at once on :meth:`poke`) it asks
    the adapter's queryable for the latest commit (small), and when that names a version whose
    bundle this party lacks, for its bundle too. On its own thread, so a slow or absent adapter
    never stalls the party's frames; every refusal is counted like a pushed message's."""

    def __init__(self, session, vm, bundle_sel: str, commit_sel: str, rejects, *, period_s: float = 2.0,
                 timeout_s: float = 2.0, on_staged: Callable[[], None] | None = None) -> None:
        self.session, self.vm, self.bundle_sel, self.commit_sel = session, vm, bundle_sel, commit_sel
        self.rejects, self.period_s, self.timeout_s, self.on_staged = rejects, float(period_s), float(timeout_s), on_staged
        self.polls = 0
        self._stop = threading.Event()
        self._poke = threading.Event()
        self._thread: threading.Thread | None = None

    def _bundle(self, payload) -> None:
        if self.vm.on_bundle(payload) is not None and self.on_staged is not None:
            self.on_staged()

    def poll(self) -> None:
        """One round: the commit, then (if it names a version not held) the bundle."""
        self.polls += 1
        commit = safe_callback(lambda p, k: self.vm.on_commit(p), self.rejects, name="poll commit")
        bundle = safe_callback(lambda p, k: self._bundle(p), self.rejects, name="poll bundle")
        fetch(self.session, self.commit_sel, commit, timeout=self.timeout_s)
        if self.vm.needs_bundle():
            fetch(self.session, self.bundle_sel, bundle, timeout=self.timeout_s)

    def poke(self) -> None:
        self._poke.set()

    def start(self) -> "RolloutPoller":
        def loop() -> None:
            while not self._stop.is_set():
                self._poke.wait(self.period_s)
                self._poke.clear()
                if self._stop.is_set():
                    break
                try:
                    self.poll()
                except Exception as exc:  # noqa: BLE001 - session closing
                    log.debug("rollout poll: %s", exc)

        self._thread = threading.Thread(target=loop, name="rollout-poll", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._poke.set()
        if self._thread is not None:
            self._thread.join(self.timeout_s + 1.0)

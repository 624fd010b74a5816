"""Model versions of one party (a device or the edge server) and the rollout's switch schedule.

Rollout protocol (the adaptation service drives it, :mod:`edge_emulator.adapter.core`):

1. the adapter publishes version ``v``'s signed bundles: device k's compressor on
   ``rollout/<v>/device/<k>``, the decoder on ``rollout/<v>/server``;
2. each party verifies its bundle (HMAC, SHA-256, names, shapes, finite values;
   :func:`~edge_emulator.transport.unpack_bundle`) and *stages* it without using it; a refused
   bundle is counted and logged and the party stays on its version. The party's status
   message then says ``staged = v`` and the staged bundle's SHA-256 (``staged_sha``), and once
   it switched, ``version = v`` and that bundle's SHA-256 (``active_sha``): the acknowledgements
   the adapter checks against the bundles it signed;
3. when every party that is up has staged ``v``, the adapter publishes a signed commit
   ``{version: v, switch_frame: F, sha256: {party: digest}}``, ``F`` far enough ahead that the
   commit is everywhere before frame ``F`` is captured;
4. every party switches exactly at frame ``F``: device k encodes frames ``< F`` with its old
   compressor and frames ``>= F`` with the new one (stamping the version in each envelope),
   the server decodes frames ``< F`` with the old decoder and frames ``>= F`` with the new one,
   and keeps the old decoder until every frame before ``F`` is done. A view whose version
   differs from its frame's version is never decoded with the wrong decoder (it is zeroed and
   the frame counted as mismatched).

A party that (re)starts after a commit asks the adapter's queryable for the latest bundle and
commit and applies them (a switch frame in the past means: switch now).
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from typing import Any, Callable, Mapping

from ..transport import BundleRejected, WireError, decode, unpack_bundle
from .common import check_commit

log = logging.getLogger(__name__)


class VersionManager:
    """Thread-safe: bundles and commits arrive on zenoh threads, frames on the main thread."""

    def __init__(self, party: str, key: bytes, expected_shapes: Mapping[str, tuple], rejects,
                 initial_state: dict | None = None, on_activate: Callable[[int, dict], None] | None = None) -> None:
        self.party = party
        self.key = key
        self.expected_shapes = {k: tuple(v) for k, v in expected_shapes.items()}
        self.rejects = rejects
        self.on_activate = on_activate
        self._lock = threading.RLock()
        self.active = 0
        self.states: dict[int, dict] = {0: initial_state or {}}
        self.sha: dict[int, str] = {}
        self.schedule: dict[int, int] = {0: -(1 << 62)}  # version -> switch frame
        self._pending_commits: dict[int, dict] = {}
        self.switched_at: float | None = None
        self.switch_frames: dict[int, int] = {}
        self.history: list[dict] = []

    # -- incoming ----------------------------------------------------------------------------
    def on_bundle(self, payload: Any) -> int | None:
        """Verify and stage a bundle; returns the staged version, None for a duplicate.

        Raises BundleRejected (the caller's safe_callback counts it)."""
        try:
            msg = decode(payload, "weights")
        except WireError as e:
            raise BundleRejected("envelope", f"weights envelope: {e}") from None
        hint = msg.get("version")
        with self._lock:
            if isinstance(hint, int) and (hint in self.states or hint <= self.active):
                return None  # a re-send of what we hold already
        version, state, meta = unpack_bundle(payload, key=self.key, expected_shapes=self.expected_shapes,
                                             party=self.party, min_version=self.active + 1)
        sha = json.loads(msg["header"])["sha256"]
        with self._lock:
            if version in self.states:
                return None
            self.states[version] = state
            self.sha[version] = sha
            log.info("%s: staged version %d (sha256 %s)", self.party, version, sha[:12])
            pending = self._pending_commits.pop(version, None)
        if pending is not None:
            self._apply_commit(pending)
        return version

    def on_commit(self, payload: Any) -> int | None:
        msg = decode(payload, "commit")
        check_commit(msg, self.key)
        return self._apply_commit(msg)

    def _apply_commit(self, msg: dict) -> int | None:
        v, frame = int(msg["version"]), int(msg["switch_frame"])
        with self._lock:
            if v in self.schedule:
                return None
            if v <= self.active:
                return None
            if v not in self.states:
                self._pending_commits[v] = msg  # its bundle is on its way (or must be fetched)
                return None
            want = dict(msg["sha256"]).get(self.party)
            if want is not None and want != self.sha.get(v):
                raise WireError("commit_sha_mismatch", f"commit for version {v} names another bundle for {self.party}")
            self.schedule[v] = frame
            log.info("%s: version %d commits at frame %d", self.party, v, frame)
            return v

    # -- queries -----------------------------------------------------------------------------
    def needs_bundle(self) -> bool:
        with self._lock:
            return bool(self._pending_commits)

    def version_for(self, frame: int) -> int:
        """The version a frame belongs to under the committed schedule."""
        with self._lock:
            return max(v for v, f in self.schedule.items() if f <= frame)

    def state_of(self, version: int) -> dict | None:
        with self._lock:
            return self.states.get(version)

    @property
    def staged(self) -> int | None:
        with self._lock:
            ahead = [v for v in self.states if v > self.active]
            return max(ahead) if ahead else None

    def staged_sha(self) -> str | None:
        s = self.staged
        return self.sha.get(s) if s is not None else None

    def known(self, version: int) -> bool:
        with self._lock:
            return version in self.states

    # -- switching ---------------------------------------------------------------------------
    def advance(self, frame: int) -> int | None:
        """Activate the version of ``frame`` if it is newer; returns the new version or None."""
        v = self.version_for(frame)
        with self._lock:
            if v <= self.active:
                return None
            old, self.active = self.active, v
            self.switched_at = time.time()
            self.switch_frames[v] = frame
            self.history.append({"version": v, "from": old, "frame": frame, "switch_frame": self.schedule[v],
                                 "t": self.switched_at})
            state = self.states[v]
        log.info("%s: switched %d -> %d at frame %d", self.party, old, v, frame)
        if self.on_activate is not None:
            self.on_activate(v, state)
        return v

    def prune(self, oldest_open_frame: int | None) -> None:
        """Forget versions no open or future frame can belong to (keep the active one)."""
        with self._lock:
            keep_from = self.version_for(oldest_open_frame) if oldest_open_frame is not None else self.active
            keep_from = min(keep_from, self.active)
            older = [v for v in self.states if v < self.active]
            if older:  # and the one before the active version, for stragglers of its last frames
                keep_from = min(keep_from, max(older))
            for v in [v for v in self.states if v < keep_from]:
                del self.states[v]

    def status(self) -> dict[str, Any]:
        with self._lock:
            return {"version": self.active, "active_sha": self.sha.get(self.active), "staged": self.staged,
                    "staged_sha": self.staged_sha(), "switched_at": self.switched_at}


def sha256_hex(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()

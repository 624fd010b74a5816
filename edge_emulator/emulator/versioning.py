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

Replays. A party bound to a deployment (``system`` id and ``base``, the digest of the base
checkpoint every party loads, :func:`base_digest`) refuses bundles and commits signed for another
system (``wrong_system``) or base (``wrong_base``). With a ``state_path`` it persists the highest
version it accepted (staged) with its bundle's SHA-256 and rollout id (fsynced), and after a
restart refuses anything older (``stale_version``) and that version with other weights
(``version_conflict``, as for any version it holds); the same version and bundle again is how a
restarted party catches up.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping

from ..transport import BundleRejected, WireError, decode, state_digest, unpack_bundle
from ..transport.weights import check_commit
from .common import write_json_atomic

log = logging.getLogger(__name__)


class VersionManager:
    """Thread-safe: bundles and commits arrive on zenoh threads, frames on the main thread."""

    def __init__(self, party: str, key: bytes, expected_shapes: Mapping[str, tuple], rejects,
                 initial_state: dict | None = None, on_activate: Callable[[int, dict], None] | None = None, *,
                 system: str | None = None, base: str | None = None, state_path: Path | None = None,
                 shapes_for: Callable[[dict], Mapping[str, tuple]] | None = None,
                 max_shapes: Mapping[str, tuple] | None = None) -> None:
        self.party = party
        self.system, self.base = system, base
        self.state_path = Path(state_path) if state_path is not None else None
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
        self.rollout_ids: dict[int, str | None] = {}
        # a bundle's expected size (its tensors as float32, twice over for slack, + header and
        # envelope): the cap checked before a payload is copied
        # ``shapes_for``: the shapes a bundle must have as a function of its signed meta (a version
        # with another CR carries its ``a_out`` there); ``max_shapes``: the largest it may name
        self.shapes_for = shapes_for
        n = sum(math.prod(s) for s in (max_shapes or self.expected_shapes).values())
        self.max_bundle_bytes = 8 * n + (64 << 10)
        # the highest version this party accepted (persisted): nothing older is taken again
        self.floor, self.floor_sha, self.floor_rollout = 0, None, None
        self._load_floor()

    # -- the persisted floor -----------------------------------------------------------------
    def _load_floor(self) -> None:
        p = self.state_path
        if p is None or not p.exists():
            return
        try:
            d = json.loads(p.read_text())
            if (d.get("party"), d.get("system"), d.get("base")) != (self.party, self.system, self.base):
                log.warning("%s: %s belongs to another deployment (party/system/base); starting fresh", self.party, p)
                return
            self.floor, self.floor_sha, self.floor_rollout = int(d["version"]), str(d["sha256"]), d.get("rollout")
            log.info("%s: accepted version %d before (sha256 %s)", self.party, self.floor, self.floor_sha[:12])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            self.rejects.inc("party_state_unreadable")
            log.warning("%s: party state %s unreadable (%s); starting fresh", self.party, p, exc)

    def _save_floor(self, version: int, sha: str, rollout: str | None) -> None:
        self.floor, self.floor_sha, self.floor_rollout = version, sha, rollout
        if self.state_path is not None:
            write_json_atomic(self.state_path, {"party": self.party, "system": self.system, "base": self.base,
                                                "version": version, "sha256": sha, "rollout": rollout,
                                                "t": time.time()}, fsync=True)

    # -- incoming ----------------------------------------------------------------------------
    def on_bundle(self, payload: Any) -> int | None:
        """Verify and stage a bundle; returns the staged version, None for a duplicate.

        Raises BundleRejected (the caller's safe_callback counts it)."""
        try:
            msg = decode(payload, "weights", max_bytes=self.max_bundle_bytes)
        except WireError as e:
            raise BundleRejected("too_large" if e.reason == "too_large" else "envelope", f"weights envelope: {e}") from None
        hint = msg.get("version")
        try:
            hint_sha = json.loads(msg["header"])["sha256"] if msg.get("header") else None
        except (ValueError, KeyError, TypeError):
            hint_sha = None
        with self._lock:
            if isinstance(hint, int) and hint in self.sha and self.sha[hint] == hint_sha:
                return None  # a re-send of what we hold already
        version, state, meta = unpack_bundle(payload, key=self.key,
                                             expected_shapes=self.shapes_for or self.expected_shapes,
                                             party=self.party, system=self.system, base=self.base,
                                             max_bytes=self.max_bundle_bytes)
        h = json.loads(msg["header"])
        sha, rollout = h["sha256"], h.get("rollout")
        with self._lock:
            known = self.sha.get(version)
            if known == sha:
                return None
            if known is not None or (version == self.floor and self.floor_sha not in (None, sha)):
                raise BundleRejected("version_conflict", f"version {version} with other weights than the bundle "
                                     f"{self.party} accepted (sha256 {(known or self.floor_sha)[:12]})")
            if version <= self.active or version < self.floor:
                raise BundleRejected("stale_version", f"bundle version {version}: {self.party} accepted version "
                                     f"{max(self.floor, self.active)} already (a replay?)")
            self.states[version] = state
            self.sha[version] = sha
            self.rollout_ids[version] = rollout
            if version > self.floor:
                self._save_floor(version, sha, rollout)
            log.info("%s: staged version %d (sha256 %s)", self.party, version, sha[:12])
            pending = self._pending_commits.pop(version, None)
        if pending is not None:
            self._apply_commit(pending)
        return version

    def on_commit(self, payload: Any) -> int | None:
        msg = decode(payload, "commit")
        check_commit(msg, self.key, system=self.system, base=self.base)
        return self._apply_commit(msg)

    def _apply_commit(self, msg: dict) -> int | None:
        v, frame = int(msg["version"]), int(msg["switch_frame"])
        with self._lock:
            if v in self.schedule:
                return None
            if v <= self.active:
                return None
            if v < self.floor:
                raise WireError("stale_version", f"commit of version {v}: {self.party} accepted version {self.floor} "
                                "already (a replay?)")
            if v not in self.states:
                self._pending_commits[v] = msg  # its bundle is on its way (or must be fetched)
                return None
            want = dict(msg["sha256"]).get(self.party)
            if want is not None and want != self.sha.get(v):
                raise WireError("commit_sha_mismatch", f"commit for version {v} names another bundle for {self.party}")
            if msg.get("rollout") is not None and msg["rollout"] != self.rollout_ids.get(v):
                raise WireError("commit_rollout_mismatch", f"commit for version {v} names another rollout")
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
        """Whether ``version``'s weights are here (no lock: one dict lookup is atomic; the
        server asks once per received view)."""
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


def base_digest(system) -> str:
    """The identity of a base checkpoint: :func:`~edge_emulator.transport.state_digest` of the
    system's trained parts (compressors, normalizer, decoder; never the backbone), the same on
    every party that loaded the same checkpoint."""
    return state_digest({n: t for n, t in system.state_dict().items() if not n.startswith("extractor.")})


def sha256_hex(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()

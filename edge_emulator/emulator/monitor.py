"""The observer of a running emulator: what ``up`` shows live and puts in its report.

Subscribes to the server's predictions and SNR estimates, the adaptation service's status,
every process's status and the liveliness tokens. Live accuracy is computed from the label
the replayed stream attached to each frame; it is a metric only (the adaptation service never
sees a label).

A ``listener`` (the dashboard's state) gets every message this observer accepted, decoded once
here: ``listener(kind, message, party)`` with kind ``prediction`` (new frames only), ``snr``,
``adapter_status``, ``status`` (party: the key's ``(role, id)``) and ``alive`` (a liveliness
change, ``{"role", "id", "up"}``). What it raises is counted like a refused message.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Any, Callable

import numpy as np

from ..transport import KeySpace, RejectCounter, WireError, decode, safe_callback
from .net import AliveTracker


def _pct(values, q: float) -> float | None:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if len(values) else None


class Monitor:
    """Bounded: the predictions of the last ``max_frames`` frames (the oldest received go first,
    counted in ``evicted``) and the status of at most ``max_statuses`` parties."""

    def __init__(self, session, ks: KeySpace, num_devices: int, window: int = 100, max_frames: int = 250_000,
                 max_statuses: int = 256, listener: Callable[[str, dict, tuple | None], None] | None = None,
                 rejects: RejectCounter | None = None) -> None:
        self.listener = listener  # set before the subscribers: history arrives at once
        self.ks, self.K, self.window = ks, int(num_devices), int(window)
        self.max_frames, self.max_statuses = int(max_frames), int(max_statuses)
        self.evicted = 0
        self.rejects = rejects if rejects is not None else RejectCounter()
        self._lock = threading.Lock()
        # frame -> (version, pred, label, complete, latency_ms, transport_ms, mismatched, t_recv, missing)
        self.preds: dict[int, tuple] = {}
        self.duplicates = 0
        self.recent: deque[int] = deque(maxlen=max(window, 400))
        self.statuses: dict[tuple[str, str], dict] = {}
        self.snr: list[float] | None = None
        self.adapter: dict | None = None
        self.t_first: float | None = None
        self.t_last: float | None = None
        self._subs = [
            session.declare_subscriber(ks.predictions(), safe_callback(self._on_pred, self.rejects, name="predictions")),
            session.declare_subscriber(ks.snr(), safe_callback(self._on_snr, self.rejects, name="snr")),
            session.declare_subscriber(ks.adapter_status(), safe_callback(self._on_adapter, self.rejects, name="adapter")),
            session.declare_subscriber(ks.status_all(), safe_callback(self._on_status, self.rejects, name="status")),
        ]
        self.alive = AliveTracker(session, ks, self.rejects, on_change=self._on_alive)

    def _tell(self, kind: str, msg: dict, party: tuple[str, str] | None = None) -> None:
        if self.listener is not None:
            self.listener(kind, msg, party)

    # -- callbacks ---------------------------------------------------------------------------
    def _on_pred(self, sample) -> None:
        m = decode(sample.payload, "prediction")
        now = time.time()
        rec = (m["version"], m["pred"], m.get("label"), m["complete"], m["latency_ms"], m.get("transport_ms"),
               bool(m.get("mismatched")), now, tuple(m.get("missing") or ()))
        with self._lock:
            if m["frame"] in self.preds:
                self.duplicates += 1
                return
            self.preds[m["frame"]] = rec
            self.recent.append(m["frame"])
            while len(self.preds) > self.max_frames:  # dicts keep insertion order: the oldest goes
                del self.preds[next(iter(self.preds))]
                self.evicted += 1
            self.t_first = now if self.t_first is None else self.t_first
            self.t_last = now
        self._tell("prediction", m)

    def _on_snr(self, sample) -> None:
        m = decode(sample.payload, "snr")
        with self._lock:
            self.snr = [None if not math.isfinite(v) else v for v in m["snr_db"]]
        self._tell("snr", m)

    def _on_adapter(self, sample) -> None:
        m = decode(sample.payload, "adapter_status")
        with self._lock:
            self.adapter = m
        self._tell("adapter_status", m)

    def _on_status(self, sample) -> None:
        m = decode(sample.payload, "status")
        who = self.ks.status_party(sample.key_expr)  # the sender is the key's, not the payload's
        if (m["role"], m["id"]) != who:
            raise WireError("status_mismatch", f"status of {m['role']}/{m['id']} on {who[0]}/{who[1]}'s key")
        with self._lock:
            self.statuses.pop(who, None)
            self.statuses[who] = m
            while len(self.statuses) > self.max_statuses:
                del self.statuses[next(iter(self.statuses))]
        self._tell("status", m, who)

    def _on_alive(self, role: str, pid: str, up: bool) -> None:
        self._tell("alive", {"role": role, "id": pid, "up": up}, (role, pid))

    # -- views -------------------------------------------------------------------------------
    def status_of(self, role: str, pid: str) -> dict | None:
        with self._lock:
            return self.statuses.get((role, pid))

    def predicted(self) -> set[int]:
        with self._lock:
            return set(self.preds)

    def records(self) -> list[tuple]:
        """Every prediction kept, by frame: (frame, version, pred, label, complete, missing views)."""
        with self._lock:
            return [(f, r[0], r[1], r[2], r[3], r[8]) for f, r in sorted(self.preds.items())]

    def n_predictions(self) -> int:
        with self._lock:
            return len(self.preds)

    def snapshot(self) -> dict[str, Any]:
        now = time.time()
        with self._lock:
            recent = [f for f in self.recent if f in self.preds]
            recs = [self.preds[f] for f in recent]
            last_n = sorted(recent)[-self.window:]
            lab = [self.preds[f] for f in last_n if self.preds[f][2] is not None]
            fps = sum(1 for r in recs if now - r[7] <= 5.0) / 5.0
            lat = [r[4] for r in recs[-200:]]
            version = max((r[0] for r in recs), default=0) if recs else 0
            out = {
                "frames": len(self.preds), "fps": fps,
                "latency_p50": _pct(lat, 50), "latency_p99": _pct(lat, 99),
                "accuracy": (sum(r[1] == r[2] for r in lab) / len(lab)) if lab else None,
                "incomplete_recent": sum(1 for r in recs[-self.window:] if not r[3]),
                "version": version, "snr": list(self.snr) if self.snr else None,
                "adapter": dict(self.adapter) if self.adapter else None,
            }
        out["devices_up"] = sorted(self.alive.devices())
        out["server_up"] = bool(self.alive.ids("server"))
        return out

    def summary(self) -> dict[str, Any]:
        """Counts over every prediction received (for the report)."""
        with self._lock:
            items = sorted(self.preds.items())
            dup = self.duplicates
            t_first, t_last = self.t_first, self.t_last
        versions: dict[int, dict[str, Any]] = {}
        for f, (v, pred, label, complete, lat, tr, mism, *_) in items:
            d = versions.setdefault(v, {"version": v, "frames": 0, "labeled": 0, "correct": 0, "complete": 0,
                                        "correct_complete": 0, "first_frame": f, "last_frame": f})
            d["frames"] += 1
            d["last_frame"] = f
            d["complete"] += int(complete)
            if label is not None:
                d["labeled"] += 1
                d["correct"] += int(pred == label)
                d["correct_complete"] += int(pred == label and complete)
        for d in versions.values():
            d["accuracy"] = d["correct"] / d["labeled"] if d["labeled"] else None
            d["accuracy_complete"] = d["correct_complete"] / d["complete"] if d["complete"] else None
        lat = [r[4] for _, r in items]
        tr = [r[5] for _, r in items if r[5] is not None]
        return {
            "frames_decoded": len(items),
            "frames_incomplete": sum(1 for _, r in items if not r[3]),
            "mismatched_version_frames": sum(1 for _, r in items if r[6]),
            "duplicate_predictions": dup,
            "versions": [versions[v] for v in sorted(versions)],
            "latency_ms_p50": _pct(lat, 50), "latency_ms_p99": _pct(lat, 99),
            "transport_ms_p50": _pct(tr, 50), "transport_ms_p99": _pct(tr, 99),
            "throughput_fps": (len(items) - 1) / (t_last - t_first) if t_first and t_last and t_last > t_first else None,
        }

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self.alive.undeclare()

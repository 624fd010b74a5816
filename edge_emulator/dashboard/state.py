"""What the dashboard shows, aggregated from the messages of a running system.

:class:`DashboardState` is the :class:`~edge_emulator.emulator.monitor.Monitor`'s listener: the
monitor subscribes and decodes (one decoder for ``up``'s table and this page), this class keeps
what a page needs and :meth:`DashboardState.snapshot` turns it into one JSON document:

* per device: alive (its liveliness token), state, version, frames sent (its status), the SNR set
  on its link (its status) and the server's estimate (``server/snr``), restarts seen;
* the server: frames decoded, frames/s, incomplete frames, per-stage latency (from the
  predictions: transport = send to receive of the slowest view, end to end = capture to
  decision, the rest = device encoding + server alignment and decoding), its counters;
* the adaptation service: state, collecting N of M, its rounds (:mod:`.rounds`);
* accuracy over time (the last ``window`` labeled frames, one point a second; the labels the
  replayed stream attaches are for display only) and the version switches seen in the stream;
* rejected messages by reason and by process (each process's status, and this observer's).

Bounded: ``history_s`` seconds of series, ``max_latencies`` recent predictions, the parties the
monitor keeps. Thread-safe: zenoh's threads feed it while the web server reads snapshots.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Any, Callable

import numpy as np

from ..transport import RejectCounter, WireError
from .rounds import AdapterState, RoundTracker, describe


def _finite(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


def _pcts(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None}
    a = np.asarray(values, dtype=np.float64)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}


class DashboardState:
    """Feed it with :meth:`feed` (the monitor's listener); read it with :meth:`snapshot`."""

    def __init__(self, system: str = "default", *, window: int = 100, history_s: int = 1800,
                 max_latencies: int = 500, max_parties: int = 256, own_rejects: RejectCounter | None = None,
                 clock: Callable[[], float] = time.time) -> None:
        self.system, self.window, self.history_s = system, int(window), int(history_s)
        #: what this observer refused (hand it to the Monitor, which counts there)
        self.own_rejects = own_rejects if own_rejects is not None else RejectCounter()
        self.max_parties = int(max_parties)
        self.clock = clock
        self._lock = threading.Lock()
        self.frames = 0
        self.incomplete = 0
        self.last_frame: int | None = None
        self._arrivals: deque[float] = deque(maxlen=4096)  # receive times (frames/s)
        self._lat: deque[tuple[float, float | None]] = deque(maxlen=max_latencies)  # (end to end, transport)
        self._labeled: deque[bool] = deque(maxlen=self.window)  # correct? of the last labeled frames
        self._series: dict[int, list] = {}  # second -> [accuracy, frames, version]
        self._versions: dict[int, list[int]] = {}  # version -> [frames, labeled, correct]
        self.switches: list[dict[str, Any]] = []
        self._max_version: int | None = None
        self.snr_est: list[float | None] = []
        self._snr_series: dict[int, list[float | None]] = {}
        self.statuses: dict[tuple[str, str], dict] = {}
        self._seen_at: dict[tuple[str, str], float] = {}
        self.alive: dict[tuple[str, str], bool] = {}
        self.restarts: dict[tuple[str, str], int] = {}
        self.adapter = RoundTracker()
        self._adapter_msg: dict | None = None

    # -- input -------------------------------------------------------------------------------
    def feed(self, kind: str, msg: dict, party: tuple[str, str] | None = None) -> None:
        """One decoded message (see the monitor's ``listener``)."""
        handler = {"prediction": self._prediction, "snr": self._snr, "adapter_status": self._adapter_status,
                   "status": self._status, "alive": self._alive}.get(kind)
        if handler is None:
            raise WireError("wrong_kind", f"the dashboard does not read {kind!r:.40}")
        now = self.clock()
        with self._lock:
            handler(msg, party, now)

    def _prediction(self, m: dict, party, now: float) -> None:
        self.frames += 1
        self.incomplete += int(not m["complete"])
        self.last_frame = m["frame"] if self.last_frame is None else max(self.last_frame, m["frame"])
        self._arrivals.append(now)
        lat, tr = _finite(m["latency_ms"]), _finite(m.get("transport_ms"))
        if lat is not None:
            self._lat.append((lat, tr))
        v = int(m["version"])
        per = self._versions.setdefault(v, [0, 0, 0])
        per[0] += 1
        if m.get("label") is not None:
            ok = m["pred"] == m["label"]
            self._labeled.append(ok)
            per[1] += 1
            per[2] += int(ok)
        if self._max_version is not None and v > self._max_version:
            self.switches.append({"version": v, "frame": m["frame"], "t": now})
        self._max_version = v if self._max_version is None else max(self._max_version, v)
        acc = sum(self._labeled) / len(self._labeled) if self._labeled else None
        point = self._series.setdefault(int(now), [None, 0, v])
        point[0], point[1], point[2] = acc, point[1] + 1, max(point[2], v)
        self._trim(self._series, now)

    def _snr(self, m: dict, party, now: float) -> None:
        self.snr_est = [_finite(x) for x in m["snr_db"]]
        self._snr_series[int(now)] = list(self.snr_est)
        self._trim(self._snr_series, now)

    def _adapter_status(self, m: dict, party, now: float) -> None:
        self.adapter.observe(m["state"], m["version"], now)
        self._adapter_msg = m

    def _status(self, m: dict, party, now: float) -> None:
        who = party or (m["role"], m["id"])
        self.statuses.pop(who, None)
        self.statuses[who] = m
        self._seen_at[who] = now
        while len(self.statuses) > self.max_parties:  # the longest silent goes
            oldest = next(iter(self.statuses))
            del self.statuses[oldest], self._seen_at[oldest]
        if who[0] == "adapter":
            self.adapter.observe_info(m.get("info") or {})

    def _alive(self, m: dict, party, now: float) -> None:
        who = (m["role"], m["id"])
        if m["up"] and self.alive.get(who) is False:
            self.restarts[who] = self.restarts.get(who, 0) + 1
        self.alive.pop(who, None)
        self.alive[who] = bool(m["up"])
        while len(self.alive) > self.max_parties:
            del self.alive[next(iter(self.alive))]

    def _trim(self, series: dict[int, Any], now: float) -> None:
        while series and next(iter(series)) < now - self.history_s:
            del series[next(iter(series))]

    # -- output ------------------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        """The whole page's data, JSON-ready (no NaN: missing values are null)."""
        now = self.clock()
        with self._lock:
            return {"t": now, "system": self.system, "devices": self._devices(now), "server": self._server(now),
                    "adapter": self._adapter(), "accuracy": self._accuracy(), "snr": self._snr_view(),
                    "rejected": self._rejected()}

    def _device_ids(self) -> list[int]:
        ids = {int(i) for r, i in [*self.statuses, *self.alive] if r == "device" and i.isdigit()}
        return sorted(ids | set(range(len(self.snr_est))))

    def _devices(self, now: float) -> list[dict[str, Any]]:
        out = []
        for k in self._device_ids():
            who = ("device", str(k))
            st = self.statuses.get(who) or {}
            counters, info = st.get("counters") or {}, st.get("info") or {}
            out.append({"id": k, "alive": bool(self.alive.get(who)), "state": st.get("state"),
                        "version": st.get("version"), "frames_sent": counters.get("frames_sent"),
                        "snr_set": _finite(info.get("snr_db")),
                        "snr_est": self.snr_est[k] if k < len(self.snr_est) else None,
                        "restarts": self.restarts.get(who, 0),
                        "status_age_s": now - self._seen_at[who] if who in self._seen_at else None})
        return out

    def _server(self, now: float) -> dict[str, Any]:
        st = self.statuses.get(("server", "0")) or {}
        lat = list(self._lat)
        e2e = [a for a, _ in lat]
        tr = [b for _, b in lat if b is not None]
        rest = [a - b for a, b in lat if b is not None]
        return {"alive": any(up for (r, _), up in self.alive.items() if r == "server"),
                "frames": self.frames, "last_frame": self.last_frame,
                "fps": sum(1 for t in self._arrivals if now - t <= 5.0) / 5.0,
                "incomplete": self.incomplete, "version": st.get("version", self._max_version),
                "latency_ms": {"end_to_end": _pcts(e2e), "transport": _pcts(tr), "device_and_server": _pcts(rest)},
                "counters": dict(st.get("counters") or {})}

    def _adapter(self) -> dict[str, Any]:
        a = self.adapter
        m = self._adapter_msg or {}
        st = self.statuses.get(("adapter", "0")) or {}
        counters, info = st.get("counters") or {}, st.get("info") or {}
        published = info.get("published")
        progress = _finite(m.get("progress"))
        return {"alive": any(up for (r, _), up in self.alive.items() if r == "adapter"),
                "state": a.state.value if a.state else None, "version": a.version,
                "label": describe(a.state, samples=counters.get("samples"), adapt_after=counters.get("adapt_after"),
                                  progress=progress, version=a.version, published=published),
                "samples": counters.get("samples"), "adapt_after": counters.get("adapt_after"),
                "progress": progress, "error": info.get("error") if a.state is AdapterState.FAILED else None,
                "rounds": a.to_json()}

    def _accuracy(self) -> dict[str, Any]:
        ts = list(self._series)
        by_version = [{"version": v, "frames": f, "labeled": n, "accuracy": c / n if n else None}
                      for v, (f, n, c) in sorted(self._versions.items())]
        return {"window": self.window,
                "current": sum(self._labeled) / len(self._labeled) if self._labeled else None,
                "series": {"t": ts, "accuracy": [self._series[t][0] for t in ts],
                           "frames": [self._series[t][1] for t in ts], "version": [self._series[t][2] for t in ts]},
                "switches": list(self.switches), "by_version": by_version}

    def _snr_view(self) -> dict[str, Any]:
        ts = list(self._snr_series)
        k = max((len(v) for v in self._snr_series.values()), default=0)
        return {"t": ts, "estimated": [[(self._snr_series[t] + [None] * k)[i] for t in ts] for i in range(k)]}

    def _rejected(self) -> dict[str, Any]:
        by_process: dict[str, dict[str, int]] = {}
        for (role, pid), st in self.statuses.items():
            if st.get("rejected"):
                by_process[f"{role}/{pid}"] = dict(st["rejected"])
        if self.own_rejects.total:
            by_process["dashboard"] = self.own_rejects.snapshot()
        by_reason: dict[str, int] = {}
        for counts in by_process.values():
            for reason, n in counts.items():
                by_reason[reason] = by_reason.get(reason, 0) + int(n)
        return {"total": sum(by_reason.values()), "by_reason": dict(sorted(by_reason.items())),
                "by_process": dict(sorted(by_process.items()))}

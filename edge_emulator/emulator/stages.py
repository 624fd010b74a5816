"""Where the time of a frame goes: recent per-stage durations of one party, and their merge.

A device times ``capture`` (the scene's view read and cut), ``backbone`` (E_SRE) and
``compressor`` (E_CCE^k and its link); the server times ``transport`` (device publish -> server
receive, the largest over the frame's views) and ``server`` (last view received -> prediction
decoded). Each party keeps the last ``window`` durations per stage and reports p50 / p99 in its
stats; :func:`merge` combines the parties of a run (p50: the median over parties, p99: the worst
party), which ``up``'s report prints.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Iterable

import numpy as np

DEVICE_STAGES = ("capture", "backbone", "compressor")
SERVER_STAGES = ("transport", "server")
STAGES = DEVICE_STAGES + SERVER_STAGES


class StageTimes:
    """The last ``window`` durations (seconds in, milliseconds out) of each stage; thread-safe."""

    def __init__(self, stages: Iterable[str], window: int = 2000) -> None:
        self._d = {s: deque(maxlen=int(window)) for s in stages}
        self._lock = threading.Lock()

    def add(self, stage: str, seconds: float) -> None:
        with self._lock:
            self._d[stage].append(seconds * 1000.0)

    def summary(self) -> dict[str, dict[str, float]]:
        """``{stage: {"n", "p50", "p90", "p99"}}`` (ms) of the stages that have durations."""
        with self._lock:
            snap = {s: np.fromiter(d, dtype=np.float64) for s, d in self._d.items() if d}
        return {s: {"n": int(a.size), **{f"p{q}": round(float(np.percentile(a, q)), 3) for q in (50, 90, 99)}}
                for s, a in snap.items()}


def merge(summaries: Iterable[dict | None]) -> dict[str, dict[str, float]]:
    """Per stage over parties: ``p50`` the median of their p50s, ``p99`` the worst p99, ``parties``."""
    per: dict[str, list[dict]] = {}
    for s in summaries:
        for stage, v in (s or {}).items():
            per.setdefault(stage, []).append(v)
    return {stage: {"p50": round(float(np.median([v["p50"] for v in vs])), 3),
                    "p99": round(max(v["p99"] for v in vs), 3), "parties": len(vs)}
            for stage, vs in sorted(per.items(), key=lambda kv: STAGES.index(kv[0]) if kv[0] in STAGES else 99)}

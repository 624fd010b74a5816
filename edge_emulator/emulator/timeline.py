"""The scenario's timeline while ``up`` runs: events fired at their times, the run sampled.

:class:`Timeline` fires each event of a scenario once its time (seconds from the start of
streaming, on an injectable clock) has come, in order, through an :class:`Actions` object, and
keeps what happened (:class:`Fired`). The devices follow the link plan by themselves (SNR and
domain per frame, device/plan.py), so ``snr`` and ``domain`` events are only recorded here; the
``device_down`` / ``device_up`` events act: ``up``'s actions SIGKILL device k's process group
(what a power loss looks like to the rest of the system: its liveliness token goes, its frames
stop mid-stream, nothing is said) and start it again with the same arguments (it reloads, fetches
the current rollout and the link plan, and rejoins on the shared frame clock).

:class:`Sampler` takes one :class:`Sample` per ``period_s``: the SNR set on each link (the plan),
the server's estimate, the version live, the adaptation service's state, the devices up.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import Any, Callable, Protocol

from .scenario import AnyEvent, DeviceDown, DeviceUp, event_kind, event_text


class Actions(Protocol):
    def device_down(self, k: int) -> dict[str, Any]: ...

    def device_up(self, k: int) -> dict[str, Any]: ...


class TimelineState(Enum):
    READY = "ready"  # not started
    RUNNING = "running"  # events pending
    DONE = "done"  # every event fired


@dataclass
class Fired:
    at: float  # scheduled (scenario seconds)
    t: float  # when it fired (scenario seconds)
    kind: str
    text: str
    detail: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class Timeline:
    def __init__(self, events: list[AnyEvent], actions: Actions, clock: Callable[[], float] = time.time) -> None:
        self.pending = sorted(events, key=lambda e: e.at)
        self.actions, self.clock = actions, clock
        self.fired: list[Fired] = []
        self.origin: float | None = None

    @property
    def state(self) -> TimelineState:
        if self.origin is None:
            return TimelineState.READY
        return TimelineState.RUNNING if self.pending else TimelineState.DONE

    def start(self, origin: float | None = None) -> float:
        """t = 0 is now (or ``origin``, a clock reading); returns the origin."""
        self.origin = self.clock() if origin is None else float(origin)
        return self.origin

    def now(self) -> float:
        if self.origin is None:
            raise RuntimeError("the timeline has not started")
        return self.clock() - self.origin

    def poll(self) -> list[Fired]:
        """Fire every event that is due (in time order); what fired now."""
        out = []
        t = self.now()
        while self.pending and self.pending[0].at <= t:
            e = self.pending.pop(0)
            detail: dict[str, Any] = {}
            if isinstance(e, DeviceDown):
                detail = self.actions.device_down(e.device - 1) or {}
            elif isinstance(e, DeviceUp):
                detail = self.actions.device_up(e.device - 1) or {}
            f = Fired(at=float(e.at), t=round(self.now(), 3), kind=event_kind(e), text=event_text(e), detail=detail)
            self.fired.append(f)
            out.append(f)
        return out

    def next_at(self) -> float | None:
        return self.pending[0].at if self.pending else None


@dataclass
class Sample:
    t: float  # scenario seconds
    snr_set: list[float]
    snr_est: list[float | None] | None
    version: int
    adapter_state: str | None
    adapter_version: int | None
    adapter_detail: str | None
    devices_up: list[int]
    domain: str


class Sampler:
    """One sample of the running system per ``period_s`` (``snapshot``: the monitor's)."""

    def __init__(self, plan, snapshot: Callable[[], dict], period_s: float = 1.0) -> None:
        self.plan, self.snapshot, self.period_s = plan, snapshot, float(period_s)
        self.samples: list[Sample] = []
        self._next = 0.0

    def maybe(self, t: float) -> Sample | None:
        if t < self._next:
            return None
        self._next = t + self.period_s
        snap = self.snapshot()
        a = snap.get("adapter") or {}
        s = Sample(t=round(t, 3), snr_set=self.plan.snr_at(t), snr_est=snap.get("snr"), version=int(snap["version"]),
                   adapter_state=a.get("state"), adapter_version=a.get("version"), adapter_detail=a.get("detail"),
                   devices_up=list(snap.get("devices_up") or []), domain=self.plan.domain_at(t))
        self.samples.append(s)
        return s

    def to_list(self) -> list[dict[str, Any]]:
        return [asdict(s) for s in self.samples]

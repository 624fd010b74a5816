"""A device's side of a scenario (``edge-emu up --scenario``): the link plan it follows.

``up`` publishes one signed ``link_plan`` (:class:`~edge_emulator.emulator.scenario.LinkPlan`:
an SNR schedule linear in dB and a domain timeline, on a clock whose t = 0 is the unix time
``origin``) and answers queries for it, so a device that (re)starts later gets it too. The device
evaluates the plan per frame at the frame's capture time on the shared frame clock,
``t = t0 + n / fps - origin``: every device, and every incarnation of one, sees the same SNR and
the same domain at the same frame, whenever the message reached it. Before a plan arrives (or
without one) a device keeps its ``--link-snr`` and ``--domain``.

Only plans signed with the deployment's key for this system id are taken (others are refused,
counted by reason): the link is the emulated physics, not something a peer on the network may set.
"""

from __future__ import annotations

import threading
from typing import Any

from ..transport import decode


class PlanFollower:
    def __init__(self, key: bytes, system: str, domains: list[str] | None = None) -> None:
        self.key, self.system = key, system
        self.domains = None if domains is None else set(domains)  # the domains this process holds
        self._lock = threading.Lock()
        self._plan = None  # (LinkPlan, origin, SnrSchedule or None)
        self.received = 0

    def on_message(self, payload: Any) -> None:
        """A ``link_plan`` payload: checked (WireError on a bad one), then followed from the next frame."""
        from ..emulator.scenario import LinkPlan, check_plan
        from ..transport import WireError

        msg = decode(payload, "link_plan")
        check_plan(msg, self.key, self.system)
        plan, origin = LinkPlan.from_message(msg)
        if self.domains is not None and not set(plan.domain_names) <= self.domains:
            raise WireError("unknown_domain", f"the plan names domains this device does not hold: "
                            f"{sorted(set(plan.domain_names) - self.domains)}"[:200])
        sched = plan.snr_schedule()
        with self._lock:
            self._plan = (plan, origin, sched)
            self.received += 1

    @property
    def active(self) -> bool:
        return self._plan is not None

    def at(self, t_frame: float) -> tuple[list[float], str] | None:
        """(every link's SNR in dB, the stream's domain) at a frame captured at unix time
        ``t_frame``; None without a plan."""
        with self._lock:
            p = self._plan
        if p is None:
            return None
        plan, origin, sched = p
        t = t_frame - origin
        snr = list(plan.base_db) if sched is None else [float(v) for v in sched.at(t)]
        return snr, plan.domain_at(t)

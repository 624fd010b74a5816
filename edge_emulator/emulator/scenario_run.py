"""A scenario inside a running ``up``: what it wires together.

* the link plan (:class:`~.scenario.LinkPlan`), signed with the deployment's key, published on
  ``emulator/plan`` when streaming starts and answered to queries there (a device that restarts
  gets it too);
* the :class:`~.timeline.Timeline` with :class:`DeviceFaults` as its actions (SIGKILL of device
  k's process group, then a fresh process with the same arguments);
* the :class:`~.timeline.Sampler` (one sample a second);
* the report's ``scenario`` section (:mod:`.scenario_report`).
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path
from typing import Any, Callable

from ..transport import encode
from .scenario import Scenario, plan_signature
from .timeline import Sampler, Timeline

log = logging.getLogger(__name__)


class DeviceFaults:
    """The timeline's actions on device processes: ``device_down`` SIGKILLs the process hosting
    device k (a scenario's failing device runs alone: ``up._device_groups``), ``device_up`` starts
    it again; its stats file of the dead incarnation is kept as ``device-<k>.inc<n>.json``."""

    def __init__(self, children: list, spawn: Callable[[str, list[str]], Any], dev_args: dict[str, list[str]],
                 stats_dir: Path, status_of: Callable[[str, str], dict | None]) -> None:
        self.children, self.spawn, self.dev_args = children, spawn, dev_args
        self.stats_dir, self.status_of = Path(stats_dir), status_of
        self.down: dict[str, Any] = {}  # process name -> the killed Child
        self.incarnations: dict[int, int] = {}

    def _name(self, k: int) -> str:
        name = f"device-{k}"
        if name not in self.dev_args:
            raise RuntimeError(f"device {k} does not run in a process of its own")
        return name

    def _child(self, name: str):
        return next(c for c in reversed(self.children) if c.name == name)

    def device_down(self, k: int) -> dict[str, Any]:
        name = self._name(k)
        c = self._child(name)
        st = self.status_of("device", str(k)) or {}
        pid = c.pid
        c.kill()
        self.down[name] = c
        return {"process": name, "pid": pid, "signal": "SIGKILL", "last_frame_reported": st.get("frame")}

    def device_up(self, k: int) -> dict[str, Any]:
        name = self._name(k)
        old = self.down.pop(name, None)
        if old is not None and old in self.children:
            self.children.remove(old)
        n = self.incarnations[k] = self.incarnations.get(k, 0) + 1
        f = self.stats_dir / f"device-{k}.json"
        if f.is_file():
            shutil.move(str(f), str(self.stats_dir / f"device-{k}.inc{n}.json"))
        c = self.spawn(name, self.dev_args[name])
        return {"process": name, "pid": c.pid, "incarnation": n + 1}

    def expected_down(self, child) -> bool:
        return any(child is c for c in self.down.values())


class ScenarioRun:
    def __init__(self, scn: Scenario, link_snr: list[float], session, ks, key: bytes, system: str, monitor,
                 children: list, spawn, dev_args: dict, stats_dir: Path, clock: Callable[[], float] = time.time) -> None:
        self.scn, self.session, self.ks, self.monitor = scn, session, ks, monitor
        self.plan = scn.link_plan(list(link_snr))
        self.key, self.system = key, system
        self.faults = DeviceFaults(children, spawn, dev_args, stats_dir, monitor.status_of)
        self.timeline = Timeline(scn.events, self.faults, clock)
        self.sampler = Sampler(self.plan, monitor.snapshot, period_s=1.0)
        self.payload: bytes | None = None
        self.queryable = None

    def start(self, origin: float) -> None:
        self.timeline.start(origin)
        msg = self.plan.to_message(origin)
        msg["sig"] = plan_signature(self.key, msg, self.system)
        self.payload = encode("link_plan", **msg)
        key = self.ks.link_plan()

        def on_query(query) -> None:
            try:
                query.reply(key, self.payload)
            except Exception as exc:  # noqa: BLE001 - a callback's exception would be swallowed
                log.warning("link plan query: %s", exc)

        self.queryable = self.session.declare_queryable(key, on_query)
        self.session.put(key, self.payload)

    def step(self):
        fired = self.timeline.poll()
        self.sampler.maybe(self.timeline.now())
        return fired

    def expected_down(self, child) -> bool:
        return self.faults.expected_down(child)

    def close(self) -> None:
        if self.queryable is not None:
            try:
                self.queryable.undeclare()
            except Exception:  # noqa: BLE001
                pass
            self.queryable = None

    def report(self, r: dict, adapter_stats: dict, t0: float, fps: float, t_end: float) -> dict[str, Any]:
        from . import scenario_report as sr
        from .scenario import event_kind, event_text

        t_of = sr.frame_time(t0, fps, self.timeline.origin)
        end = min(float(self.scn.run.duration), t_end - self.timeline.origin)
        recs = self.monitor.records()
        W = float(self.scn.run.window)
        wins = sr.windows(recs, t_of, W, end, self.plan.domain_at)
        rollouts = {int(v): x for v, x in (adapter_stats.get("rollouts") or {}).items()}
        rnds = sr.rounds(r.get("versions") or [], rollouts, t_of, adapter_stats.get("rounds"), self.timeline.origin)
        sr.round_accuracy(rnds, recs, t_of, W, end)
        fired = [f.to_dict() for f in self.timeline.fired]
        samples = self.sampler.to_list()
        return {
            "name": self.scn.name, "file": str(self.scn.path), "description": self.scn.spec.description,
            "origin_unix": self.timeline.origin, "window_s": W,
            "scheduled": [{"at": e.at, "kind": event_kind(e), "text": event_text(e)} for e in self.scn.events],
            "events": fired, "not_fired": [event_text(e) for e in self.timeline.pending],
            "link_plan": {"schedule": self.plan.schedule, "base_db": list(self.plan.base_db),
                          "domains": [{"t": t, "domain": d} for t, d in zip(self.plan.domain_times, self.plan.domain_names)]},
            "snr_set_db": sr.set_curves(self.plan, end),
            "windows": wins, "rounds": rnds,
            "event_effects": sr.event_effects(fired, rnds, recs, t_of, W, end),
            "device_outages": sr.outages(fired, recs, t_of),
            "adapter_changes": sr.adapter_changes(samples),
            "samples": samples,
        }

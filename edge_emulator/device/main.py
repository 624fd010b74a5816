"""`edge-emu device`: device k as its own process on the Zenoh network.

Publishes ``device/<k>/features`` (every frame) and ``device/<k>/offer`` (every
``offer_every``-th frame while the adaptation service is collecting); subscribes to its
rollout bundles ``rollout/*/device/<k>``, the commits ``rollout/commit`` and the adaptation
service's ``adapter/status``; declares ``alive/device/<k>``. It fetches the latest rollout when it
starts and then polls for it every ``poll_s`` seconds (and at once when the adapter announces a
committed version it does not run), so a device restarted while the adapter was down reaches
the current version once the adapter is back. It starts streaming when every
device and the server are up (or after ``wait_peers`` seconds), at the shared clock's next frame.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..transport import KeySpace, WireError, ZenohConfig, decode, device_index, load_key, safe_callback
from ..emulator.common import FrameClock, FrameRanges, ProcessRuntime, limit_threads
from ..emulator.net import AliveTracker, RolloutPoller, block_publisher, fetch

log = logging.getLogger(__name__)


@dataclass
class DeviceOptions:
    checkpoint: Path
    index: int
    connect: list[str]
    system: str = "default"
    key: str | None = None
    key_file: Path | None = None  # the signing key's file (0600), or the systemd credential edge-emu-key
    data: str | None = None
    domain: str | None = None
    max_per_class: int | None = None
    builtin_per_class: int = 60
    fps: float = 5.0
    t0: float = 0.0
    snr: float | None = None
    offer_every: int = 1
    seed: int = 0
    parent_pid: int | None = None
    stats: Path | None = None
    wait_peers: float = 60.0
    max_lag: float = 2.0
    duration: float | None = None
    insecure_dev_key: bool = False
    state_file: Path | None = None  # the highest version accepted, persisted (replays refused after a restart)
    poll_s: float = 2.0  # ask the adapter's queryable for the latest commit this often


def default_target(folder, source: str | None) -> str:
    for d in ("clutter", "webcam", "art_painting", "sketch", "cartoon", "webcam", "dslr"):
        if d in folder.domains and d != source:
            return d
    return next(d for d in folder.domains if d != source)


def run_device(o: DeviceOptions) -> dict[str, Any]:
    from ..checkpoint import load_checkpoint
    from ..pipeline import open_dataset
    from .core import DeviceCore
    from ..emulator.stream import TargetStream

    ks = KeySpace(o.system)
    rt = ProcessRuntime("device", str(o.index), ks, parent_pid=o.parent_pid, stats_path=o.stats)
    rt.install_signals()
    key = load_key(o.key, key_file=o.key_file, allow_insecure_default=o.insecure_dev_key)
    limit_threads()
    system, meta = load_checkpoint(o.checkpoint, with_extractor=True)
    folder = open_dataset(o.data if o.data is not None else meta.get("data"), per_class=o.builtin_per_class)
    if list(folder.classes) != list(system.cfg.classes):
        raise ValueError(f"the stream's classes {folder.classes} differ from the checkpoint's {system.cfg.classes}")
    domain = o.domain or default_target(folder, meta.get("source"))
    stream = TargetStream(folder, domain, max_per_class=o.max_per_class, seed=o.seed,
                          num_views=system.cfg.num_devices, image_size=system.cfg.image_size,
                          view_size=system.cfg.view_size)
    core = DeviceCore(system, o.index, key=key, rejects=rt.rejects, snr_db=o.snr, offer_every=o.offer_every,
                      seed=o.seed, system_id=o.system, state_path=o.state_file)
    clock = FrameClock(o.fps, o.t0)
    sent = FrameRanges()
    counters = {"frames_sent": 0, "offers_sent": 0, "skipped": 0, "unreadable": 0}
    adapter_state = {"state": None}
    state = {"state": "starting"}

    def status() -> dict[str, Any]:
        s = core.status()
        s["counters"].update(counters)
        s.update(state=state["state"], fps=o.fps, t0=o.t0)  # the clock the server and adapter may adopt
        s["info"].update(domain=domain)
        return s

    def stats() -> dict[str, Any]:
        return {"device": o.index, "domain": domain, "fps": o.fps, "snr_db": core.snr_db, **counters,
                "sent_ranges": sent.to_list(), "version": core.vm.active, "versions": core.vm.history,
                "state": state["state"]}

    rt.status_fn, rt.stats_fn = status, stats
    session = rt.open(ZenohConfig(connect=o.connect))
    try:
        pub_f = block_publisher(session, ks.features(o.index))
        pub_o = block_publisher(session, ks.offer(o.index))

        def on_bundle(sample) -> None:
            if device_index(str(sample.key_expr)) != o.index:
                raise WireError("wrong_party", "bundle for another device")
            if core.vm.on_bundle(sample.payload) is not None:
                rt.request_status()  # the acknowledgement the adapter waits for

        def on_commit(sample) -> None:
            core.vm.on_commit(sample.payload)

        def on_adapter(sample) -> None:
            msg = decode(sample.payload, "adapter_status")
            adapter_state["state"] = msg["state"]
            if msg["state"] == "committed" and msg["version"] > core.vm.active and poller is not None:
                poller.poke()  # the adapter is (back) on a version this device does not run: ask now

        poller = None
        subs = [session.declare_subscriber(ks.rollout_device_all(o.index), safe_callback(on_bundle, rt.rejects, name="bundle")),
                session.declare_subscriber(ks.rollout_commit(), safe_callback(on_commit, rt.rejects, name="commit")),
                session.declare_subscriber(ks.adapter_status(), safe_callback(on_adapter, rt.rejects, name="adapter_status"))]
        alive = AliveTracker(session, ks, rt.rejects)

        def catch_up() -> None:  # the latest rollout, if this device (re)starts after one
            fetch(session, ks.rollout_device_all(o.index), lambda p, k: safe_callback(
                lambda: core.vm.on_bundle(p), rt.rejects, name="fetch bundle")())
            fetch(session, ks.rollout_commit(), lambda p, k: safe_callback(
                lambda: core.vm.on_commit(p), rt.rejects, name="fetch commit")())

        catch_up()
        # and for ever after: a commit this device missed (the adapter was down when it restarted)
        poller = RolloutPoller(session, core.vm, ks.rollout_device_all(o.index), ks.rollout_commit(), rt.rejects,
                               period_s=o.poll_s, on_staged=rt.request_status).start()
        rt.declare_alive()
        state["state"] = "waiting"
        rt.publish_status(force=True)
        t_wait = time.monotonic()
        K = system.cfg.num_devices
        while not rt.stop.is_set() and o.wait_peers > 0 and time.monotonic() - t_wait < o.wait_peers:
            if len(alive.devices() & set(range(K))) >= K and alive.ids("server"):
                break
            rt.tick()
            rt.stop.wait(0.05)
        state["state"] = "streaming"
        rt.publish_status(force=True)  # its clock (fps, t0) reaches the server before its first frame
        t_start = time.time()
        nxt = clock.frame_at(time.time() + 0.25) + 1
        while not rt.stop.is_set():
            if o.duration is not None and time.time() - t_start >= o.duration:
                break
            due = clock.time_of(nxt)
            now = time.time()
            if now < due:
                rt.tick()
                if rt.stop.wait(min(due - now, 0.1)):
                    break
                continue
            if now - due > o.max_lag:  # fell too far behind: skip to the present (a real camera drops)
                jump = clock.frame_at(now)
                counters["skipped"] += jump - nxt
                nxt = jump
            t_cap = time.time()
            view, label = stream.view(nxt, o.index)
            if view is None:
                counters["unreadable"] += 1
            else:
                before = core.vm.active
                feat, offer = core.process(nxt, view, label, t_cap)
                if core.vm.active != before:
                    rt.request_status()  # the switch, confirmed at once
                pub_f.put(feat)
                sent.add(nxt)
                counters["frames_sent"] += 1
                if offer is not None and adapter_state["state"] in (None, "idle", "collecting"):
                    pub_o.put(offer)
                    counters["offers_sent"] += 1
            nxt += 1
            rt.tick()
        state["state"] = "stopped"
        poller.stop()
        alive.undeclare()
        for s in subs:
            s.undeclare()
    finally:
        rt.close()
    return stats()

"""`edge-emu device`: one camera, or many replayed ones, as a process on the Zenoh network.

Every device id k the process hosts (:class:`DeviceAgent`) publishes ``device/<k>/features``
(every frame) and ``device/<k>/offer`` (every ``offer_every``-th frame while the adaptation
service asks for offers: its status's ``offers``, which with drift detection on is always; from
an adapter that does not say, while it is collecting); subscribes to its rollout bundles ``rollout/*/device/<k>`` and the
commits ``rollout/commit``; publishes its own status on ``status/device/<k>`` and declares
``alive/device/<k>``. It fetches the latest rollout when it starts and then polls for it every
``poll_s`` seconds (and at once when the adapter announces a committed version it does not run),
so a device restarted while the adapter was down reaches the current version once the adapter
is back. Streaming starts when every device and the server are up (or after ``wait_peers``
seconds), at the shared clock's next frame.

Two frame sources, one loop:

* the camera (default, one id, ``--index``): frame n's scene -> this device's view -> the
  backbone E_SRE -> compressor -> link (:class:`ViewSource`);
* ``--replay`` (any ids, ``--ids 0-63``): the same stream's backbone features from the feature
  cache (extracted once), then the same compressor and link per device (:class:`FeatureSource`).
  The keys, envelopes, statuses and tokens are those of real devices, so the server and the
  adaptation service cannot tell them apart; one process emulates many cameras.

A scenario (``up --scenario``, :mod:`.plan`): with ``--link-plan`` the process follows the signed
link plan ``up`` publishes, per frame: each hosted link's SNR, and the stream's domain among those
it holds (``--domain`` and ``--domains``, :class:`DomainSwitch`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import ConfigError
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
    snr: float | str | None = None  # the link SNR (dB): one for all hosted ids or one per id; None: the checkpoint's
    offer_every: int = 1
    seed: int = 0
    parent_pid: int | None = None
    stats: Path | None = None  # with several ids: one file per id (``{k}`` in the name, or ``-<k>`` added)
    wait_peers: float = 60.0
    max_lag: float = 2.0
    duration: float | None = None
    insecure_dev_key: bool = False
    state_file: Path | None = None  # the highest version accepted, persisted (per id like ``stats``)
    poll_s: float = 2.0  # ask the adapter's queryable for the latest commit this often
    replay: bool = False  # cached backbone features instead of the camera (see FeatureSource)
    ids: list[int] | None = None  # the device ids this process hosts (default: [index])
    domains: list[str] | None = None  # more domains to hold: a scenario switches the stream between them
    link_plan: bool = False  # follow the scenario's link plan (SNR per link, the stream's domain)


def default_target(folder, source: str | None) -> str:
    for d in ("clutter", "webcam", "art_painting", "sketch", "cartoon", "webcam", "dslr"):
        if d in folder.domains and d != source:
            return d
    return next(d for d in folder.domains if d != source)


def parse_ids(ids: str | None, index: int | None, replay: bool) -> list[int]:
    """The device ids a process hosts: ``--index k`` alone, or ``--replay --ids`` (``0-63``,
    ``0,2,5-7``); sorted, distinct. ConfigError on anything else."""

    if ids is None:
        if index is None:
            raise ConfigError("give --index k (one camera), or --replay --ids A-B (replayed devices)")
        if index < 0:
            raise ConfigError(f"--index must be >= 0, got {index}")
        return [index]
    if not replay:
        raise ConfigError("--ids needs --replay (a camera process runs one backbone for one device)")
    if index is not None:
        raise ConfigError("give --index or --ids, not both")
    out: set[int] = set()
    for part in ids.split(","):
        a, sep, b = part.strip().partition("-")
        try:
            lo, hi = int(a), int(b) if sep else int(a)
        except ValueError:
            raise ConfigError(f"--ids: {part.strip()!r} is not a device id or a range A-B") from None
        if lo < 0 or hi < lo or hi - lo > 4096:
            raise ConfigError(f"--ids: bad range {part.strip()!r} (ids >= 0, A <= B)")
        out.update(range(lo, hi + 1))
    return sorted(out)


def per_id_path(path: Path | None, k: int, many: bool) -> Path | None:
    """``path`` for device k: as given for one id; ``{k}`` filled in, or ``-<k>`` before the suffix."""
    if path is None:
        return None
    p = Path(path)
    if "{k}" in p.name:
        return p.with_name(p.name.replace("{k}", str(k)))
    return p.with_name(f"{p.stem}-{k}{p.suffix}") if many else p


class ViewSource:
    """The camera: each frame's view, through the device's backbone."""

    backbone = True

    def __init__(self, stream) -> None:
        self.stream = stream

    def envelopes(self, core, frame: int, t_capture: float) -> tuple[bytes, bytes | None] | None:
        view, label = self.stream.view(frame, core.k)
        core.stages.add("capture", time.time() - t_capture)
        return None if view is None else core.process(frame, view, label, t_capture)


class FeatureSource:
    """The replayed stream's backbone features, from the feature cache: frame n is scene
    ``order[n mod N]`` (the permutation :class:`~edge_emulator.emulator.stream.TargetStream`
    uses), device k's feature ``x[scene, k]``."""

    backbone = False

    def __init__(self, x, y, order: np.ndarray) -> None:
        self.x, self.y, self.order = x, y, order

    def envelopes(self, core, frame: int, t_capture: float) -> tuple[bytes, bytes | None]:
        i = int(self.order[frame % len(self.order)])
        return core.process_features(frame, self.x[i, core.k], int(self.y[i]), t_capture)


class DomainSwitch:
    """The frame source of each held domain; frames come from the one live (:meth:`set_domain`)."""

    def __init__(self, sources: dict, domain: str) -> None:
        self.sources, self.domain = dict(sources), domain
        self.backbone = self.sources[domain].backbone

    def set_domain(self, domain: str) -> bool:
        """Switch to ``domain`` (held: checked when the plan arrived); True when it changed."""
        changed = domain != self.domain
        self.domain = domain
        return changed

    def envelopes(self, core, frame: int, t_capture: float):
        return self.sources[self.domain].envelopes(core, frame, t_capture)


def held_domains(domain: str, more: list[str] | None) -> list[str]:
    return [domain] + [d for d in (more or []) if d != domain]


def feature_source(system, meta: dict, folder, domain: str, o: DeviceOptions) -> FeatureSource:
    """The target stream's cached backbone features (extracted once into the user's cache)."""
    from ..emulator.stream import TargetStream
    from ..pipeline import Extractor, domain_features

    stream = TargetStream(folder, domain, max_per_class=o.max_per_class, seed=o.seed,
                          num_views=system.cfg.num_devices, image_size=system.cfg.image_size,
                          view_size=system.cfg.view_size)
    ex = Extractor(system.extractor, system.cfg.backbone, system.cfg.weights, meta.get("weights_identity", ""))
    fs = domain_features(folder, [domain], ex, system.cfg, max_per_class=o.max_per_class)[domain]
    if len(fs) != len(stream):  # unreadable images were left out of the cache: replay what is there
        log.warning("%s: %d of %d scenes in the cache; replaying those", domain, len(fs), len(stream))
        order = np.random.default_rng([int(o.seed), 7411]).permutation(len(fs))
    else:
        order = stream.order
    return FeatureSource(fs.x, fs.y, order)


class DeviceAgent:
    """One device id on a (possibly shared) session: its core, publishers, rollout
    subscriptions and poller, its status on ``status/device/<k>`` and its liveliness token."""

    def __init__(self, session, ks: KeySpace, system, k: int, key: bytes, o: DeviceOptions, domain: str,
                 many: bool, backbone: bool, snr_db: float | None) -> None:
        from .core import DeviceCore

        self.k, self.ks = k, ks
        self.rt = ProcessRuntime("device", str(k), ks, stats_path=per_id_path(o.stats, k, many))
        # refusals are counted in this device's own status
        self.core = core = DeviceCore(system, k, key=key, rejects=self.rt.rejects, snr_db=snr_db,
                                      offer_every=o.offer_every, seed=o.seed, system_id=o.system,
                                      state_path=per_id_path(o.state_file, k, many), backbone=backbone)
        self.counters = {"frames_sent": 0, "offers_sent": 0, "skipped": 0, "unreadable": 0}
        self.sent = FrameRanges()
        self.state = "starting"
        self.fps, self.t0, self.domain = o.fps, o.t0, domain
        self.rt.status_fn, self.rt.stats_fn = self.status, self.stats
        self.rt.attach(session)
        self.pub_f = block_publisher(session, ks.features(self.k))
        self.pub_o = block_publisher(session, ks.offer(self.k))
        vm, rej = core.vm, self.rt.rejects
        self.subs = [session.declare_subscriber(ks.rollout_device_all(self.k), safe_callback(self._on_bundle, rej, name="bundle")),
                     session.declare_subscriber(ks.rollout_commit(), safe_callback(lambda s: vm.on_commit(s.payload), rej, name="commit"))]
        # the latest rollout, if this device (re)starts after one
        fetch(session, ks.rollout_device_all(self.k), lambda p, k: safe_callback(lambda: vm.on_bundle(p), rej, name="fetch bundle")())
        fetch(session, ks.rollout_commit(), lambda p, k: safe_callback(lambda: vm.on_commit(p), rej, name="fetch commit")())
        # and for ever after: a commit this device missed (the adapter was down when it restarted)
        self.poller = RolloutPoller(session, vm, ks.rollout_device_all(self.k), ks.rollout_commit(), rej,
                                    period_s=o.poll_s, on_staged=self.rt.request_status).start()
        self.rt.declare_alive()

    def _on_bundle(self, sample) -> None:
        if device_index(str(sample.key_expr)) != self.k:
            raise WireError("wrong_party", "bundle for another device")
        if self.core.vm.on_bundle(sample.payload) is not None:
            self.rt.request_status()  # the acknowledgement the adapter waits for

    def status(self) -> dict[str, Any]:
        s = self.core.status()
        s["counters"].update(self.counters)
        s.update(state=self.state, fps=self.fps, t0=self.t0)  # the clock the server and adapter may adopt
        s["info"].update(domain=self.domain)
        return s

    def stats(self) -> dict[str, Any]:
        return {"device": self.k, "domain": self.domain, "fps": self.fps, "snr_db": self.core.snr_db, **self.counters,
                "sent_ranges": self.sent.to_list(), "version": self.core.vm.active, "versions": self.core.vm.history,
                "state": self.state, "stage_ms": self.core.stages.summary()}

    def set_snr(self, snr_db: float) -> None:
        """This device's link SNR from the next frame on (a status tells the change at once)."""
        if abs(snr_db - self.core.snr_db) > 1e-6:
            self.core.set_snr(snr_db)
            self.rt.request_status()

    def set_state(self, state: str) -> None:
        self.state = state
        self.rt.publish_status(force=True)

    def send(self, source, frame: int, offers_wanted: bool) -> None:
        before = self.core.vm.active
        out = source.envelopes(self.core, frame, time.time())
        if out is None:
            self.counters["unreadable"] += 1
            return
        if self.core.vm.active != before:
            self.rt.request_status()  # the switch, confirmed at once
        feat, offer = out
        self.pub_f.put(feat)
        self.sent.add(frame)
        self.counters["frames_sent"] += 1
        if offer is not None and offers_wanted:
            self.pub_o.put(offer)
            self.counters["offers_sent"] += 1

    def close(self) -> None:
        self.state = "stopped"
        self.poller.stop()
        for s in self.subs:
            s.undeclare()
        self.rt.close()


def run_device(o: DeviceOptions) -> dict[str, Any]:
    from ..checkpoint import load_checkpoint
    from ..config import parse_snr
    from ..pipeline import open_dataset
    from ..emulator.stream import TargetStream

    ids = list(o.ids) if o.ids else [o.index]
    if len(ids) > 1 and not o.replay:
        raise ConfigError("several --ids need --replay (a camera process runs one backbone for one device)")
    ks = KeySpace(o.system)
    host = ProcessRuntime("device", str(ids[0]) if len(ids) == 1 else f"{ids[0]}-{ids[-1]}", ks, parent_pid=o.parent_pid)
    host.install_signals()
    key = load_key(o.key, key_file=o.key_file, allow_insecure_default=o.insecure_dev_key)
    limit_threads()
    system, meta = load_checkpoint(o.checkpoint, with_extractor=True)
    K = system.cfg.num_devices
    if any(not 0 <= k < K for k in ids) or len(set(ids)) != len(ids):
        raise ConfigError(f"device ids {ids} must be distinct and within 0..{K - 1} (the checkpoint has {K} devices)")
    folder = open_dataset(o.data if o.data is not None else meta.get("data"), per_class=o.builtin_per_class)
    if list(folder.classes) != list(system.cfg.classes):
        raise ConfigError(f"the stream's classes {folder.classes} differ from the checkpoint's {system.cfg.classes}")
    domain = o.domain or default_target(folder, meta.get("source"))
    snrs = [None] * len(ids) if o.snr is None else parse_snr(o.snr, len(ids))
    sources = {}
    for d in held_domains(domain, o.domains):
        if o.replay:
            sources[d] = feature_source(system, meta, folder, d, o)
        else:
            sources[d] = ViewSource(TargetStream(folder, d, max_per_class=o.max_per_class, seed=o.seed, num_views=K,
                                                 image_size=system.cfg.image_size, view_size=system.cfg.view_size))
    source = DomainSwitch(sources, domain)
    session = host.open(ZenohConfig(connect=o.connect), status=False)
    agents: list[DeviceAgent] = []
    try:
        for k, snr in zip(ids, snrs):
            agents.append(DeviceAgent(session, ks, system, k, key, o, domain, len(ids) > 1, source.backbone, snr))
        plan = None
        if o.link_plan:
            from .plan import PlanFollower

            plan = PlanFollower(key, o.system, domains=list(sources))
        stream_frames(session, ks, host, agents, source, o, K, plan)
    finally:
        for a in agents:
            a.close()
        host.close()
    return agents[0].stats() if len(agents) == 1 else {"devices": [a.stats() for a in agents]}


def stream_frames(session, ks: KeySpace, host: ProcessRuntime, agents: list[DeviceAgent], source,
                  o: DeviceOptions, K: int, plan=None) -> None:
    """Wait for the peers, then send every agent's view of each frame at the shared clock (each
    frame at the SNR and from the domain of the scenario's link plan, when following one).

    The process-wide subscriptions (adapter status, liveliness) count their refusals in the
    first hosted device's status, so a camera process reports every refusal it made."""
    adapter_state: dict[str, Any] = {"state": None, "offers": None}
    rejects = agents[0].rt.rejects

    def on_adapter(sample) -> None:
        msg = decode(sample.payload, "adapter_status")
        adapter_state["state"], adapter_state["offers"] = msg["state"], msg.get("offers")
        for a in agents:
            if msg["state"] == "committed" and msg["version"] > a.core.vm.active:
                a.poller.poke()  # the adapter is (back) on a version this device does not run: ask now

    sub = session.declare_subscriber(ks.adapter_status(), safe_callback(on_adapter, rejects, name="adapter_status"))
    subs = [sub]
    if plan is not None:  # subscribe, then ask: a plan published in between is not missed
        subs.append(session.declare_subscriber(ks.link_plan(), safe_callback(lambda s: plan.on_message(s.payload),
                                                                             rejects, name="link_plan")))
        fetch(session, ks.link_plan(), lambda p, k: safe_callback(lambda: plan.on_message(p), rejects,
                                                                   name="fetch link_plan")())
    alive = AliveTracker(session, ks, rejects)
    try:
        for a in agents:
            a.set_state("waiting")
        t_wait = time.monotonic()
        while not host.stop.is_set() and o.wait_peers > 0 and time.monotonic() - t_wait < o.wait_peers:
            if len(alive.devices() & set(range(K))) >= K and alive.ids("server"):
                break
            host.stop.wait(0.05)
        for a in agents:
            a.set_state("streaming")  # its clock (fps, t0) reaches the server before its first frame
        clock = FrameClock(o.fps, o.t0)
        t_start = time.time()
        nxt = clock.frame_at(time.time() + 0.25) + 1
        while not host.stop.is_set():
            if o.duration is not None and time.time() - t_start >= o.duration:
                break
            due, now = clock.time_of(nxt), time.time()
            if now < due:
                for a in agents:
                    a.rt.tick()
                if host.stop.wait(min(due - now, 0.1)):
                    break
                continue
            if now - due > o.max_lag:  # fell too far behind: skip to the present (a real camera drops)
                jump = clock.frame_at(now)
                for a in agents:
                    a.counters["skipped"] += jump - nxt
                nxt = jump
            offers = adapter_state["offers"] if adapter_state["offers"] is not None else \
                adapter_state["state"] in (None, "idle", "collecting")
            if plan is not None:
                follow(plan.at(clock.time_of(nxt)), agents, source)
            for a in agents:
                a.send(source, nxt, offers)
            nxt += 1
    finally:
        alive.undeclare()
        for s in subs:
            s.undeclare()


def follow(now: tuple[list[float], str] | None, agents: list[DeviceAgent], source) -> None:
    """Apply the link plan's state of this frame: each agent's link SNR, the stream's domain."""
    if now is None:
        return
    snr, domain = now
    if source.set_domain(domain):
        log.info("stream switched to domain %s", domain)
    for a in agents:
        a.domain = domain
        a.set_snr(snr[a.k])

"""`edge-emu server`: the edge server as its own process on the Zenoh network.

Subscribes to ``device/*/features``, its bundles ``rollout/*/server`` and ``rollout/commit``;
publishes ``server/predictions`` (one per frame) and ``server/snr`` (the link SNR estimates
over the last ``snr_window`` views of each link and the label-free health of the current
version's predictions, :mod:`.health`, once a second); declares ``alive/server/<id>`` and follows the devices' tokens (a device that is
down is not waited for). It fetches the latest rollout when it starts and then polls for it
every ``poll_s`` seconds, so a server restarted while the adapter was down catches up. It reads the devices' status messages (``status/device/*``) for the
frame clock when it is not given ``--fps`` / ``--t0``: views are refused (``no_clock``) until a
strict majority of the devices announce the same clock, and after that only frames within
``--frame-window`` seconds of the clock are accepted.

Features are pulled from a FIFO queue by their own thread (:func:`receive_features`), which files
each view and decodes the frames it completed at once, in batches under load; the main loop
decodes the frames whose deadline passed and publishes the SNR estimates.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from ..transport import KeySpace, WireError, ZenohConfig, device_index, encode, load_key, safe_callback
from ..transport.fastwire import PredictionEncoder
from ..emulator.common import FrameClock, ProcessRuntime, limit_threads
from ..emulator.net import AliveTracker, RolloutPoller, block_publisher, fetch

log = logging.getLogger(__name__)


@dataclass
class ServerOptions:
    checkpoint: Path
    connect: list[str]
    system: str = "default"
    id: str = "0"
    key: str | None = None
    key_file: Path | None = None  # the signing key's file (0600), or the systemd credential edge-emu-key
    deadline_ms: float = 500.0
    snr_period: float = 1.0
    fps: float | None = None  # the shared frame clock (with t0); None: adopted from the devices
    t0: float | None = None
    frame_window_s: float = 30.0
    parent_pid: int | None = None
    stats: Path | None = None
    insecure_dev_key: bool = False
    state_file: Path | None = None  # the highest version accepted, persisted (replays refused after a restart)
    poll_s: float = 2.0  # ask the adapter's queryable for the latest commit this often
    snr_window: int = 16  # views per link in the SNR estimate (16 at 4 fps: 4 s; a fade is settled within seconds)
    health_window: int = 64  # complete frames in the health window and the version's reference


FEATURES_QUEUE = 4096  # features received and not yet filed; when full, zenoh holds the rest back (no loss)
MAX_BATCH = 512  # views filed before the frames they completed are decoded


def receive_features(fifo, core, device_of, publish, rejects) -> None:
    """The features' own thread: take what has arrived (blocking only when nothing has), file
    the burst under one lock, then decode every frame it completed in one batch and publish.

    Pulling from a FIFO channel instead of a per-sample callback costs no GIL hand-off per
    message, and a burst of views is decoded with one matrix product, while a lone frame is
    decoded as soon as its last view is in (no tick to wait for). Nothing raised here stops
    the thread: refusals are counted by reason, anything else as ``callback_error:<Type>``."""
    while True:
        try:
            batch = [fifo.recv()]
            while len(batch) < MAX_BATCH and (nxt := fifo.try_recv()) is not None:
                batch.append(nxt)
        except zenoh.ZError:  # the subscriber was undeclared: the server is stopping
            return
        t_recv = time.time()
        try:
            items = [(smp.payload, k, t_recv) for smp in batch if (k := device_of(smp)) is not None]
            if core.on_features_many(items):
                publish(core.decode(core.take_ready()))
        except Exception as e:  # noqa: BLE001 - a bug must not silence the server
            if rejects.inc(f"callback_error:{type(e).__name__}") == 1:
                log.exception("features thread: %s", e)


def run_server(o: ServerOptions) -> dict[str, Any]:
    from ..checkpoint import load_checkpoint
    from ..emulator.versioning import base_digest
    from .core import ServerCore

    ks = KeySpace(o.system)
    rt = ProcessRuntime("server", o.id, ks, parent_pid=o.parent_pid, stats_path=o.stats)
    rt.install_signals()
    key = load_key(o.key, key_file=o.key_file, allow_insecure_default=o.insecure_dev_key)
    limit_threads()
    system, meta = load_checkpoint(o.checkpoint, with_extractor=False)
    if (o.fps is None) != (o.t0 is None):
        raise ValueError("give both --fps and --t0 (the devices' frame clock), or neither")
    clock = FrameClock(o.fps, o.t0) if o.fps is not None else None
    core = ServerCore(system.cfg, system.decoder.state_dict(), key=key, rejects=rt.rejects,
                      deadline_s=o.deadline_ms / 1000.0, clock=clock, frame_window_s=o.frame_window_s,
                      require_clock=True, system_id=o.system, base=base_digest(system), state_path=o.state_file,
                      snr_window=o.snr_window, health_window=o.health_window)
    published = {"predictions": 0}

    def status() -> dict[str, Any]:
        s = core.status()
        s["counters"].update(published)
        return s

    def stats() -> dict[str, Any]:
        s = status()
        return {"counters": s["counters"], "version": core.vm.active, "versions": core.vm.history,
                "snr_db": core.snr_estimates(), "stage_ms": core.stages.summary(), "health": s["info"]["health"],
                "a_out": s["info"]["a_out"]}

    rt.status_fn, rt.stats_fn = status, stats
    session = rt.open(ZenohConfig(connect=o.connect))
    try:
        pub_pred = block_publisher(session, ks.predictions())
        pub_snr = block_publisher(session, ks.snr())

        feature_keys = {ks.features(k): k for k in range(system.cfg.num_devices)}  # no key parsing per view

        def on_bundle(sample) -> None:
            if core.vm.on_bundle(sample.payload) is not None:
                rt.request_status()  # the acknowledgement the adapter waits for

        def on_commit(sample) -> None:
            core.vm.on_commit(sample.payload)

        def on_device_status(sample) -> None:
            role, pid = ks.status_party(sample.key_expr)
            if role != "device" or not pid.isdigit():
                raise WireError("bad_key", f"not a device status key: {sample.key_expr}")
            core.on_device_status(sample.payload, int(pid))

        def on_alive(role: str, pid: str, up: bool) -> None:
            if role == "device" and pid.isdigit():
                core.set_alive(int(pid), up)

        pred_encoder = PredictionEncoder()
        active, lock = [core.vm.active], threading.Lock()

        def publish(preds) -> None:  # from the views' threads and the main loop
            for p in preds:
                pub_pred.put(pred_encoder.encode(p))
            with lock:
                published["predictions"] += len(preds)
                switched, active[0] = core.vm.active != active[0], core.vm.active
            if switched:
                rt.request_status()  # the switch, confirmed at once

        def device_of(sample) -> int | None:
            key = str(sample.key_expr)
            k = feature_keys.get(key)
            if k is None:
                try:
                    k = device_index(key)
                except ValueError:
                    rt.rejects.inc("bad_key")
            return k

        sub_features = session.declare_subscriber(ks.features_all(), zenoh.handlers.FifoChannel(FEATURES_QUEUE))
        # the thread reads the channel (the handler), never the subscriber: undeclaring a subscriber
        # while another thread blocks in its recv() fails ("Already borrowed")
        receiver = threading.Thread(target=receive_features, name="features", daemon=True,
                                    args=(sub_features.handler, core, device_of, publish, rt.rejects))
        receiver.start()
        subs = [session.declare_subscriber(ks.rollout_server_all(), safe_callback(on_bundle, rt.rejects, name="bundle")),
                session.declare_subscriber(ks.rollout_commit(), safe_callback(on_commit, rt.rejects, name="commit")),
                session.declare_subscriber(ks.status_all("device"),
                                           safe_callback(on_device_status, rt.rejects, name="device status"))]
        alive = AliveTracker(session, ks, rt.rejects, on_change=on_alive)
        fetch(session, ks.rollout_server_all(), lambda p, k: safe_callback(lambda: core.vm.on_bundle(p), rt.rejects)())
        fetch(session, ks.rollout_commit(), lambda p, k: safe_callback(lambda: core.vm.on_commit(p), rt.rejects)())
        # and for ever after: a commit the server missed (the adapter was down when it restarted)
        poller = RolloutPoller(session, core.vm, ks.rollout_server_all(), ks.rollout_commit(), rt.rejects,
                               period_s=o.poll_s, on_staged=rt.request_status).start()
        rt.declare_alive()
        last_snr = 0.0
        while not rt.stop.is_set():  # frames past their deadline (incomplete) and the SNR estimates
            publish(core.decode(core.collect(timeout=0.05)))
            now = time.time()
            if now - last_snr >= o.snr_period:
                last_snr = now
                est = core.snr_estimates()
                if any(e is not None for e in est):
                    pub_snr.put(encode("snr", t=now, snr_db=[float("nan") if e is None else e for e in est],
                                       frame=core.last_decoded, health=core.health.snapshot(),
                                       snr_views=core.snr_views()))
            rt.tick()
        # shutdown: the frames still open are decoded (incomplete) rather than lost
        publish(core.drain())
        poller.stop()
        alive.undeclare()
        sub_features.undeclare()  # closes its queue: the receiver's recv() returns
        receiver.join(5.0)
        for s in subs:
            s.undeclare()
    finally:
        rt.close()
    return stats()

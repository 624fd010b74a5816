"""`edge-emu adapter`: the adaptation service as its own process on the Zenoh network.

Subscribes to ``device/*/offer`` (unlabeled backbone features), ``server/snr`` (the link SNR
estimates) and every process's status (``status/*/*``: the rollout acknowledgements);
publishes ``adapter/status``, the bundles ``rollout/<v>/device/<k>`` and ``rollout/<v>/server``
(congestion control BLOCK) and the signed ``rollout/commit``; answers queries on
``rollout/**`` with the latest bundles and commit (for parties that start after a rollout);
declares ``alive/adapter/<id>``.

Rollout (:meth:`.core.AdapterCore.rollout_step`): publish the bundles, wait until the server
and every device that is up report the new version staged with the SHA-256 of the bundle signed
for them (re-publishing every 2 s), then commit at a switch frame ``margin`` seconds ahead of
the adapter's frame clock (``--fps`` / ``--t0``, else the clock a strict majority of the devices
announce), re-publish the commit until every party reports the switch (again with its bundle's
SHA-256). A party that does not acknowledge within ``ack_timeout_s`` (``--ack-timeout``) fails
the rollout cleanly (nothing committed; state ``failed``, the missing parties in the rollout's
record); one that never confirms the switch is recorded as ``unconfirmed``.

Rounds (:mod:`.rounds`, :mod:`.drift`): with ``drift`` enabled (the default of ``edge-emu adapter``),
the collection never stops (the status says ``offers: true``), and once a version is live the
adapter watches the server's SNR estimates and health and the cameras' features, and starts a
new round by itself: on a channel drift (trains at once: KD, seconds), on a domain drift
(collects afresh first), or once the store has grown (a data round, preempted by either drift).
The rounds are polled on every pass of the loop, also while one trains. Its status (``info.rounds``, ``info.drift``, ``info.pending_round``) and
stats (``rounds``) list every round. Who a status
message is from is read from its key, never from its payload (:meth:`.core.AdapterCore.on_status`).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from ..config import DEFAULT_ADAPT_AFTER, DEFAULT_VIEW_DROPOUT, SERVICE_BATCH_SIZE, TEACHER_ENSEMBLE
from ..transport import KeySpace, ZenohConfig, device_index, encode, load_key, publish_bundle, safe_callback
from ..emulator.common import FrameClock, ProcessRuntime, limit_threads
from ..emulator.net import AliveTracker, block_publisher
from .drift import DriftConfig
from .rounds import CrPolicy

log = logging.getLogger(__name__)


@dataclass
class AdapterOptions:
    checkpoint: Path
    connect: list[str]
    state_dir: Path
    system: str = "default"
    id: str = "0"
    key: str | None = None
    key_file: Path | None = None  # the signing key's file (0600), or the systemd credential edge-emu-key
    adapt_after: int = DEFAULT_ADAPT_AFTER
    snr_target: list[float] | None = None
    epochs: int | None = None  # DASEIN step 1, step 2 (None: the preset's)
    finetune_epochs: int | None = None
    batch_size: int = SERVICE_BATCH_SIZE
    seed: int = 0
    teacher_ensemble: int = TEACHER_ENSEMBLE  # step-1 seeds whose models teach step 2 together (1: one model)
    view_dropout: float = DEFAULT_VIEW_DROPOUT  # every round trains with views dropped at this rate
    margin_s: float | None = None  # None: sized from the measured transport latency (AdapterCore.propagation_margin)
    ack_timeout_s: float = 60.0
    fps: float | None = None  # the shared frame clock (with t0); None: adopted from the devices
    t0: float | None = None
    frame_window_s: float = 30.0
    parent_pid: int | None = None
    stats: Path | None = None
    insecure_dev_key: bool = False
    data: str | None = None
    fsync: bool = True
    threads: int = 1
    extra: dict = field(default_factory=dict)
    drift: DriftConfig = field(default_factory=DriftConfig)  # enabled: adapt again on drift
    cr_policy: CrPolicy = field(default_factory=CrPolicy)


def _source_features(system, meta, data: str | None):
    from ..pipeline import Extractor, domain_features, open_dataset

    folder = open_dataset(data if data is not None else meta.get("data"))
    source = meta.get("source") or folder.domains[0]
    ex = Extractor(system.extractor, system.cfg.backbone, system.cfg.weights, meta.get("weights_identity", ""))
    fs = domain_features(folder, [source], ex, system.cfg, max_per_class=meta.get("max_per_class"),
                         show_progress=False)[source]
    return fs


def bundle_key(ks: KeySpace, v: int, party: str) -> str:
    return ks.rollout_server(v) if party == "server" else ks.rollout_device(v, int(party.split("/")[1]))


def rollout_query_handler(core, ks: KeySpace):
    """The queryable's callback on ``rollout/**``: the latest version's bundles and its commit
    (once committed), for parties that (re)start after a rollout."""
    def on_query(query) -> None:
        v = core.st["published"]
        if not v:
            return
        sel = query.key_expr
        for party, blob in core.bundles(v).items():
            k = bundle_key(ks, v, party)
            if sel.intersects(zenoh.KeyExpr(k)):
                query.reply(k, blob)
        c = core.commit_payload(v)
        if c is not None and sel.intersects(zenoh.KeyExpr(ks.rollout_commit())):
            query.reply(ks.rollout_commit(), c)

    return on_query


def _poll(core, now: float, rejects) -> dict | None:
    """:meth:`.core.AdapterCore.poll_rounds`; a bug there is logged and counted, never the end of the service."""
    try:
        return core.poll_rounds(now)
    except Exception as exc:  # noqa: BLE001
        if rejects.inc(f"round_error:{type(exc).__name__}") == 1:
            log.exception("starting a round failed: %s", exc)
        return None


def run_adapter(o: AdapterOptions) -> dict[str, Any]:
    from ..checkpoint import load_checkpoint
    from .core import AdapterCore, RoundPreempted

    ks = KeySpace(o.system)
    rt = ProcessRuntime("adapter", o.id, ks, parent_pid=o.parent_pid, stats_path=o.stats)
    rt.install_signals()
    key = load_key(o.key, key_file=o.key_file, allow_insecure_default=o.insecure_dev_key)
    limit_threads(o.threads)
    if (o.fps is None) != (o.t0 is None):
        raise ValueError("give both --fps and --t0 (the devices' frame clock), or neither")
    system, meta = load_checkpoint(o.checkpoint, with_extractor=True)
    system.set_view_dropout(o.view_dropout)  # the rounds' models copy the deployed config
    source = _source_features(system, meta, o.data)
    system.extractor = None
    core = AdapterCore(system, source, o.state_dir, key=key, rejects=rt.rejects, adapt_after=o.adapt_after,
                       system_id=o.system,
                       snr_target=o.snr_target, fsync=o.fsync,
                       clock=FrameClock(o.fps, o.t0) if o.fps is not None else None, frame_window_s=o.frame_window_s,
                       adapt_kw={"epochs": o.epochs, "finetune_epochs": o.finetune_epochs,
                                 "batch_size": o.batch_size, "seed": o.seed}, teacher_ensemble=o.teacher_ensemble,
                       drift=o.drift, cr_policy=o.cr_policy)
    K = core.K
    train_box: dict[str, Any] = {}

    def status() -> dict[str, Any]:
        v = core.st["published"]
        r = core.st["rollouts"].get(v, {}) if v else {}
        return {"state": core.state, "version": core.st["version"], "staged": v if v > core.st["version"] else None,
                "counters": {**core.store.counters(), "adapt_after": core.adapt_after},
                "info": {"progress": core.progress, "snr_estimate": core.snr_est, "published": v,
                         "switch_frame": r.get("switch_frame"), "trained_at": r.get("trained_at"),
                         "switched_at": r.get("switched_at"), "redeploy_seconds": r.get("redeploy_seconds"),
                         "history": r.get("history"), "error": core.st.get("error"),
                         "a_out": r.get("a_out", core.cfg.a_out), "rounds": core.st["rounds"][-20:],
                         "pending_round": core.sched.pending,
                         "drift": {"enabled": core.drift.enabled, "channel": core.channel.to_json(),
                                   "domain": core.domain.to_json()}}}

    def stats() -> dict[str, Any]:
        s = status()
        return {"state": s["state"], "version": s["version"], **s["counters"], "rollouts": core.st["rollouts"],
                "rounds": core.st["rounds"], "offer_keys": len(core.store.keys())}

    rt.status_fn, rt.stats_fn = status, stats
    session = rt.open(ZenohConfig(connect=o.connect))
    try:
        pub_status = block_publisher(session, ks.adapter_status())
        pub_commit = block_publisher(session, ks.rollout_commit())

        def on_offer(sample) -> None:
            core.on_offer(sample.payload, device_index(str(sample.key_expr)))

        def on_snr(sample) -> None:
            core.on_snr(sample.payload)

        def on_status(sample) -> None:
            core.on_status(sample.payload, *ks.status_party(sample.key_expr))

        on_query = rollout_query_handler(core, ks)

        subs = [session.declare_subscriber(ks.offers_all(), safe_callback(on_offer, rt.rejects, name="offer")),
                session.declare_subscriber(ks.snr(), safe_callback(on_snr, rt.rejects, name="snr")),
                session.declare_subscriber(ks.status_all(), safe_callback(on_status, rt.rejects, name="status"))]
        queryable = session.declare_queryable(ks.rollout_all(), safe_callback(on_query, rt.rejects, name="query"))
        alive = AliveTracker(session, ks, rt.rejects)
        rt.declare_alive()

        last_pub = last_adapter_status = 0.0
        phase, phase_since = None, time.time()  # the rollout phase and since when (the ack timeout)

        def adapter_status() -> None:
            r = core.sched.open_round
            what = f"round {r['number']} ({r['trigger']}): " if r else ""
            pub_status.put(encode("adapter_status", state=core.state, version=core.st["version"], t=time.time(),
                                  progress=float(core.progress), offers=core.wants_offers(),
                                  detail=f"{what}{core.store.num_complete}/{core.adapt_after} samples"))

        def publish_bundles(v: int) -> None:
            for party, blob in core.bundles(v).items():
                publish_bundle(session, bundle_key(ks, v, party), blob)

        def parties_up() -> list[tuple[str, str]]:
            out = [("server", s) for s in sorted(alive.ids("server"))]
            out += [("device", str(k)) for k in sorted(alive.devices()) if 0 <= k < K]
            return out

        while not rt.stop.is_set():
            now = time.time()
            state = core.state
            # every pass, also while a round trains: the detectors' requests queue up (and a data
            # round still training is preempted); a round starts only once the live one is settled
            if _poll(core, now, rt.rejects) is not None:
                state = core.state  # a channel or data round trains at once; a domain round collects first
            if state in ("collecting", "training") and "thread" not in train_box and (
                    core.ready() if state == "collecting" else core.sched.open_round is not None):
                if state == "collecting":
                    core.start_training(now)

                def work() -> None:
                    try:
                        train_box["result"] = core.train()
                    except RoundPreempted as exc:
                        log.info("%s", exc)
                        train_box["error"] = exc
                    except Exception as exc:  # noqa: BLE001
                        log.exception("adaptation failed")
                        train_box["error"] = exc

                train_box["thread"] = threading.Thread(target=work, name="dasein", daemon=True)
                train_box["thread"].start()
            elif state == "training" and "thread" in train_box and not train_box["thread"].is_alive():
                th = train_box.pop("thread")
                th.join()
                if isinstance(train_box.get("error"), RoundPreempted):
                    train_box.pop("error")
                    core.preempt_training()
                elif "error" in train_box:
                    core.fail_training(str(train_box.pop("error")).splitlines()[0][:200])
                else:
                    new, hist = train_box.pop("result")
                    v = core.make_rollout(new, hist)
                    log.info("version %d trained (%s); publishing bundles", v, hist.get("implementation"))
                    publish_bundles(v)
                    last_pub = time.time()
                    core.st["rollouts"][v]["published_at"] = last_pub
            elif state in ("rolling_out", "committing"):
                v = core.st["published"]
                if phase != (state, v):
                    phase, phase_since = (state, v), now
                ev = core.rollout_step(parties_up(), margin_s=o.margin_s, ack_timeout_s=o.ack_timeout_s,
                                       phase_since=phase_since, now=now)
                if ev == "committed":
                    pub_commit.put(core.commit_payload(v))
                    last_pub = time.time()
                elif ev is None and now - last_pub > 2.0:
                    if state == "rolling_out":
                        publish_bundles(v)
                    else:
                        pub_commit.put(core.commit_payload(v))
                    last_pub = now
            if now - last_adapter_status > 0.5:
                last_adapter_status = now
                adapter_status()
            rt.tick()
            rt.stop.wait(0.05)
        alive.undeclare()
        queryable.undeclare()
        for s in subs:
            s.undeclare()
    finally:
        core.close()
        rt.close()
    return stats()

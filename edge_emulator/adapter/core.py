"""The adaptation service, without any networking (the process main wires it to Zenoh).

* collects the devices' offers into a durable :class:`~.store.OfferStore` (validated, deduped by
  ``(frame, device)``, committed to SQLite before they count; offers carry no label and none is
  stored; an offer the store cannot write is refused as ``store_write_failed``);
* bounds what it keeps: offers only of frames within the frame clock's window (once it has a
  clock), at most ``max_samples`` complete samples (default ``2 * adapt_after``; offers of new
  frames beyond are refused as ``store_full``), at most ``max_incomplete`` incomplete frames and
  none older than ``incomplete_max_age_s`` (dropped, counted), the status of the K devices and of
  at most ``MAX_STATUSES`` other parties;
* reads every process's status message as the rollout's acknowledgements
  (:meth:`AdapterCore.on_status`). The sender's role and id are those of the key it arrived on
  (``status/<role>/<id>``, which the router's ACL lets only that party publish on); a payload
  naming another party is refused (``status_mismatch``), as is a version that was never
  published (``unknown_version``), a reported frame outside the adapter's frame clock +-
  ``frame_window_s`` (``implausible_frame``), and an acknowledgement whose SHA-256 is not the
  one of the bundle the adapter signed for that party (``ack_sha_mismatch``; a version it has no
  record of, after ``state.json`` was lost, is not checked and acknowledges nothing). The switch frame of
  a commit comes from the adapter's own frame clock (given, or adopted from a strict majority
  of the devices, :class:`~edge_emulator.emulator.clock.ClockVote`), never from a single report;
* sizes the switch margin from measurements: a commit names the first frame due more than
  ``PROPAGATION_SAFETY`` x the transport latency p90 the edge server reports (at least
  ``MIN_MARGIN_S``) ahead, plus the largest lead of a party's clock, which it measures from the
  frame ids in their status messages (:meth:`AdapterCore.clock_offsets`), warning above
  ``skew_warn_s``; at most ``MAX_MARGIN_S`` in all;
* bounds the step-2 SNR: every estimate of the edge server is clamped into ``SNR_RANGE_DB`` and
  the SNR used is, per device, the median of the last ``SNR_HISTORY`` estimates;
* holds the labeled source feature cache (the checkpoint's source domain through
  :func:`edge_emulator.pipeline.domain_features`);
* once ``adapt_after`` complete target samples are in, runs DASEIN (:func:`.dasein.adapt_system`:
  step 1, then step 2 at the target SNR: the one configured, else the edge server's estimate);
* with drift detection on, never stops collecting: the devices are asked for offers in every
  state (:meth:`AdapterCore.wants_offers`), the store is *rolling* (the newest ``keep_samples``),
  every round trains on all of it, and a committed round's samples (at most ``REFERENCE_MAX``,
  ``models/reference-v<N>.npy``) are the feature reference of the domain's feature test
  (:meth:`AdapterCore.check_features`, :class:`.drift.FeatureMonitor`); once the store holds
  ``refresh_growth`` times the samples the live version learned from, a *data* round runs full
  DASEIN on it (preempted by a channel or domain request while it trains);
* adapts again by itself (:mod:`.drift`, :mod:`.rounds`): once a version is live, a channel
  drift (a link's SNR estimate moved beyond its threshold for the hold time) starts a step-2-only
  round (KD from the live version's teacher at the new SNRs, on the stored samples); a domain
  drift (the server's health signals against the version's reference) restarts the collection
  (the store is cleared, the state is ``collecting`` again, so the devices offer again) and runs
  full DASEIN on the fresh samples. Rounds never overlap (one pending request); each is recorded
  in ``state.json`` (``rounds``: number, trigger, inputs, version, start / end, outcome). A round
  whose lowest target SNR falls below the CR policy's threshold rolls out a larger CR
  (:class:`.rounds.CrPolicy`: full DASEIN at that CR, new compressor and decoder shapes, whose
  ``a_out`` the bundles' signed meta carries);
* turns the adapted system into one versioned rollout: a signed bundle per device (its
  compressor) and one for the server (the decoder), persisted under ``state_dir/rollout/v<N>/``,
  and a signed commit naming the switch frame and every bundle's SHA-256.

Its state (``state_dir/state.json``, written atomically with file and directory fsynced) survives
restarts: a restarted service neither loses a collected sample nor forgets a rollout it made; if
``state.json`` is lost or unreadable, it is set aside and no version present in ``rollout/`` is
ever published again with other weights (parties refuse that as ``version_conflict``).
"""

from __future__ import annotations

import json
import logging
import math
import os
import secrets
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..cache import FeatureSet
from ..config import DEFAULT_ADAPT_AFTER
from ..emulator.clock import ClockVote, FrameWindow
from ..emulator.common import FrameClock, fsync_dir, write_json_atomic
from ..transport.weights import commit_signature
from ..emulator.versioning import base_digest
from ..models import EdgeInferenceSystem
from ..transport import WireError, decode, device_party, encode, pack_bundle
from .drift import ChannelDetector, DomainDetector, DriftConfig, DriftState, FeatureMonitor
from .rounds import CrPolicy, RoundScheduler, Trigger, symbols_per_frame
from .store import LEGACY_FILE, OFFERS_FILE, OfferStore, StoreFull, StoreWriteError

log = logging.getLogger(__name__)

MAX_STATUSES = 64  # non-device parties whose last status the adapter keeps (the oldest report goes first)
SKEW_WARN_S = 0.25  # a party whose frame ids run this far ahead of the adapter's clock is warned about
MAX_MARGIN_S = 10.0  # the switch margin never grows beyond this (a party further ahead switches late)
DEFAULT_MARGIN_S = 0.5  # the switch margin until the edge server has measured the transport latency
MIN_MARGIN_S = 0.1  # never less (scheduling jitter of the parties' processes)
PROPAGATION_SAFETY = 4.0  # x the measured transport p90
SNR_RANGE_DB = (-20.0, 40.0)  # an SNR estimate is clamped into this range
SNR_HISTORY = 15  # the step-2 SNR is the median of the last estimates per device (one spike is ignored)
FEATURE_WINDOW = 64  # the newest complete samples the domain's feature test judges
FEATURE_CHECK_S = 1.0  # how often the feature test runs
REFERENCE_MAX = 256  # training samples kept as a version's feature reference
ROUND_ATTEMPTS = 3  # a drift round that failed (training or rollout) is asked for again, this many tries in all


class RoundPreempted(Exception):
    """A data round's training stopped for a drift request (:meth:`AdapterCore.preempt_training`)."""


def _party_file(party: str) -> str:
    return party.replace("/", "-") + ".bundle"


def _write_bytes_atomic(path: Path, data: bytes) -> None:
    new_dir = not path.parent.exists()
    path.parent.mkdir(parents=True, exist_ok=True)
    if new_dir:
        fsync_dir(path.parent.parent)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


class AdapterCore:
    def __init__(self, system: EdgeInferenceSystem, source: FeatureSet, state_dir: Path, *, key: bytes, rejects,
                 adapt_after: int = DEFAULT_ADAPT_AFTER, snr_target: list[float] | None = None, adapt_kw: dict | None = None,
                 teacher_ensemble: int = 1,
                 fsync: bool = True, clock: FrameClock | None = None, frame_window_s: float = 30.0,
                 max_samples: int | None = None, max_incomplete: int = 1024,
                 incomplete_max_age_s: float = 120.0, system_id: str = "default",
                 skew_warn_s: float = SKEW_WARN_S, drift: DriftConfig | None = None,
                 cr_policy: CrPolicy | None = None) -> None:
        self.system = system
        # what every bundle and commit is bound to: this deployment's system id and base checkpoint
        self.system_id = system_id
        self.base = base_digest(system)
        self.cfg = system.cfg
        self.K, self.a_in = self.cfg.num_devices, self.cfg.feature_dim
        self.source = source
        self.state_dir = Path(state_dir)
        self.key = key
        self.rejects = rejects
        self.adapt_after = int(adapt_after)
        self.snr_target_cfg = snr_target
        self.adapt_kw = dict(adapt_kw or {})
        self.teacher_ensemble = int(teacher_ensemble)  # step-1 seeds that teach step 2 (adapter/dasein.py)
        self.fsync = bool(fsync)
        # continuous adaptation: off unless given (one round, as before); the process turns it on
        self.drift = drift if drift is not None else DriftConfig(enabled=False)
        # with drift detection on, the collection never stops: a rolling store of the newest samples
        rolling = self.drift.enabled
        cap = max_samples if max_samples is not None else (
            max(self.drift.keep_samples, self.adapt_after) if rolling else 2 * self.adapt_after)
        self.store = OfferStore(self.state_dir / OFFERS_FILE, self.K, self.a_in, fsync=fsync,
                                max_samples=cap, max_incomplete=max_incomplete, rolling=rolling)
        self.incomplete_max_age_s = float(incomplete_max_age_s)
        self._last_evict = 0.0
        legacy = self.state_dir / LEGACY_FILE
        if legacy.exists():  # the offer log of earlier versions: imported once, then kept aside
            self.store.import_legacy_log(legacy)
            os.replace(legacy, legacy.with_name(LEGACY_FILE + ".imported"))
        self._lock = threading.Lock()
        self.frame_window_s = float(frame_window_s)
        self.clock_given = clock is not None
        self.window: FrameWindow | None = FrameWindow(clock, frame_window_s) if clock is not None else None
        self.clock_vote = ClockVote(self.K)
        self.statuses: dict[tuple[str, str], dict] = {}
        self.skew_warn_s = float(skew_warn_s)
        self._leads: dict[str, deque] = {}  # party -> recent (frame time - receive time) samples
        self._transport_p90_s: float | None = None  # the edge server's measured transport latency p90
        self._warned_skew: set[str] = set()
        self._snr_hist: deque = deque(maxlen=SNR_HISTORY)
        self.snr_est: list[float] | None = None
        self.snr_est_t = 0.0
        self.progress = 0.0
        self.cr_policy = cr_policy if cr_policy is not None else CrPolicy(enabled=False)
        self.channel = ChannelDetector(self.K, self.drift)
        self.domain = DomainDetector(self.drift)
        self.health: dict | None = None  # the edge server's last health report
        self.features = FeatureMonitor(window=FEATURE_WINDOW, seed=int(self.adapt_kw.get("seed") or 0))
        self._last_feature_check = 0.0
        self._round_x: np.ndarray | None = None  # the open round's training samples (the next reference)
        self._preempt = threading.Event()  # set: the open data round's training stops at its next epoch
        self.st = self._load_state()
        self.sched = RoundScheduler(self.st["rounds"], self.st.get("pending_round"))
        self.teacher = self._load_teacher(self.st["version"])
        self.features.set_reference(self._load_reference(self.st["version"]))

    # -- persisted state ---------------------------------------------------------------------
    def _load_state(self) -> dict[str, Any]:
        p = self.state_dir / "state.json"
        st = {"state": "collecting", "version": 0, "published": 0, "rollouts": {}}
        if p.exists():
            try:
                st.update(json.loads(p.read_text()))
            except Exception as exc:  # noqa: BLE001
                aside = p.with_name(f"state.json.unreadable-{int(time.time())}")
                os.replace(p, aside)
                log.warning("adapter state %s unreadable (%s; kept as %s); starting fresh (offers are kept, "
                            "and no version in %s is used again)", p, exc, aside.name, self.state_dir / "rollout")
        st.setdefault("rounds", [])
        if st["state"] == "training":  # killed while training: train again from the stored samples
            r = st["rounds"][-1] if st["rounds"] and st["rounds"][-1].get("outcome") == "running" else None
            if r is not None and r.get("trigger") in (Trigger.CHANNEL.value, Trigger.DATA.value) and st["version"] > 0:
                # a channel round: back to the live version, the round asked for again (a data
                # round is asked for again by its own rule)
                r.update(outcome="interrupted", ended_at=time.time())
                st["state"] = "committed"
                if r["trigger"] == Trigger.CHANNEL.value:
                    st["pending_round"] = {"trigger": r["trigger"], "t": time.time(), "reason": "restarted mid-round",
                                           "snr_db": (r.get("inputs") or {}).get("snr_db")}
            else:
                st["state"] = "collecting"
        st["rollouts"] = {int(v): r for v, r in st.get("rollouts", {}).items()}
        return st

    def save(self) -> None:
        """Persist the state (file and directory fsynced: a published version is never forgotten)."""
        if hasattr(self, "sched"):
            self.st["pending_round"] = self.sched.pending
        write_json_atomic(self.state_dir / "state.json", {**self.st, "rollouts": {str(v): r for v, r in self.st["rollouts"].items()}},
                          fsync=self.fsync)

    def versions_on_disk(self) -> list[int]:
        """The versions that have a directory ``rollout/v<N>`` (published at some time)."""
        d = self.state_dir / "rollout"
        out = []
        for p in d.iterdir() if d.is_dir() else ():
            if p.name.startswith("v") and p.name[1:].isdigit():
                out.append(int(p.name[1:]))
        return sorted(out)

    @property
    def state(self) -> str:
        return self.st["state"]

    def set_state(self, s: str, **extra) -> None:
        self.st["state"] = s
        self.st.update(extra)
        self.save()

    # -- inputs ------------------------------------------------------------------------------
    def on_offer(self, payload: Any, key_device: int | None = None) -> bool:
        msg = decode(payload, "offer", max_bytes=4 * self.a_in + 2048)  # f: a_in floats, checked before copying
        k, frame, version = msg["device"], msg["frame"], msg["version"]
        if not 0 <= k < self.K:
            raise WireError("unknown_device", f"device {k} is not one of the {self.K} devices")
        if key_device is not None and key_device != k:
            raise WireError("device_mismatch", f"offer of device {k} on device {key_device}'s key")
        f = msg["f"]
        if f.shape != (self.a_in,):
            raise WireError("wrong_shape", f"f has shape {list(f.shape)}, expected [{self.a_in}]")
        if not np.isfinite(f).all():
            raise WireError("non_finite", "f holds NaN / inf")
        if frame < 0:
            raise WireError("implausible_frame", f"negative frame id {frame}")
        if not 0 <= version <= self.st["published"]:
            raise WireError("unknown_version", f"model version {version} was never published")
        if frame < self.st.get("collect_from", 0):
            raise WireError("stale_offer", f"offer of frame {frame}: the collection restarted at frame "
                            f"{self.st['collect_from']} (a domain drift)")
        win = self.clock()
        if win is not None:
            now = time.time()
            win.check(frame, now, what="offer frame")
            if now - self._last_evict > 1.0:  # incomplete frames too old to complete go
                self._last_evict = now
                self.store.evict_incomplete_before(win.now_frame(now) - int(self.incomplete_max_age_s * win.clock.fps))
        # msg.get("label") is never read: adaptation is label-free
        try:
            return self.store.add(frame, k, f)
        except StoreWriteError as exc:  # disk full / I/O error: nothing stored, nothing acknowledged
            raise WireError("store_write_failed", str(exc)) from None
        except StoreFull as exc:
            raise WireError("store_full", str(exc)) from None

    # -- status messages: the rollout's acknowledgements -------------------------------------
    def _party(self, role: str, pid: str) -> str | None:
        if role == "server":
            return "server"
        if role == "device" and pid.isdigit() and 0 <= int(pid) < self.K:
            return device_party(int(pid))
        return None

    def clock(self) -> FrameWindow | None:
        with self._lock:
            return self.window

    def on_status(self, payload: Any, key_role: str, key_id: str, now: float | None = None) -> dict:
        """File one status message that arrived on ``status/<key_role>/<key_id>``; WireError
        (counted by the caller) when it is refused. Returns the decoded message."""
        now = time.time() if now is None else now
        msg = decode(payload, "status")
        if (msg["role"], msg["id"]) != (key_role, key_id):
            raise WireError("status_mismatch", f"status of {msg['role']}/{msg['id']} on {key_role}/{key_id}'s key")
        if key_role == "device" and self._party(key_role, key_id) is None:
            raise WireError("unknown_device", f"device {key_id!r} is not one of the {self.K} devices")
        published = self.st["published"]
        for field in ("version", "staged"):
            v = msg.get(field)
            if v is not None and not 0 <= v <= published:
                raise WireError("unknown_version", f"{key_role}/{key_id} reports {field} {v}; published: {published}")
        if key_role == "device":  # its clock's vote (before the frame check: the vote decides the clock)
            self.clock_vote.report(int(key_id), msg.get("fps"), msg.get("t0"))
            c = self.clock_vote.clock()
            with self._lock:
                if not self.clock_given and c is not None and (self.window is None or self.window.clock != c):
                    log.info("frame clock from the devices: fps %g, t0 %.3f", c.fps, c.t0)
                    self.window = FrameWindow(c, self.frame_window_s)
        win = self.clock()
        if msg.get("frame") is not None:
            if msg["frame"] < 0:
                raise WireError("implausible_frame", f"{key_role}/{key_id} reports frame {msg['frame']}")
            if win is not None and key_role in ("device", "server"):
                # a party's last frame may be old (stopped, idle) but never ahead of the clock
                cur = win.now_frame(now)
                if msg["frame"] > cur + win.window_frames:
                    raise WireError("implausible_frame", f"{key_role}/{key_id} reports frame {msg['frame']}, "
                                    f"the clock is at {cur}")
        if key_role == "server":  # the transport latency it measures sizes the switch margin
            h = (msg.get("info") or {}).get("health")
            if isinstance(h, dict):
                self.on_health(h, now)
            p90 = ((msg.get("info") or {}).get("transport_ms") or {}).get("p90")
            if isinstance(p90, (int, float)) and math.isfinite(p90) and 0 <= p90 <= 1000 * MAX_MARGIN_S:
                self._transport_p90_s = p90 / 1000.0
        party = self._party(key_role, key_id)
        if party is not None and msg.get("frame") is not None and win is not None:
            self._note_lead(party, win.clock.time_of(msg["frame"]) - now)
        if party is not None:  # an acknowledgement must name the bundle the adapter signed
            # (a version the adapter has no record of, its state.json lost, acknowledges nothing
            # and cannot be checked: refusing the whole status would also drop the party's
            # acknowledgement of the version being rolled out, and that rollout would fail)
            sha = lambda v: self.st["rollouts"].get(v, {}).get("sha256", {}).get(party)  # noqa: E731
            v_act, v_st = msg["version"], msg.get("staged")
            if v_act > 0 and sha(v_act) is not None and msg.get("active_sha") != sha(v_act):
                raise WireError("ack_sha_mismatch", f"{party} runs version {v_act} with another bundle")
            if v_st is not None and sha(v_st) is not None and msg.get("staged_sha") != sha(v_st):
                raise WireError("ack_sha_mismatch", f"{party} staged version {v_st} with another bundle")
        msg["t_recv"] = now
        with self._lock:
            self.statuses.pop((key_role, key_id), None)
            self.statuses[(key_role, key_id)] = msg  # insertion order = report order
            others = [p for p in self.statuses if p[0] != "device"]  # devices: at most K, never evicted
            for p in others[:max(0, len(others) - MAX_STATUSES)]:
                del self.statuses[p]
        return msg

    def acknowledged(self, v: int, parties: list[tuple[str, str]], need_active: bool) -> tuple[bool, float | None]:
        """Whether every party in ``parties`` (``(role, id)``, the server among them) reported
        version ``v`` staged (or active when ``need_active``) with its bundle's SHA-256; and
        the latest switch time among them."""
        if not any(r == "server" for r, _ in parties):
            return False, None
        last = None
        for p in parties:
            t = self._acked_one(v, p, need_active)
            if t is None:
                return False, None
            if t:
                last = max(last or 0.0, t)
        return True, last

    def propagation_margin(self) -> float:
        """How far ahead a commit must name its switch frame for every party to hold it in time:
        ``PROPAGATION_SAFETY`` x the p90 of the transport latency the edge server measures (device
        publish -> server receive, the path a commit takes too; the p90, not the p99, so that the
        start-up's first slow frames do not set it for minutes), at least ``MIN_MARGIN_S``;
        ``DEFAULT_MARGIN_S`` until the server has reported one."""
        p90 = self._transport_p90_s
        return DEFAULT_MARGIN_S if p90 is None else max(MIN_MARGIN_S, PROPAGATION_SAFETY * p90)

    def switch_frame(self, margin_s: float | None = None, now: float | None = None) -> int | None:
        """The commit's switch frame: the first frame due more than ``margin_s`` seconds from now
        (None: :meth:`propagation_margin`) plus the largest lead of a party's clock
        (:meth:`clock_offsets`), at most ``MAX_MARGIN_S`` in all; None while the adapter has no clock."""
        win = self.clock()
        if win is None:
            return None
        now = time.time() if now is None else now
        base = self.propagation_margin() if margin_s is None else margin_s
        lead = max([0.0, *self.clock_offsets().values()])
        margin = min(base + lead, max(base, MAX_MARGIN_S))
        return win.now_frame(now + margin) + 1

    def _note_lead(self, party: str, lead: float) -> None:
        """One sample of how far ``party``'s frame ids run ahead of the adapter's clock: its last
        frame's capture time on the shared clock minus when its report arrived. The frame was
        captured before the report was sent, so each sample is a lower bound of the party's
        lead; the estimate is the largest of the recent ones."""
        with self._lock:
            d = self._leads.setdefault(party, deque(maxlen=20))
            d.append(float(lead))
            est = max(d)
        if est > self.skew_warn_s and party not in self._warned_skew:
            self._warned_skew.add(party)
            log.warning("%s runs %.2f s ahead of the adapter's clock (threshold %.2f s): check NTP on its host; "
                        "the switch margin grows by that much (at most %g s)", party, est, self.skew_warn_s, MAX_MARGIN_S)
        elif est <= self.skew_warn_s / 2:
            self._warned_skew.discard(party)

    def clock_offsets(self) -> dict[str, float]:
        """Per party (``server``, ``device/<k>``), how far its clock runs ahead of the adapter's
        (seconds; negative: behind, or its reports arrive late), from its reported frame ids."""
        with self._lock:
            return {p: max(d) for p, d in self._leads.items() if d}

    def on_snr(self, payload: Any) -> None:
        msg = decode(payload, "snr")
        est = msg["snr_db"]
        if len(est) != self.K:
            raise WireError("wrong_shape", f"{len(est)} SNR values for {self.K} devices")
        if any(math.isinf(e) for e in est):
            raise WireError("non_finite", "infinite SNR estimate")
        lo, hi = SNR_RANGE_DB
        clamped = [e if math.isnan(e) else min(hi, max(lo, float(e))) for e in est]  # NaN: no estimate
        if any(not math.isnan(e) and not lo <= e <= hi for e in est):
            self.rejects.inc("snr_clamped")  # counted, not refused: the estimate is kept, bounded
        with self._lock:
            self._snr_hist.append(clamped)
            # per device, the median of the recent estimates: one outlying report moves nothing
            med = []
            for k in range(self.K):
                vals = sorted(h[k] for h in self._snr_hist if not math.isnan(h[k]))
                med.append(vals[len(vals) // 2] if vals else float("nan"))
            self.snr_est, self.snr_est_t = med, time.time()
            if self.watching():
                self.channel.update(clamped, time.time())

    def on_health(self, health: dict, now: float | None = None) -> None:
        """The edge server's health of the live version's predictions (its status, ``info.health``)."""
        now = time.time() if now is None else now
        with self._lock:
            self.health = dict(health)
            if self.watching():
                self.domain.update(health, self.st["version"], now, channel_quiet=self._domain_may_judge())

    def _domain_may_judge(self) -> bool:
        """The domain is judged only while no round is open or pending (the live version's
        reference is about to be replaced) and the channel is STABLE against a calibrated
        reference (or has no estimate at all: a digital link): a fading link also moves the health."""
        if self.sched.open_round is not None or self.sched.pending is not None:
            return False
        no_estimate = self.snr_est is None or all(math.isnan(e) for e in self.snr_est)
        return self.channel.state is DriftState.STABLE and (self.channel.calibrated or no_estimate)

    def wants_offers(self) -> bool:
        """Whether the devices should offer their features: while a round collects, and always
        with drift detection on (the continuous collection: the rolling store keeps the newest
        samples, the domain's feature test reads them, every round trains on them)."""
        return self.state == "collecting" or self.drift.enabled

    def check_features(self, now: float | None = None) -> dict | None:
        """Run the domain's feature test (at most every ``FEATURE_CHECK_S``): the newest complete
        samples against the live version's training samples. Not judged while a domain round is
        open or pending (its fresh collection is on the way). Returns the test's record."""
        now = time.time() if now is None else now
        if not self.watching() or now - self._last_feature_check < FEATURE_CHECK_S:
            return None
        self._last_feature_check = now
        r, p = self.sched.open_round, self.sched.pending
        domain_round = (r is not None and r["trigger"] == Trigger.DOMAIN.value) or (
            p is not None and p["trigger"] == Trigger.DOMAIN.value) or self.st.get("collect_for") == Trigger.DOMAIN.value
        res = None
        if not domain_round:
            live, _ = self.store.samples(FEATURE_WINDOW, newest=True)
            res = self.features.test(live)
        with self._lock:
            self.domain.update_features(res, now)
        return res

    def watching(self) -> bool:
        """Whether the drift detectors run: enabled, and a version from a round is live."""
        return self.drift.enabled and self.st["version"] > 0

    def ready(self) -> bool:
        """The samples a round collects for are in: the initial round, or a domain round's fresh ones."""
        return (self.state == "collecting" and self.store.num_complete >= self.adapt_after
                and (self.st["version"] == 0 or self.st.get("collect_for") == Trigger.DOMAIN.value))

    # -- rounds ------------------------------------------------------------------------------
    def poll_rounds(self, now: float | None = None) -> dict | None:
        """Turn a detector's DRIFTED into a round request, and start the pending one when no round
        is open and the live version is settled (``committed``, or ``failed`` with a version live).
        Returns the round started, if any (the caller starts training for a channel round)."""
        now = time.time() if now is None else now
        self.check_features(now)
        with self._lock:
            ch, dom = self.channel.state, self.domain.state
        if ch is DriftState.DRIFTED:
            snr = self.channel.round_snrs()
            links = self.channel.drifted_links()
            how = self.sched.request(Trigger.CHANNEL, now, f"links {[k + 1 for k in links]} moved beyond "
                                     f"{[round(self.channel.thr[k], 2) for k in links]} dB", snr)
            log.info("channel drift on links %s (SNR now %s): round %s", [k + 1 for k in links], snr, how)
            with self._lock:
                self.channel.reset()  # its next reference: the level the links are at now
            self.save()
        if dom is DriftState.DRIFTED:
            votes, feat = self.domain.votes or {}, self.domain.feature
            why = [f"cameras' features (MMD {feat['mmd']:.4g}, p {feat['p']:.3g} against {feat['n_ref']} training "
                   f"samples)"] if feat and feat["beyond"] else []
            why += [k for k, v in votes.items() if v]
            how = self.sched.request(Trigger.DOMAIN, now, "beyond the live version's reference: " + ", ".join(why))
            log.info("domain drift (%s): round %s", ", ".join(why), how)
            with self._lock:
                self.domain.reset()
            self.save()
        if self.refresh_due():
            n = self.store.num_complete
            self.sched.request(Trigger.DATA, now, f"{n} samples collected, the live version learned from "
                               f"{self.live_learned()}")
            log.info("data round due: %d samples, the live version learned from %s", n, self.live_learned())
        if self.sched.preempts() and self.state == "training" and not self._preempt.is_set():
            log.info("the %s request preempts data round %d", self.sched.pending["trigger"],
                     self.sched.open_round["number"])
            self._preempt.set()
        if self.st["version"] == 0 or self.state not in ("committed", "failed"):
            return None
        req = self.sched.take()
        return self.begin_round(req, now) if req is not None else None

    def _round_inputs(self, snr: list[float], where: str, n: int | None, step: str, cr: float) -> dict:
        from ..config import SystemConfig

        c = SystemConfig.from_dict({**self.cfg.to_dict(), "cr": cr})
        return {"snr_db": [round(float(x), 2) for x in snr], "snr_from": where, "n_target": n, "step": step,
                "cr": cr, "a_out": c.a_out, "symbols_per_frame": symbols_per_frame(c, c.a_out)}

    def live_cr(self) -> float:
        v = self.st["version"]
        return float(self.st["rollouts"].get(v, {}).get("cr", self.cfg.cr)) if v else float(self.cfg.cr)

    def _snr_now(self, asked: list | None) -> list[float]:
        """Per link what a round trains at: once the channel detector is calibrated, its
        :meth:`~.drift.ChannelDetector.round_snrs` (a moved link's level now, the others' trained
        SNR); else ``asked`` (the request's SNRs, or those the live version trained at), else the
        server's estimate."""
        est = self.target_snr_estimate()
        with self._lock:  # the links' level now (a request queued behind a round may be older)
            cur = self.channel.round_snrs() if self.channel.calibrated else [None] * self.K
        asked = asked or est
        return [c if c is not None else (e if e is not None and math.isfinite(e) else est[k])
                for k, (c, e) in enumerate(zip(cur, asked))]

    def live_learned(self) -> int | None:
        """How many target samples the live version's step 1 learned from (a KD round's version:
        its teacher's); None when unknown."""
        r = self.st["rollouts"].get(self.st["version"], {})
        return r.get("n_learned", (r.get("history") or {}).get("n_target"))

    def refresh_due(self) -> bool:
        """A data round is due (:mod:`.rounds`): drift detection on, a version live and settled, no
        round open or pending, and the store holds ``refresh_growth`` times the samples the live
        version learned from (at most the store's cap) and ``adapt_after`` more than it."""
        g, n_live = self.drift.refresh_growth, self.live_learned()
        if not (self.watching() and g > 0 and self.state == "committed" and n_live):
            return False
        if self.sched.open_round is not None or self.sched.pending is not None:
            return False
        n = self.store.num_complete
        return n >= min(self.store.max_samples or n, g * n_live) and n >= n_live + self.adapt_after

    def begin_round(self, req: dict, now: float) -> dict:
        """Open the round of a request: a channel round goes to ``training`` (KD, or full DASEIN
        when the CR policy changes the CR), a data round to ``training`` (full DASEIN on the
        store), a domain round restarts the collection."""
        trig = Trigger(req["trigger"])
        self._preempt.clear()
        if trig in (Trigger.CHANNEL, Trigger.DATA):
            live = self.st["rollouts"].get(self.st["version"], {})
            snr = self._snr_now(req.get("snr_db") or (live.get("history") or {}).get("snr_target"))
            cr = self.cr_policy.choose(snr, self.live_cr(), self.cfg.cr)
            step = "kd" if trig is Trigger.CHANNEL and cr == self.live_cr() else "dasein"
            where = "drift detector" if trig is Trigger.CHANNEL else "links now"
            r = self.sched.open(trig, now, req["reason"], self._round_inputs(snr, where, self.store.num_complete,
                                                                            step, cr))
            self.set_state("training", error=None)
        else:
            try:
                self.store.clear()
            except StoreWriteError as exc:  # the collection cannot restart: the round fails (and is asked again)
                r = self.sched.open(trig, now, req["reason"], {"n_target": None, "step": "dasein"})
                r["attempt"] = int(req.get("attempt", 1))
                self.fail_training(f"offer store not cleared: {exc}"[:200])
                return r
            win = self.clock()
            r = self.sched.open(trig, now, req["reason"], {"n_target": None, "step": "dasein"})
            self.set_state("collecting", collect_for=Trigger.DOMAIN.value, error=None,
                           collect_from=win.now_frame(now) if win is not None else 0)
        r["attempt"] = int(req.get("attempt", 1))
        log.info("round %d (%s) opened: %s", r["number"], r["trigger"], r["reason"])
        return r

    def start_training(self, now: float | None = None) -> dict:
        """The collection is complete: open the initial round (or go on with the open domain round) and train."""
        now = time.time() if now is None else now
        r = self.sched.open_round
        if r is None:
            r = self.sched.open(Trigger.INITIAL if self.st["version"] == 0 else Trigger.DOMAIN, now,
                                "first samples in" if self.st["version"] == 0 else "samples in", {"step": "dasein"})
        snr, where = self.target_snr() if r["trigger"] == Trigger.INITIAL.value else (self.target_snr_estimate(),
                                                                                        "server estimate")
        cr = self.cr_policy.choose(snr, self.live_cr(), self.cfg.cr)
        r["inputs"] = {**r.get("inputs", {}), **self._round_inputs(snr, where, self.store.num_complete, "dasein", cr)}
        r["training_at"] = now
        self.set_state("training")  # (collect_for stays until the round closes: a restart collects for it again)
        return r

    def target_snr_estimate(self) -> list[float]:
        with self._lock:
            est = self.snr_est
        if est is not None and all(math.isfinite(e) for e in est):
            return [round(e, 2) for e in est]
        return list(self.cfg.snr_db)

    def close_round(self, outcome: str, now: float | None = None, **fields) -> None:
        """Close the open round; the detectors start again against the live version."""
        now = time.time() if now is None else now
        r = self.sched.close(outcome, now, **fields)
        self.st["collect_for"] = None
        if r is not None and outcome == "failed" and r["trigger"] not in (Trigger.INITIAL.value, Trigger.DATA.value) \
                and r.get("attempt", 1) < ROUND_ATTEMPTS and self.sched.pending is None:
            # the drift is still there (the detectors start again from the level the links are at now)
            self.sched.pending = {"trigger": r["trigger"], "t": now, "reason": f"retry of round {r['number']}",
                                  "snr_db": (r.get("inputs") or {}).get("snr_db"), "attempt": r.get("attempt", 1) + 1}
        trained = (r.get("inputs") or {}).get("snr_db") if r is not None and outcome == "committed" else None
        with self._lock:
            self.channel.reset(trained)  # a committed round: its training SNRs are the reference
            self.domain.reset()
        if r is not None:
            if outcome == "committed" and self.sched.drop_superseded((r.get("inputs") or {}).get("snr_db"),
                                                                      self.drift.snr_threshold_db):
                log.info("pending channel round dropped: round %d trained at those SNRs", r["number"])
            log.info("round %d (%s) %s, version %s", r["number"], r["trigger"], outcome, r.get("version"))
        self.save()

    def preempt_training(self) -> None:
        """The open data round stopped for a drift request (:mod:`.rounds`): the live version stays."""
        self._preempt.clear()
        self._round_x = None
        self.set_state("committed", error=None)
        self.close_round("preempted")

    def fail_training(self, error: str) -> None:
        self.set_state("failed", error=error)
        self.close_round("failed", error=error)

    def _teacher_path(self, v: int) -> Path:
        return self.state_dir / "models" / f"teacher-v{v}.pt"

    def _load_teacher(self, v: int) -> list[EdgeInferenceSystem]:
        """The live version's teacher: its step-1 model or models (an ensemble) at the source SNR;
        the checkpoint's system for version 0, or when its file is lost."""
        from ..config import SystemConfig

        p = self._teacher_path(v)
        if v and p.exists():
            try:
                d = torch.load(p, map_location="cpu", weights_only=True)
                cfg = SystemConfig.from_dict(json.loads(d["cfg"]))
                out = []
                for state in d.get("states") or [d["state"]]:  # (one "state": a state before ensembles)
                    t = EdgeInferenceSystem(cfg)
                    t.load_state_dict(state, strict=False)
                    out.append(t.eval())
                return out
            except Exception as exc:  # noqa: BLE001 - the checkpoint's system is the fallback
                log.warning("teacher of version %d unreadable (%s): the checkpoint's system teaches", v, exc)
        return [self.system]

    def _reference_path(self, v: int) -> Path:
        return self.state_dir / "models" / f"reference-v{v}.npy"

    def _load_reference(self, v: int) -> np.ndarray | None:
        """The samples version ``v`` was trained on (its feature reference); None when unknown."""
        p = self._reference_path(v)
        if not v or not p.exists():
            return None
        try:
            x = np.load(p, allow_pickle=False)
            if x.ndim != 3 or x.shape[1:] != (self.K, self.a_in):
                raise ValueError(f"shape {list(x.shape)}")
            return x.astype(np.float32)
        except Exception as exc:  # noqa: BLE001 - no reference: the feature test waits for the next round
            log.warning("feature reference of version %d unreadable (%s): the domain's feature test waits", v, exc)
            return None

    def _save_reference(self, v: int, x: np.ndarray) -> None:
        if len(x) > REFERENCE_MAX:
            rng = np.random.default_rng([v, 2012])
            x = x[np.sort(rng.choice(len(x), REFERENCE_MAX, replace=False))]
        p = self._reference_path(v)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.name + ".tmp.npy")
        np.save(tmp, np.ascontiguousarray(x, np.float16), allow_pickle=False)
        os.replace(tmp, p)

    def _save_teacher(self, v: int, teachers: list[EdgeInferenceSystem]) -> None:
        p = self._teacher_path(v)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.name + ".tmp")
        states = [{n: t for n, t in m.state_dict().items() if not n.startswith("extractor.")} for m in teachers]
        torch.save({"cfg": json.dumps(teachers[0].cfg.to_dict()), "states": states}, tmp)
        os.replace(tmp, p)

    def target_snr(self) -> tuple[list[float], str]:
        if self.snr_target_cfg is not None:
            return list(self.snr_target_cfg), "config"
        with self._lock:
            est = self.snr_est
        if est is not None and all(math.isfinite(e) for e in est):
            return [round(e, 2) for e in est], "server estimate"
        return list(self.cfg.snr_db), "source SNR (no estimate)"

    # -- adaptation --------------------------------------------------------------------------
    def train(self) -> tuple[EdgeInferenceSystem, dict]:
        """The open round's training: KD only (a channel round at the live CR), else full DASEIN
        (at the round's CR). The initial round without a recorded round (an older state) is DASEIN."""
        from .dasein import adapt_system, kd_system

        r = self.sched.open_round or {}
        inputs = r.get("inputs") or {}
        kd = inputs.get("step") == "kd"
        # every complete sample in the store (with drift detection on, the newest ``keep_samples``)
        x, frames = self.store.samples()
        if not frames:
            raise RuntimeError("no complete target sample in the store")
        self._round_x = x
        if inputs.get("snr_db") is not None:
            snr, where = list(inputs["snr_db"]), inputs.get("snr_from", "round")
        else:
            snr, where = self.target_snr()
        cr = float(inputs.get("cr", self.live_cr()))
        log.info("%s on %d target samples (frames %d..%d), target SNR %s (%s), CR %g",
                 "KD (step 2)" if kd else "DASEIN", len(frames), frames[0], frames[-1], snr, where, cr)

        data_round = r.get("trigger") == Trigger.DATA.value

        def prog(stage, e, total):
            self.progress = e / max(total, 1)
            if data_round and self._preempt.is_set():
                raise RoundPreempted(f"round {r.get('number')} preempted by a drift request")

        xt = torch.from_numpy(x)
        if kd:
            new, hist = kd_system(self.teacher, self.source, xt, snr_target=snr, on_epoch=prog,
                                  **{k: v for k, v in self.adapt_kw.items() if k != "epochs"})
            hist["teacher"] = self.teacher
        else:
            new, hist = adapt_system(self.system, self.source, xt, snr_target=snr, on_epoch=prog, keep_teacher=True,
                                     cr=None if cr == self.cfg.cr else cr, ensemble=self.teacher_ensemble,
                                     **self.adapt_kw)
        hist.update(snr_target=snr, snr_target_source=where, n_target=len(frames), cr=cr, a_out=new.cfg.a_out)
        return new, hist

    def make_rollout(self, new: EdgeInferenceSystem, hist: dict) -> int:
        """Sign and persist the bundles of the next version; returns it. A version is never reused:
        the next one is above the last published and above every version in ``rollout/`` (whose
        bundles parties may hold though ``state.json`` was lost)."""
        v = max([self.st["published"], *self.versions_on_disk()]) + 1
        teacher = hist.pop("teacher", None)
        # the signed meta names the version's compressed size: parties take a new CR's shapes from it
        meta = {"snr_target": hist.get("snr_target"), "n_target": hist.get("n_target"), "a_out": int(new.cfg.a_out)}
        rollout_id = secrets.token_hex(8)
        bind = {"system": self.system_id, "base": self.base, "rollout": rollout_id}
        parties: dict[str, bytes] = {}
        from ..device.core import device_state

        for k in range(self.K):
            state = device_state(new, k)
            parties[device_party(k)] = pack_bundle(state, version=v, party=device_party(k), key=self.key, meta=meta,
                                                   **bind)
        dec = {n: t.detach().cpu().contiguous() for n, t in new.decoder.state_dict().items()}
        parties["server"] = pack_bundle(dec, version=v, party="server", key=self.key, meta=meta, **bind)
        sha = {}
        for party, blob in parties.items():
            _write_bytes_atomic(self.state_dir / "rollout" / f"v{v}" / _party_file(party), blob)
            sha[party] = json.loads(decode(blob, "weights")["header"])["sha256"]
        if teacher is not None:
            self._save_teacher(v, teacher)
            self._next_teacher = teacher
        if self._round_x is not None:
            self._save_reference(v, self._round_x)
            self._round_x = None
        self.st["published"] = v
        r = self.sched.open_round
        self.st["rollouts"][v] = {"sha256": sha, "rollout_id": rollout_id, "trained_at": time.time(), "switch_frame": None,
                                  "cr": float(new.cfg.cr), "a_out": int(new.cfg.a_out),
                                  "round": r["number"] if r else None, "trigger": r["trigger"] if r else None,
                                  "kind": (r.get("inputs") or {}).get("step") if r else None,
                                  "symbols_per_frame": symbols_per_frame(new.cfg, new.cfg.a_out),
                                  "n_learned": (self.live_learned() if r and (r.get("inputs") or {}).get("step") == "kd"
                                                else hist.get("n_target")),
                                  "history": {k: hist[k] for k in ("seconds", "implementation", "snr_target",
                                                                   "snr_target_source", "n_target") if k in hist}}
        self.sched.update(version=v, trained_at=time.time(),
                          train_seconds=hist.get("seconds"))
        self.set_state("rolling_out")
        return v

    def bundles(self, v: int) -> dict[str, bytes]:
        d = self.state_dir / "rollout" / f"v{v}"
        out = {}
        for party in [device_party(k) for k in range(self.K)] + ["server"]:
            p = d / _party_file(party)
            if p.exists():
                out[party] = p.read_bytes()
        return out

    def commit(self, v: int, switch_frame: int) -> bytes:
        r = self.st["rollouts"][v]
        if r.get("switch_frame") is None:
            r["switch_frame"] = int(switch_frame)
            r["committed_at"] = time.time()
            self.set_state("committing")
        return self.commit_payload(v)

    def commit_payload(self, v: int) -> bytes | None:
        r = self.st["rollouts"].get(v)
        if not r or r.get("switch_frame") is None:
            return None
        sha = dict(r["sha256"])
        bind = {"system": self.system_id, "base": self.base, "rollout": r.get("rollout_id")}
        return encode("commit", version=v, switch_frame=int(r["switch_frame"]), sha256=sha, t=time.time(), **bind,
                      sig=commit_signature(self.key, v, int(r["switch_frame"]), sha, **bind))

    def finish(self, v: int, switched_at: float, unconfirmed: list[str] | None = None) -> None:
        r = self.st["rollouts"][v]
        r["switched_at"] = switched_at
        r["redeploy_seconds"] = max(0.0, switched_at - r["trained_at"])
        if unconfirmed:
            r["unconfirmed"] = list(unconfirmed)
        self.st["version"] = v
        self.set_state("committed")
        teacher = getattr(self, "_next_teacher", None)
        self.teacher = teacher if teacher is not None else self._load_teacher(v)
        self._next_teacher = None
        self.features.set_reference(self._load_reference(v))
        self.close_round("committed", switch_frame=r.get("switch_frame"), switched_at=switched_at,
                         redeploy_seconds=r["redeploy_seconds"], unconfirmed=list(unconfirmed or []))

    def unacknowledged(self, v: int, parties: list[tuple[str, str]], need_active: bool) -> list[str]:
        """The parties (``server``, ``device/<k>``) of ``parties`` that have not acknowledged
        version ``v`` (staged, or active when ``need_active``); ``server`` when none is up."""
        out = [] if any(r == "server" for r, _ in parties) else ["server"]
        return out + [self._party(*p) or f"{p[0]}/{p[1]}" for p in parties
                      if self._acked_one(v, p, need_active) is None]

    def _acked_one(self, v: int, p: tuple[str, str], need_active: bool) -> float | None:
        """None unless party ``p`` acknowledged ``v``; else its switch time (0.0 when staged only)."""
        want = self.st["rollouts"].get(v, {}).get("sha256", {}).get(self._party(*p) or "")
        with self._lock:
            s = self.statuses.get(p)
        if s is None or want is None:
            return None
        if s["version"] == v and s.get("active_sha") == want:
            return s.get("switched_at") or 0.0
        if not need_active and s.get("staged") == v and s.get("staged_sha") == want:
            return 0.0
        return None

    def fail_rollout(self, v: int, reason: str, missing: list[str], now: float | None = None) -> None:
        """Give version ``v`` up: nothing was committed, so every party stays on its version."""
        r = self.st["rollouts"][v]
        r["failed"] = {"at": time.time() if now is None else now, "reason": reason, "unacknowledged": list(missing)}
        log.error("rollout of version %d failed: %s (unacknowledged: %s)", v, reason, ", ".join(missing) or "-")
        self.set_state("failed", error=f"rollout v{v}: {reason}; unacknowledged: {', '.join(missing) or '-'}")
        self._next_teacher = None
        self.close_round("failed", error=f"rollout: {reason}")

    def rollout_step(self, parties: list[tuple[str, str]], *, margin_s: float, ack_timeout_s: float,
                     phase_since: float, now: float | None = None) -> str | None:
        """One step of the rollout (``parties``: the server and devices that are up).

        ``rolling_out``: once every party acknowledged the staged bundle (and the adapter has a
        frame clock), commit (returns ``"committed"``; the caller publishes the commit); when
        ``ack_timeout_s`` passed since ``phase_since`` first, the rollout fails cleanly
        (``"failed"``: nothing was committed, every party stays on its version; the missing
        parties are recorded). ``committing``: once every party reports the new version
        active, ``"finished"``; after the timeout it is finished anyway, the parties that never
        confirmed recorded as ``unconfirmed`` (``"finished_unconfirmed"``: the signed commit is
        out, so they switch when they get it). Otherwise None."""
        now = time.time() if now is None else now
        v = self.st["published"]
        if self.state == "rolling_out":
            ok, _ = self.acknowledged(v, parties, need_active=False)
            frame = self.switch_frame(margin_s, now) if ok else None
            if frame is not None:
                self.st["rollouts"][v]["acked_at"] = now
                self.commit(v, frame)
                log.info("version %d committed at frame %d", v, frame)
                return "committed"
            if now - phase_since > ack_timeout_s:
                missing = self.unacknowledged(v, parties, need_active=False)
                reason = (f"not acknowledged within {ack_timeout_s:g} s" if missing or not ok
                          else f"no frame clock within {ack_timeout_s:g} s")
                self.fail_rollout(v, reason, missing, now)
                return "failed"
        elif self.state == "committing":
            ok, switched_at = self.acknowledged(v, parties, need_active=True)
            if ok:
                self.finish(v, switched_at or now)
                log.info("version %d live everywhere, %.2f s after training", v, self.st["rollouts"][v]["redeploy_seconds"])
                return "finished"
            if now - phase_since > ack_timeout_s:
                missing = self.unacknowledged(v, parties, need_active=True)
                log.warning("version %d: no switch confirmed within %g s by %s", v, ack_timeout_s, ", ".join(missing))
                self.finish(v, now, unconfirmed=missing)
                return "finished_unconfirmed"
        return None

    def close(self) -> None:
        self.store.close()

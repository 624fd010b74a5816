"""The edge server, without any networking (the process main wires it to Zenoh).

* **Alignment.** Views are grouped by frame id. A frame is decoded as soon as every device
  that is up (liveliness) has delivered its view, or when its deadline (``deadline_s`` after
  its first view arrived) passes: then the missing views are zeroed and the frame is flagged
  incomplete, never dropped. A view is *late* (counted in ``late_views``, not decoded) only if
  its frame was decoded already, or lies below the smallest decoded frame the server still
  remembers (the last 65,536) and below every frame it has forgotten: so one early decoded
  frame (a forged frame id ahead of the stream, say) never makes the honest frames late.
* **Plausible frames.** A frame id is accepted only within ``frame_window_s`` seconds of the
  shared frame clock's present frame (:class:`~edge_emulator.emulator.clock.FrameWindow`); any
  other is refused as ``implausible_frame``, so a forged far-future (or far-past) frame id can
  neither open a slot nor make honest views late. The clock is given (``clock``) or adopted
  from the devices' status messages once a strict majority agree (:meth:`ServerCore.on_device_status`);
  until then views are refused as ``no_clock`` when ``require_clock`` (the server process) or
  accepted unchecked (in-process use without a clock).
* **Versions.** A frame's version comes from the committed rollout schedule (frames before the
  switch frame: the old version; from it on: the new one). A frame is decoded only with the
  decoder of its version; a view made by another encoder version is zeroed (the frame counts as
  mismatched), never decoded across versions. Old decoders are kept until no open frame needs
  them.
* **SNR.** Each device's link SNR is estimated from the frame's received pilot symbols
  (``pilots``, :mod:`edge_emulator.channels.pilots`): ``P_rx = 1 + N0_hat`` and
  ``SNR_est = -10 log10(P_rx - 1)``. ``P_rx`` is a trimmed mean of the per-view values over a
  sliding window (robust to outliers), the estimate clamped into ``[min_snr_db, max_snr_db]``
  (-20 .. 40 dB); a view whose value no link within that range can produce (beyond 4 x (1 +
  10^2)) is left out of the estimate and counted (``snr_outliers``); one with malformed pilots
  is refused (``bad_pilots``). A view without pilots (an older device): on an analog link its
  received power per sample (the compressor sends unit average power, ``E|z_hat|^2 = 1 +
  sigma^2``), on a digital one nothing (its output is demodulated and de-quantised: its power
  says nothing about the noise). The pilots are what makes a good link measurable: the power's
  cross term ``2 <z, n> / a_out`` has a standard deviation of ``2 sigma / sqrt(a_out)``, larger
  than ``sigma^2`` itself above ``10 log10(a_out / 4)`` dB (11 dB at ``a_out = 51``), while the
  pilots' relative error is ``1 / sqrt(n)`` at any SNR.
* **Health.** Label-free signals of the predictions of the current version over a sliding
  window (:mod:`.health`): mean confidence, entropy, the share above the KD mask threshold and a
  feature MMD against the version's reference (captured from its first window), in ``status()``
  (``info.health``) and on ``server/snr``.
* **CR per version.** A version may carry another compressed size ``a_out`` (a round with a
  larger CR: its decoder bundle's signed meta names it, ``transport.weights.meta_a_out``); a
  view must have its own version's ``a_out`` floats (``wrong_shape`` otherwise).
* **Refusals** (counted by reason in ``rejects``): undecodable envelopes, ``too_large`` (a
  ``features`` payload beyond ``a_in`` float32, the largest ``a_out`` of any version, and its
  fields, refused before it is copied), ``unknown_device``,
  ``device_mismatch`` (key and envelope disagree), ``wrong_shape``, ``non_finite``,
  ``unknown_version``, ``duplicate_view``, ``implausible_frame``, ``no_clock``; for device
  status messages ``status_mismatch`` (payload and key disagree) and ``implausible_clock``.

The decoder runs in numpy (Linear -> ReLU -> Linear, the same arithmetic as ``Decoder``) and
frames are decoded in batches per version, so the server's CPU per frame stays small.
"""

from __future__ import annotations

import heapq
import logging
import math
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import SystemConfig
from ..emulator.clock import ClockVote, FrameWindow
from ..emulator.stages import SERVER_STAGES, StageTimes
from ..emulator.common import FrameClock
from ..emulator.versioning import VersionManager
from ..transport import WireError, decode
from ..transport.fastwire import FeaturesDecoder
from ..transport.weights import meta_a_out
from ..channels.pilots import pilot_noise_power
from .health import KD_EPSILON, HealthMonitor

log = logging.getLogger(__name__)

DECODER_PREFIX = "decoder."


def decoder_arrays(state: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(W1^T, b1, W2^T, b2) float32 from a decoder state dict (``net.0.*``, ``net.2.*``)."""
    def g(name: str) -> np.ndarray:
        return state[name].detach().cpu().float().numpy()

    return (np.ascontiguousarray(g("net.0.weight").T), g("net.0.bias"),
            np.ascontiguousarray(g("net.2.weight").T), g("net.2.bias"))


class Slot:
    """One open frame: the K views so far, as a bit mask of the devices that delivered."""

    __slots__ = ("frame", "z", "mask", "versions", "v0", "mixed", "t_first", "t_last", "t_capture", "transport", "label",
                 "n")

    def __init__(self, frame: int, K: int, a_out: int, t_first: float) -> None:
        self.frame, self.t_first, self.t_last = frame, t_first, t_first
        self.z = np.zeros((K, a_out), np.float32)
        self.mask = 0  # bit k: device k's view is here
        self.versions: list = [None] * K
        self.v0: int | None = None  # the version of the first view; ``mixed`` once another arrives
        self.mixed = False
        self.t_capture = math.inf
        self.transport = 0.0
        self.label: int | None = None
        self.n = 0

    def has(self, k: int) -> bool:
        return bool(self.mask >> k & 1)


@dataclass
class SnrEstimator:
    num_devices: int
    window: int = 128
    trim: float = 0.1
    max_snr_db: float = 40.0
    min_snr_db: float = -20.0
    _p: list = field(default_factory=list)
    outliers: int = 0

    def __post_init__(self) -> None:
        self._p = [deque(maxlen=self.window) for _ in range(self.num_devices)]
        # a unit-power signal at min_snr_db receives 1 + 10^(-min/10); four times that is no channel
        self.max_power = 4.0 * (1.0 + 10 ** (-self.min_snr_db / 10))

    def add(self, k: int, p_rx: float) -> bool:
        """File one view's received power; False (an outlier, counted, not used) when no link
        within ``min_snr_db`` could produce it, or it is not finite."""
        if not (math.isfinite(p_rx) and 0.0 <= p_rx <= self.max_power):
            self.outliers += 1
            return False
        self._p[k].append(p_rx)
        return True

    def estimate(self, k: int) -> float | None:
        w = self._p[k]
        if len(w) < 4:
            return None
        a = np.sort(np.fromiter(w, dtype=np.float64))
        cut = int(len(a) * self.trim)
        p = float(a[cut:len(a) - cut].mean()) if len(a) - 2 * cut > 0 else float(a.mean())
        excess = p - 1.0
        if excess <= 10 ** (-self.max_snr_db / 10):
            return self.max_snr_db
        return float(min(self.max_snr_db, max(self.min_snr_db, -10.0 * math.log10(excess))))

    def all(self) -> list[float | None]:
        return [self.estimate(k) for k in range(self.num_devices)]

    def counts(self) -> list[int]:
        """How many views each link's estimate is over now (at most ``window``)."""
        return [len(w) for w in self._p]


class ServerCore:
    def __init__(self, cfg: SystemConfig, decoder_state: dict, *, key: bytes, rejects, deadline_s: float = 0.5,
                 snr_window: int = 128, max_open: int = 4096, clock: FrameClock | None = None,
                 frame_window_s: float = 30.0, require_clock: bool = False, system_id: str | None = None,
                 base: str | None = None, state_path=None, health_window: int = 64,
                 epsilon: float = KD_EPSILON) -> None:
        self.cfg = cfg
        self.K, self.a_out, self.C = cfg.num_devices, cfg.a_out, cfg.num_classes
        self.a_in = cfg.feature_dim
        self.deadline_s = float(deadline_s)
        # z (at most a_in float32: CR <= 1, whatever a version's a_out) + the other fields, checked before copying
        self.max_features_bytes = 4 * max(self.a_out, self.a_in) + 2048
        self.rejects = rejects
        self.max_open = int(max_open)
        self.frame_window_s = float(frame_window_s)
        self.require_clock = bool(require_clock)
        self.window: FrameWindow | None = FrameWindow(clock, frame_window_s) if clock is not None else None
        self.clock_given = clock is not None
        self.clock_vote = ClockVote(self.K)
        state = {n: t.detach().clone() for n, t in decoder_state.items()}
        # bound to its deployment (system id, base checkpoint digest) when given one
        shapes = {n: tuple(t.shape) for n, t in state.items()}
        self.vm = VersionManager("server", key, shapes, rejects,
                                 initial_state=state, system=system_id, base=base if system_id is not None else None,
                                 state_path=state_path, shapes_for=lambda meta: self._decoder_shapes(shapes, meta),
                                 max_shapes=self._decoder_shapes(shapes, {"a_out": max(self.a_out, self.a_in)}))
        self._a_out: dict[int, int] = {0: self.a_out}  # version -> its a_out (from its decoder)
        self.health = HealthMonitor(health_window, epsilon, num_links=self.K)
        self._np: dict[int, tuple] = {}
        self.snr = SnrEstimator(self.K, snr_window)
        self.digital = cfg.channel == "digital"
        self._cond = threading.Condition()
        self._decode_lock = threading.Lock()  # decode runs on the views' threads and the main loop
        self.stages = StageTimes(SERVER_STAGES)  # transport (publish -> receive), server (last view -> decoded)
        self.open: "OrderedDict[int, Slot]" = OrderedDict()
        self.ready: deque[int] = deque()
        self.alive: set[int] = set()
        self._all = (1 << self.K) - 1
        self._expect = self._all  # bit mask of the devices a frame waits for
        self._wire = FeaturesDecoder(None, max_bytes=self.max_features_bytes)  # the length: per version (_check)
        self._done: OrderedDict[int, None] = OrderedDict()  # recently decoded frames (bounded)
        self._done_cap = 65536
        self._done_heap: list[int] = []  # min-heap over _done (lazy deletion): the smallest done frame
        self._forgotten: int | None = None  # the largest frame evicted from _done
        self.max_frame: int | None = None
        self.counters = {"views": 0, "decoded": 0, "incomplete": 0, "mismatched": 0, "late_views": 0,
                         "snr_outliers": 0}
        self.last_decoded: int | None = None

    # -- liveliness --------------------------------------------------------------------------
    def set_alive(self, k: int, up: bool) -> None:
        if not 0 <= k < self.K:  # an invented device id: nothing to wait for
            return
        with self._cond:
            (self.alive.add if up else self.alive.discard)(k)
            self._expect = sum(1 << j for j in self.alive) if self.alive else self._all
            # frames that were only waiting for a device that just went down are complete now
            for f, s in self.open.items():
                if f not in self.ready and self._complete(s):
                    self.ready.append(f)
            self._cond.notify()

    def _complete(self, s: Slot) -> bool:
        """Every device that is up (all K while no liveliness is known) has delivered."""
        return s.n > 0 and s.mask & self._expect == self._expect

    # -- the frame clock ---------------------------------------------------------------------
    def on_device_status(self, payload: Any, key_device: int) -> None:
        """A device's status message (on ``status/device/<k>``): its clock's vote, unless the
        server was given a clock."""
        msg = decode(payload, "status")
        if msg["role"] != "device" or msg["id"] != str(key_device):
            raise WireError("status_mismatch", f"status of {msg['role']}/{msg['id']} on device {key_device}'s key")
        if self.clock_given:
            return
        self.clock_vote.report(key_device, msg.get("fps"), msg.get("t0"))
        c = self.clock_vote.clock()
        with self._cond:
            if c is not None and (self.window is None or self.window.clock != c):
                log.info("frame clock from the devices: fps %g, t0 %.3f", c.fps, c.t0)
                self.window = FrameWindow(c, self.frame_window_s)

    def _smallest_done(self) -> int | None:
        h = self._done_heap
        while h and h[0] not in self._done:
            heapq.heappop(h)
        return h[0] if h else None

    # -- views -------------------------------------------------------------------------------
    def on_features(self, payload: Any, key_device: int | None = None, t_recv: float | None = None) -> bool:
        """Validate one ``features`` envelope and file it; raises WireError on refusal.

        True when this view completed its frame: the frame waits in ``ready`` for
        :meth:`take_ready` (the caller decodes it on its own thread, at once) or :meth:`collect`.
        No other thread is woken: a wake-up per frame cost more CPU than the whole decode."""
        m, power = self._check(payload, key_device)
        with self._cond:
            return self._file_locked(m, power, time.time() if t_recv is None else t_recv)

    def on_features_many(self, items) -> int:
        """File a burst of views, ``(payload, key_device, t_recv)`` each, under one lock; every
        refusal is counted in ``rejects`` by reason (the first of each logged). Returns how many
        frames the burst completed (they wait in ``ready``)."""
        checked = []
        for payload, key_device, t_recv in items:
            try:
                checked.append((*self._check(payload, key_device), t_recv))
            except WireError as e:
                self._refused(e)
        done = 0
        with self._cond:
            for m, power, t_recv in checked:
                try:
                    done += self._file_locked(m, power, t_recv)
                except WireError as e:
                    self._refused(e)
        return done

    def _refused(self, e: WireError) -> None:
        if self.rejects.inc(e.reason) == 1:
            log.warning("features refused (%s): %s", e.reason, e)

    def _check(self, payload: Any, key_device: int | None):
        """The checks that need no lock: (message, received power) or WireError."""
        m = self._wire.decode(payload)
        k, z = m.device, m.z
        if not 0 <= k < self.K:
            raise WireError("unknown_device", f"device {k} is not one of the {self.K} devices")
        if key_device is not None and key_device != k:
            raise WireError("device_mismatch", f"features of device {k} on device {key_device}'s key")
        power = float(np.dot(z, z))  # one pass: the received power, and NaN / inf anywhere in z
        if not (math.isfinite(power) and math.isfinite(m.t_capture) and math.isfinite(m.t_send)):
            raise WireError("non_finite", "z or a timestamp is NaN / inf")
        if m.frame < 0:
            raise WireError("implausible_frame", f"negative frame id {m.frame}")
        if not self.vm.known(m.version):
            raise WireError("unknown_version", f"model version {m.version} is unknown here")
        a = self.a_out_of(m.version)
        if len(z) != a:
            raise WireError("wrong_shape", f"z has shape [{len(z)}], expected [{a}] (version {m.version})")
        if m.pilots is None:  # (an older device) analog: per sample 1 + the noise power; digital: none
            return m, (None if self.digital else power / a)
        try:
            return m, 1.0 + pilot_noise_power(m.pilots)
        except ValueError as exc:
            raise WireError("bad_pilots", str(exc)) from None

    def _decoder_shapes(self, base: dict, meta: dict) -> dict:
        """The decoder's tensor shapes for the ``a_out`` a bundle's signed meta names (ValueError
        for a size no version may have)."""
        a = meta_a_out(meta, self.a_out, max(self.a_out, self.a_in))
        out = dict(base)
        out["net.0.weight"] = (base["net.0.weight"][0], self.K * a)
        return out

    def a_out_of(self, version: int) -> int:
        """The compressed size of ``version`` (its decoder's input / K); the base's when unknown."""
        a = self._a_out.get(version)
        if a is None:
            st = self.vm.state_of(version)
            a = self.a_out if st is None else int(st["net.0.weight"].shape[1]) // self.K
            if st is not None:
                self._a_out[version] = a
        return a

    def _file_locked(self, m, power: float, t_recv: float) -> bool:
        """File a checked view (the lock held); True when it completed its frame."""
        frame, k = m.frame, m.device
        if self.window is not None:
            self.window.check(frame, t_recv)
        elif self.require_clock:
            raise WireError("no_clock", "no frame clock yet (no --fps/--t0, no majority of device statuses)")
        if self._is_late(frame):
            self.counters["late_views"] += 1
            return False
        s = self.open.get(frame)
        if s is None:
            s = self._open_slot(frame, t_recv)
        elif s.mask >> k & 1:
            raise WireError("duplicate_view", f"frame {frame} already has device {k}'s view")
        self._file(s, k, m, t_recv)
        if power is not None and not self.snr.add(k, power):
            self.counters["snr_outliers"] += 1
        if s.n > 0 and s.mask & self._expect == self._expect:  # _complete, inline: every view that is due
            self.ready.append(frame)
            return True
        return False

    def _is_late(self, frame: int) -> bool:
        """The frame was decoded, or lies below every frame the server still remembers."""
        if frame in self._done:
            return True
        if self._forgotten is None or frame > self._forgotten:
            return False
        lo = self._smallest_done()
        return lo is None or frame < lo

    def _open_slot(self, frame: int, t_recv: float) -> Slot:
        s = self.open[frame] = Slot(frame, self.K, self.a_out_of(self.vm.version_for(frame)), t_recv)
        if len(self.open) > self.max_open:  # bounded: the oldest goes out incomplete
            oldest = next(iter(self.open))
            if oldest not in self.ready:
                self.ready.append(oldest)
        return s

    def _file(self, s: Slot, k: int, m, t_recv: float) -> None:
        n = len(m.z)
        if n > s.z.shape[1]:  # a view of a version with a larger a_out than the slot was opened for
            s.z = np.pad(s.z, ((0, 0), (0, n - s.z.shape[1])))
        s.z[k, :n] = m.z
        s.z[k, n:] = 0.0
        s.mask |= 1 << k
        s.versions[k] = m.version
        if s.v0 is None:
            s.v0 = m.version
        elif m.version != s.v0:
            s.mixed = True
        s.n += 1
        s.t_last = t_recv
        if m.t_capture < s.t_capture:
            s.t_capture = m.t_capture
        if t_recv - m.t_send > s.transport:
            s.transport = t_recv - m.t_send
        if m.label is not None and s.label is None:
            s.label = m.label
        self.counters["views"] += 1
        if self.max_frame is None or m.frame > self.max_frame:
            self.max_frame = m.frame

    # -- decoding ----------------------------------------------------------------------------
    def next_deadline(self) -> float | None:
        with self._cond:
            for f, s in self.open.items():
                return s.t_first + self.deadline_s
        return None

    def collect(self, timeout: float = 0.05, now: float | None = None) -> list[Slot]:
        """Wait up to ``timeout`` (or the next deadline) for frames to decode; return them: the
        ready ones and those whose deadline passed (incomplete)."""
        with self._cond:
            if not self.ready:
                nd = None
                for s in self.open.values():
                    nd = s.t_first + self.deadline_s
                    break
                wait = timeout if nd is None else max(0.0, min(timeout, nd - time.time()))
                if wait > 0:
                    self._cond.wait(wait)
            now = time.time() if now is None else now
            frames = self._pop_ready()
            seen = set(frames)
            for f, s in self.open.items():  # insertion order ~ arrival order
                if s.t_first + self.deadline_s > now:
                    break
                if f not in seen:
                    seen.add(f)
                    frames.append(f)
            return self._take(frames)

    def take_ready(self) -> list[Slot]:
        """The frames that are complete now (no waiting)."""
        with self._cond:
            return self._take(self._pop_ready())

    def _pop_ready(self) -> list[int]:
        frames, seen = [], set()
        while self.ready:
            f = self.ready.popleft()
            if f in self.open and f not in seen:
                seen.add(f)
                frames.append(f)
        return frames

    def _take(self, frames: list[int]) -> list[Slot]:
        """Close ``frames`` (under the lock): out of ``open``, into the bounded done set."""
        slots = [self.open.pop(f) for f in frames]
        for s in slots:
            self._done[s.frame] = None
            heapq.heappush(self._done_heap, s.frame)
        while len(self._done) > self._done_cap:
            f_old, _ = self._done.popitem(last=False)
            self._forgotten = f_old if self._forgotten is None else max(self._forgotten, f_old)
        if len(self._done_heap) > 2 * self._done_cap:  # drop the stale entries of evicted frames
            self._done_heap = list(self._done)
            heapq.heapify(self._done_heap)
        if slots:
            oldest_open = min(self.open) if self.open else None
            self.vm.prune(min(oldest_open, min(s.frame for s in slots)) if oldest_open is not None
                          else max(s.frame for s in slots) + 1)
        return slots

    def _decoder(self, version: int):
        d = self._np.get(version)
        if d is None:
            state = self.vm.state_of(version)
            if state is None:
                return None
            d = self._np[version] = decoder_arrays(state)
            for v in [v for v in self._np if not self.vm.known(v)]:
                del self._np[v]
        return d

    def decode(self, slots: list[Slot], now: float | None = None) -> list[dict[str, Any]]:
        """Decode frames (each with the decoder of its own version, one matrix product per
        version for all of them); prediction dicts in frame order. Thread-safe."""
        if not slots:
            return []
        with self._decode_lock:
            by_version: dict[int, list[Slot]] = {}
            for s in slots:
                by_version.setdefault(self.vm.version_for(s.frame), []).append(s)
            out = []
            for v, group in by_version.items():
                out += self._decode_group(v, group, now)
            out.sort(key=lambda r: r["frame"])
            return out

    def _decode_group(self, v: int, group: list[Slot], now: float | None) -> list[dict[str, Any]]:
        dec = self._decoder(v)
        if dec is None:  # cannot happen while prune keeps open frames' versions; count, do not guess
            self.rejects.inc("no_decoder", len(group))
            log.error("no decoder for version %d (%d frames)", v, len(group))
            return []
        w1, b1, w2, b2 = dec
        a = w1.shape[0] // self.K  # this version's a_out
        if all(s.z.shape[1] == a for s in group):
            z = group[0].z.reshape(1, -1) if len(group) == 1 else np.stack([s.z for s in group]).reshape(len(group), -1)
        else:  # slots opened for another version's size (around a switch of CR): cut or pad to this one
            z = np.stack([np.pad(s.z[:, :a], ((0, 0), (0, max(0, a - s.z.shape[1])))) for s in group]).reshape(len(group), -1)
        mism = [bool((s.mixed or s.v0 != v) and self._zero_other_versions(s, z[i].reshape(self.K, -1), v))
                for i, s in enumerate(group)]
        h = z @ w1
        h += b1
        np.maximum(h, 0.0, out=h)
        logits = h @ w2
        logits += b2
        logits -= logits.max(1, keepdims=True)
        p = np.exp(logits, out=logits)
        p /= p.sum(1, keepdims=True)
        t_dec = time.time() if now is None else now
        whole = [i for i, s in enumerate(group) if s.mask == self._all]  # complete, nothing zeroed
        if whole:
            self.health.add(v, p[whole], z[whole])
        out = []
        for s in group:
            self.stages.add("transport", s.transport)
            self.stages.add("server", t_dec - s.t_last)
        for i, s in enumerate(group):
            missing = [] if s.mask == self._all else [k for k in range(self.K) if not s.mask >> k & 1]
            out.append({"frame": s.frame, "version": v, "pred": int(p[i].argmax()), "probs": p[i],
                        "complete": not missing, "missing": missing,
                        "latency_ms": (t_dec - s.t_capture) * 1000.0 if math.isfinite(s.t_capture) else 0.0,
                        "t_decision": t_dec, "label": s.label, "transport_ms": s.transport * 1000.0,
                        "mismatched": mism[i]})
        c = self.counters
        c["decoded"] += len(group)
        c["incomplete"] += sum(1 for r in out if not r["complete"])
        c["mismatched"] += sum(mism)
        top = max(s.frame for s in group)
        self.last_decoded = top if self.last_decoded is None else max(self.last_decoded, top)
        self.vm.advance(top)
        return out

    def _zero_other_versions(self, s: Slot, z: np.ndarray, v: int) -> bool:
        """Zero the views of ``s`` made by another encoder version than ``v`` (never decoded
        with this decoder); True when there was one."""
        hit = False
        for k in range(self.K):
            if s.mask >> k & 1 and s.versions[k] != v:
                z[k] = 0.0
                s.mask &= ~(1 << k)
                hit = True
        return hit

    def drain(self) -> list[dict[str, Any]]:
        """Decode every open frame now (shutdown)."""
        with self._cond:
            slots = [self.open.pop(f) for f in list(self.open)]
            self.ready.clear()
        return self.decode(slots)

    def snr_views(self) -> list[int]:
        with self._cond:
            return self.snr.counts()

    def snr_estimates(self) -> list[float | None]:
        with self._cond:
            return self.snr.all()

    def status(self) -> dict[str, Any]:
        s = self.vm.status()
        health = self.health.snapshot()  # (its own lock: the MMD is not computed under the views' lock)
        with self._cond:
            s.update(frame=self.last_decoded, counters=dict(self.counters, open=len(self.open)))
            s["info"] = {"alive": sorted(self.alive), "snr_db": self.snr.all(),
                         "a_out": self.a_out_of(self.vm.active), "health": health,
                         "transport_ms": self.stages.summary().get("transport"),
                         "clock": None if self.window is None else
                         {"fps": self.window.clock.fps, "t0": self.window.clock.t0, "window_s": self.window.window_s,
                          "from": "config" if self.clock_given else "devices"}}
        return s

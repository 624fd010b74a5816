"""Drift detection: the adaptation service notices by itself that a link or the domain moved.

Two detectors, each a state machine of :class:`DriftState` (:class:`HoldDetector`)::

    STABLE --signal beyond its threshold--> SUSPECT --beyond for hold_s (and settled)--> DRIFTED
    SUSPECT --back within for release_s--> STABLE;  DRIFTED stays until reset (the next round's reference)

(``release_s``: a debounce, so one report of a borderline signal does not restart the hold; 0 for
the channel, whose estimates are smooth, ``domain_release_s`` = 5 s for the domain's votes.)

Both are label-free: no target label is read, every threshold is set from the variability of
the signals in the *reference* of the version that is live (the rules below; docs/adapter.md).

**Channel** (:class:`ChannelDetector`, fed with ``server/snr``): per link k the reference
``ref_k`` is the SNR the live version was trained at on link k (the committed round's inputs),
or, where that is unknown, the median of the first ``calib`` estimates after a reset; ``sd_k`` is
the standard deviation of those ``calib`` estimates (no link is judged before they are in). Link k is beyond when
``|est_k - ref_k| > thr_k = max(threshold_db, z * sd_k)``. It drifts once some link has been
beyond for ``hold_s`` seconds *and* its last ``settle`` estimates lie within ``settle_db`` of each
other (the server's sliding window has turned over to the new level, so the round trains at the
SNR the link is at, not at a value on the way). Estimates and references are judged capped at
``ceiling_db`` (10 dB): the paper's accuracy curves (Sec. IV-C) are flat above -5 dB, so a move
between two levels above 10 dB is not a drift worth a round; and a device without pilots is
estimated from its received power, whose estimate ``-10 log10(P_rx - 1)`` rests on a small
difference of powers there (at 20 dB a 1 % error of the received power is 2 dB: a good link's
noisy estimate would otherwise start rounds; with pilots the error is about 0.5 dB at any SNR). ``threshold_db`` = 3 dB (a factor 2 in noise
power) is a design choice, not from the paper (its accuracy-against-SNR curves, Sec. IV-C, change
little above -5 dB and steeply below -10 dB).

**Domain** (:class:`DomainDetector`): two kinds of evidence.

* *The cameras' features* (:class:`FeatureMonitor`, in the adaptation service, which keeps
  collecting the devices' offers: the un-compressed backbone features, no label). The newest
  ``feature_window`` (64) complete frames against the **samples the live version was trained on**
  (its round's target features, at most ``max_ref`` of them): a kernel two-sample test with one
  Gaussian kernel per camera (:func:`edge_emulator.twosample.permutation_test`, 200
  permutations), beyond when its p-value is below ``feature_alpha`` (0.01). The features are taken
  before the compressor and the link, so no SNR moves them; and the reference is what the model
  learned from, so a stream that changed *while* a round trained is seen as soon as its version is
  live. A model that is confidently wrong on the new domain cannot hide it: in the drift
  scenario's second run (docs/results/) the model was *more* confident on cartoon than on its
  art_painting reference, and no prediction signal moved.
* *The predictions* (the server's health, :mod:`edge_emulator.server.health`): confidence and
  kept share (a drop is bad), entropy (a rise is bad), the live window against the version's
  reference window (n_ref frames, n frames): beyond when the difference of the means exceeds
  ``z * sqrt(sd_ref^2 / n_ref + sd^2 / n)`` (a two-sample z-test at z sigma).

The domain is beyond when the feature test is, or when at least ``min_votes`` (2) of the three
prediction signals are (one noisy signal is not enough: a design choice), for ``hold_s``. The
feature test is judged whenever no domain round is open or pending. The prediction signals only
while the window and the reference are full and of the live version, while no round is open or
pending (the adapter's ``_domain_may_judge``), and while the channel detector is STABLE: a fading
link also lowers the confidence, and the channel round comes first (its version's fresh reference
then judges the predictions again).
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass
from enum import Enum
from typing import Any, Sequence

import numpy as np

from ..twosample import median_bandwidth, permutation_test


class DriftState(str, Enum):
    STABLE = "stable"
    SUSPECT = "suspect"
    DRIFTED = "drifted"


class HoldDetector:
    """One signal's state machine (module docstring): ``update(beyond, t)`` per report."""

    def __init__(self, hold_s: float, release_s: float = 0.0) -> None:
        if not (hold_s >= 0 and release_s >= 0):
            raise ValueError(f"hold and release times must be >= 0 s, got {hold_s}, {release_s}")
        self.hold_s, self.release_s = float(hold_s), float(release_s)
        self.state = DriftState.STABLE
        self.since: float | None = None  # when it went SUSPECT
        self.within_since: float | None = None  # SUSPECT, but back within since then

    def update(self, beyond: bool, t: float, settled: bool = True) -> DriftState:
        if self.state is DriftState.DRIFTED:
            return self.state
        if not beyond:
            if self.state is DriftState.SUSPECT and self.release_s > 0:
                self.within_since = t if self.within_since is None else self.within_since
                if t - self.within_since < self.release_s:
                    return self.state  # (no DRIFTED while within)
            self.state, self.since, self.within_since = DriftState.STABLE, None, None
            return self.state
        self.within_since = None
        if self.state is DriftState.STABLE:
            self.state, self.since = DriftState.SUSPECT, t
        if self.state is DriftState.SUSPECT and t - self.since >= self.hold_s and settled:
            self.state = DriftState.DRIFTED
        return self.state

    def reset(self) -> None:
        self.state, self.since, self.within_since = DriftState.STABLE, None, None


@dataclass
class DriftConfig:
    """The detectors' settings (``edge-emu adapter --drift-*``); ``enabled=False``: one round only."""

    enabled: bool = True
    snr_threshold_db: float = 3.0
    snr_hold_s: float = 8.0
    snr_calib: int = 5  # estimates (one a second) that set a link's reference after a reset
    snr_settle: int = 3
    snr_settle_db: float = 1.0
    snr_ceiling_db: float = 10.0  # SNRs are judged capped here (module docstring)
    z: float = 4.0
    domain_hold_s: float = 10.0
    domain_release_s: float = 5.0
    min_votes: int = 2  # of the three prediction signals (the feature test votes alone)
    feature_alpha: float = 0.01  # the feature test's level (its p-value below it: beyond)
    keep_samples: int = 1024  # the continuous collection keeps the newest this many samples
    refresh_growth: float = 4.0  # a data round once the store holds this many times the live version's samples (0: off)

    def validate(self) -> None:
        from ..config import ConfigError

        if not (self.snr_threshold_db > 0 and self.snr_settle_db > 0 and self.z > 0):
            raise ConfigError("drift thresholds (--drift-snr-db, --drift-z) must be > 0")
        if not (self.snr_hold_s >= 0 and self.domain_hold_s >= 0 and self.domain_release_s >= 0):
            raise ConfigError("drift hold times must be >= 0 s")
        if not 0 < self.feature_alpha < 1:
            raise ConfigError(f"--drift-alpha must be within (0, 1), got {self.feature_alpha}")
        if self.keep_samples < 8:
            raise ConfigError(f"--keep-samples must be >= 8, got {self.keep_samples}")
        if not (self.refresh_growth == 0 or self.refresh_growth > 1):
            raise ConfigError(f"--refresh-growth must be 0 (off) or > 1, got {self.refresh_growth}")
        if self.snr_calib < 2 or self.snr_settle < 1 or not 1 <= self.min_votes <= 3:
            raise ConfigError("drift: calib >= 2 estimates, settle >= 1, 1 <= min votes <= 3")


class ChannelDetector:
    """Per-link SNR drift against the reference of the live version (module docstring)."""

    def __init__(self, num_links: int, cfg: DriftConfig) -> None:
        self.K, self.cfg = int(num_links), cfg
        self.hold = HoldDetector(cfg.snr_hold_s)
        self.reset()

    def reset(self, trained_db: Sequence[float | None] | None = None) -> None:
        """Start again. ``trained_db``: the SNRs the live version was trained at (its round's
        inputs). They become the reference once the calibration estimates are in (which still set
        the threshold from their spread), so a link that drifted *while* the round trained is a
        drift of the new version too; without them the reference is the median of those estimates."""
        self.hold.reset()
        trained = list(trained_db) if trained_db is not None else []
        self._trained: list[float | None] = (trained + [None] * self.K)[:self.K]
        self._calib: list[list[float]] = [[] for _ in range(self.K)]
        self.ref: list[float | None] = [None] * self.K
        self.thr: list[float | None] = [None] * self.K
        self._recent = [deque(maxlen=self.cfg.snr_settle) for _ in range(self.K)]
        self.last: list[float | None] = [None] * self.K

    @property
    def state(self) -> DriftState:
        return self.hold.state

    @property
    def calibrated(self) -> bool:
        return any(r is not None for r in self.ref)

    def update(self, est: Sequence[float], t: float) -> DriftState:
        """One report of the server's estimates (NaN: none for that link)."""
        c = self.cfg
        beyond, settled = False, True
        for k, e in enumerate(est[:self.K]):
            if e is None or not math.isfinite(e):
                continue
            self._recent[k].append(float(e))  # as estimated: what a round trains at
            e = min(float(e), c.snr_ceiling_db)  # as judged
            self.last[k] = e
            if self.ref[k] is None:
                self._calib[k].append(float(e))
                if len(self._calib[k]) >= c.snr_calib:
                    vals = self._calib[k]
                    trained = self._trained[k]
                    self.ref[k] = min(float(trained), c.snr_ceiling_db) if trained is not None and \
                        math.isfinite(trained) else statistics.median(vals)
                    self.thr[k] = max(c.snr_threshold_db, c.z * statistics.stdev(vals))
                continue
            if abs(e - self.ref[k]) > self.thr[k]:
                beyond = True
                r = [min(x, c.snr_ceiling_db) for x in self._recent[k]]
                settled = settled and len(r) == self.cfg.snr_settle and max(r) - min(r) <= c.snr_settle_db
        return self.hold.update(beyond, t, settled)

    def current(self) -> list[float | None]:
        """Per link the median of its last ``settle`` estimates."""
        return [statistics.median(r) if r else None for r in self._recent]

    def round_snrs(self) -> list[float | None]:
        """What a round trains at, per link: a link that moved beyond its threshold, the median of
        its last estimates; one that did not, the SNR the live version was trained at (where
        known: a good link's estimate wanders by several dB, and chasing it would change the
        links that are fine), else its last estimates."""
        cur, moved = self.current(), set(self.drifted_links())
        return [c if k in moved or self._trained[k] is None or not math.isfinite(self._trained[k])
                else float(self._trained[k]) for k, c in enumerate(cur)]

    def drifted_links(self) -> list[int]:
        return [k for k in range(self.K) if self.ref[k] is not None and self.last[k] is not None
                and abs(self.last[k] - self.ref[k]) > self.thr[k]]

    def to_json(self) -> dict[str, Any]:
        return {"state": self.state.value, "ref_db": self.ref, "threshold_db": self.thr, "last_db": self.last}


PREDICTION_SIGNALS = ("confidence", "entropy", "kept")


def health_votes(h: dict[str, Any], z: float) -> dict[str, bool] | None:
    """Which of the three prediction signals are beyond their thresholds (module docstring); None
    while the reference or the window is not full."""
    need = ("n", "ref_n", "window")
    if any(not isinstance(h.get(k), (int, float)) for k in need) or h["n"] < h["window"] or h["ref_n"] < h["window"]:
        return None
    out = {}
    for name, sign in (("confidence", -1.0), ("entropy", 1.0), ("kept", -1.0)):
        x, r = h.get(name), h.get(f"ref_{name}")
        sd, sd_r = h.get(f"{name}_sd") or 0.0, h.get(f"ref_{name}_sd") or 0.0
        if x is None or r is None:
            out[name] = False
            continue
        se = math.sqrt(sd_r ** 2 / h["ref_n"] + sd ** 2 / h["n"])
        out[name] = bool(sign * (x - r) > max(z * se, 1e-9))
    return out


class FeatureMonitor:
    """The cameras' features now against the live version's training samples (module docstring).

    :meth:`set_reference` with the samples the live version learned from (``[n, K, a_in]``; None:
    none known), :meth:`test` with the newest complete frames; returns the test's record or None."""

    def __init__(self, window: int = 64, permutations: int = 200, max_ref: int = 256, seed: int = 0) -> None:
        if window < 8 or permutations < 20 or max_ref < 8:
            raise ValueError("feature test: window >= 8, permutations >= 20, max_ref >= 8")
        self.window, self.permutations, self.max_ref = int(window), int(permutations), int(max_ref)
        self._rng = np.random.default_rng([int(seed), 2012])
        self.ref: np.ndarray | None = None
        self.bandwidths: list[float] | None = None
        self.last: dict[str, Any] | None = None

    def set_reference(self, x: np.ndarray | None) -> None:
        self.last = None
        if x is None or len(x) < 8:
            self.ref, self.bandwidths = None, None
            return
        x = np.asarray(x, np.float64)
        if len(x) > self.max_ref:
            x = x[np.sort(self._rng.choice(len(x), self.max_ref, replace=False))]
        self.ref = x
        self.bandwidths = [median_bandwidth(x[:, k]) for k in range(x.shape[1])]

    def test(self, live: np.ndarray) -> dict[str, Any] | None:
        """``live`` ``[m, K, a_in]``, the newest complete frames (at least ``window``, the last
        ``window`` used): ``{mmd, p, n_ref, n}``; None without a reference or enough frames."""
        if self.ref is None or len(live) < self.window or live.shape[1:] != self.ref.shape[1:]:
            return None
        y = np.asarray(live[-self.window:], np.float64)
        K = self.ref.shape[1]
        mmd, p = permutation_test([self.ref[:, k] for k in range(K)], [y[:, k] for k in range(K)],
                                  permutations=self.permutations, rng=self._rng, bandwidths=self.bandwidths)
        self.last = {"mmd": mmd, "p": p, "n_ref": len(self.ref), "n": len(y)}
        return self.last


class DomainDetector:
    """Domain drift from the cameras' features and the server's health (module docstring).

    Two hold state machines: the feature test's (no debounce: every test of the hold must be
    beyond; consecutive windows overlap, and one test below alpha says little) and the prediction
    signals' (``domain_release_s``: a debounce for a borderline vote). The domain is DRIFTED once
    either is, SUSPECT while either is."""

    def __init__(self, cfg: DriftConfig) -> None:
        self.cfg = cfg
        self.hold = HoldDetector(cfg.domain_hold_s, cfg.domain_release_s)  # the prediction signals
        self.feature_hold = HoldDetector(cfg.domain_hold_s)
        self.votes: dict[str, bool] | None = None  # the prediction signals' (None: not judged)
        self.feature: dict[str, Any] | None = None  # the last feature test judged (with its vote)
        self.version: int | None = None

    @property
    def state(self) -> DriftState:
        states = (self.hold.state, self.feature_hold.state)
        for s in (DriftState.DRIFTED, DriftState.SUSPECT):
            if s in states:
                return s
        return DriftState.STABLE

    def reset(self) -> None:
        self.hold.reset()
        self.feature_hold.reset()
        self.votes = None
        self.feature = None

    def _predictions_beyond(self) -> bool:
        return sum(bool((self.votes or {}).get(s)) for s in PREDICTION_SIGNALS) >= self.cfg.min_votes

    def update(self, health: dict[str, Any], live_version: int, t: float, channel_quiet: bool = True) -> DriftState:
        """A health report of the server; ``channel_quiet``: the predictions may be judged now."""
        v = health.get("version")
        if v is None or int(v) != live_version or not channel_quiet:
            self.votes = None  # another version judged (a switch on its way), or a link is moving
        else:
            self.version = live_version
            self.votes = health_votes(health, self.cfg.z)
        self.hold.update(self._predictions_beyond(), t)
        return self.state

    def update_features(self, result: dict[str, Any] | None, t: float) -> DriftState:
        """A feature test (:class:`FeatureMonitor`; None: not judged now)."""
        self.feature = None if result is None else {**result, "beyond": bool(result["p"] < self.cfg.feature_alpha)}
        self.feature_hold.update(bool(self.feature and self.feature["beyond"]), t)
        return self.state

    def to_json(self) -> dict[str, Any]:
        return {"state": self.state.value, "votes": self.votes, "features": self.feature, "version": self.version}

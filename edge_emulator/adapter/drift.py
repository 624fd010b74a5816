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
SNR the link is at, not at a value on the way). ``threshold_db`` = 3 dB (a factor 2 in noise
power) is a design choice, not from the paper (its accuracy-against-SNR curves, Sec. IV-C, change
little above -5 dB and steeply below -10 dB).

**Domain** (:class:`DomainDetector`, fed with the server's health, :mod:`edge_emulator.server.health`):
four signals of the live window against the version's reference window (n_ref frames, n frames):

* confidence and kept share (a drop is bad), entropy (a rise is bad): beyond when the difference
  of the means exceeds ``z * sqrt(sd_ref^2 / n_ref + sd^2 / n)`` (a two-sample z-test at z sigma);
* the feature MMD^2: beyond when it exceeds ``mmd_null + z * mmd_null_sd``, the split-half null of
  the reference (conservative: halves are smaller than a window).

The domain is beyond when at least ``min_votes`` (2) of the four are (one noisy signal is not
enough: a design choice), for ``hold_s``, judged only while the window and the reference are full
and of the live version, while no round is open or pending (the adapter's
``_domain_may_judge``), and while the channel detector is STABLE: a fading link also lowers the
confidence and moves the received features, and the channel round comes first (its version's
fresh reference then judges the domain again).
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass
from enum import Enum
from typing import Any, Sequence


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
    z: float = 4.0
    domain_hold_s: float = 10.0
    domain_release_s: float = 5.0
    min_votes: int = 2

    def validate(self) -> None:
        from ..config import ConfigError

        if not (self.snr_threshold_db > 0 and self.snr_settle_db > 0 and self.z > 0):
            raise ConfigError("drift thresholds (--drift-snr-db, --drift-z) must be > 0")
        if not (self.snr_hold_s >= 0 and self.domain_hold_s >= 0 and self.domain_release_s >= 0):
            raise ConfigError("drift hold times must be >= 0 s")
        if self.snr_calib < 2 or self.snr_settle < 1 or not 1 <= self.min_votes <= 4:
            raise ConfigError("drift: calib >= 2 estimates, settle >= 1, 1 <= min votes <= 4")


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
            self.last[k] = float(e)
            self._recent[k].append(float(e))
            if self.ref[k] is None:
                self._calib[k].append(float(e))
                if len(self._calib[k]) >= c.snr_calib:
                    vals = self._calib[k]
                    trained = self._trained[k]
                    self.ref[k] = float(trained) if trained is not None and math.isfinite(trained) \
                        else statistics.median(vals)
                    self.thr[k] = max(c.snr_threshold_db, c.z * statistics.stdev(vals))
                continue
            if abs(e - self.ref[k]) > self.thr[k]:
                beyond = True
                r = self._recent[k]
                settled = settled and len(r) == r.maxlen and max(r) - min(r) <= c.snr_settle_db
        return self.hold.update(beyond, t, settled)

    def current(self) -> list[float | None]:
        """Per link the median of its last ``settle`` estimates (what a round trains at)."""
        return [statistics.median(r) if r else None for r in self._recent]

    def drifted_links(self) -> list[int]:
        return [k for k in range(self.K) if self.ref[k] is not None and self.last[k] is not None
                and abs(self.last[k] - self.ref[k]) > self.thr[k]]

    def to_json(self) -> dict[str, Any]:
        return {"state": self.state.value, "ref_db": self.ref, "threshold_db": self.thr, "last_db": self.last}


SIGNALS = ("confidence", "entropy", "kept", "mmd")


def health_votes(h: dict[str, Any], z: float) -> dict[str, bool] | None:
    """Which of the four health signals are beyond their thresholds (module docstring); None while
    the reference or the window is not full."""
    need = ("n", "ref_n", "window", "mmd", "mmd_null", "mmd_null_sd")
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
    out["mmd"] = bool(h["mmd"] > h["mmd_null"] + z * h["mmd_null_sd"])
    return out


class DomainDetector:
    """Domain drift from the server's health of the live version (module docstring)."""

    def __init__(self, cfg: DriftConfig) -> None:
        self.cfg = cfg
        self.hold = HoldDetector(cfg.domain_hold_s, cfg.domain_release_s)
        self.votes: dict[str, bool] | None = None
        self.version: int | None = None

    @property
    def state(self) -> DriftState:
        return self.hold.state

    def reset(self) -> None:
        self.hold.reset()
        self.votes = None

    def update(self, health: dict[str, Any], live_version: int, t: float, channel_quiet: bool = True) -> DriftState:
        v = health.get("version")
        if v is None or int(v) != live_version:  # the server judges another version (a switch on its way)
            self.votes = None
            return self.hold.update(False, t) if self.state is not DriftState.DRIFTED else self.state
        self.version = live_version
        self.votes = health_votes(health, self.cfg.z)
        beyond = bool(channel_quiet and self.votes is not None and sum(self.votes.values()) >= self.cfg.min_votes)
        return self.hold.update(beyond, t)

    def to_json(self) -> dict[str, Any]:
        return {"state": self.state.value, "votes": self.votes, "version": self.version}

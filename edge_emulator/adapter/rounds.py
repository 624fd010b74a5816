"""Adaptation rounds: what triggers one, that they never overlap, what each records; the CR policy.

A *round* is one adaptation and its rollout: it opens when it is started (the initial one when
the first ``adapt_after`` samples are in; a drift round when a detector of :mod:`.drift` says
DRIFTED), and closes when its version is committed, its rollout fails, or its training fails.

:class:`RoundScheduler` keeps the rounds' records (persisted in the adapter's ``state.json``)
and the one pending request: a drift noticed while a round is open is queued, never started
beside it. A second request while one is pending merges into it: a domain request replaces a
pending channel one (the domain round trains at the latest SNRs anyway), a channel request
never replaces a pending domain one. When a round closes, a pending channel request whose SNRs
the closed round already trained at (within the channel threshold) is dropped (``superseded``).

Triggers (:class:`Trigger`): ``initial`` (the first round), ``channel`` (step 2 only: KD at the
new SNRs from the live version's teacher, seconds of work), ``domain`` (full DASEIN on features
collected afresh from the drift on), ``data`` (full DASEIN again once the continuous collection
holds ``refresh_growth`` times the samples the live version's step 1 learned from: the system
keeps learning the place; the adapter's ``refresh_due``).

Priorities: ``domain`` > ``channel`` > ``data``. A request never replaces a pending one of higher
priority, and a ``channel`` or ``domain`` request *preempts* an open ``data`` round that is still
training (it is closed as ``preempted``, the live version stays, and the request runs next): a
refinement never delays the answer to a fading link or a new scene.

:class:`CrPolicy` is the paper's design insight of Sec. IV-C as a policy: "as the SNR drops to a
very low value, e.g., -20 dB, finetuning should be combined with an increased CR", and "increasing
CR at low SNR (e.g., less than -16 dB) can significantly enhance the inference accuracy"; while
"when the target domain has a good channel condition, e.g., SNR > -10 dB, the CR can be
appropriately reduced". A round whose lowest target SNR is below ``boost_below_db`` (-16 dB: the
paper's "less than -16 dB"; the server's estimate floors at -20 dB, so a threshold at -20 would
never be crossed) rolls out ``boost_cr`` (0.25, the paper's larger CR of Figs. "CR = 0.25"); one
whose lowest SNR is above ``restore_above_db`` (-10 dB) goes back to the checkpoint's CR. A change
of CR means a new compressor and decoder shape: the round runs full DASEIN (step 1 from a fresh
initialisation at that CR, then step 2) on the stored target features.

:func:`symbols_per_frame` is the bandwidth a version costs: channel uses per frame over all K
links (analog: ``a_out`` real symbols per link; digital: ``ceil(a_out * q_b / bits_per_symbol)``).
:func:`accuracy_around` scores each round from labeled predictions (the replay's labels: for the
report only, never for a decision).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Any, Iterable, Sequence


class Trigger(str, Enum):
    INITIAL = "initial"
    CHANNEL = "channel"
    DOMAIN = "domain"
    DATA = "data"


PRIORITY = {Trigger.DATA.value: 1, Trigger.CHANNEL.value: 2, Trigger.DOMAIN.value: 3, Trigger.INITIAL.value: 3}


class RoundScheduler:
    """Round records and the one pending request (module docstring). ``rounds`` and ``pending``
    are the persisted lists/dicts (the adapter's ``state.json``), changed in place."""

    def __init__(self, rounds: list[dict], pending: dict | None = None) -> None:
        self.rounds = rounds
        self.pending = pending

    @property
    def open_round(self) -> dict | None:
        r = self.rounds[-1] if self.rounds else None
        return r if r is not None and r.get("outcome") == "running" else None

    def request(self, trigger: Trigger, t: float, reason: str, snr_db: Sequence[float] | None = None) -> str:
        """A detector's request: ``"ready"`` (no round open: the caller starts it with :meth:`take`),
        ``"queued"`` (pending behind the open round) or ``"merged"`` (into the pending request)."""
        req = {"trigger": Trigger(trigger).value, "t": float(t), "reason": reason,
               "snr_db": None if snr_db is None else [float(s) for s in snr_db]}
        if self.pending is not None:
            if PRIORITY[self.pending["trigger"]] > PRIORITY[req["trigger"]]:
                return "merged"
            self.pending = req
            return "merged"
        self.pending = req
        return "queued" if self.open_round is not None else "ready"

    def preempts(self) -> bool:
        """Whether the pending request should stop the open round (a ``data`` round, module docstring)."""
        r, p = self.open_round, self.pending
        return (r is not None and p is not None and r["trigger"] == Trigger.DATA.value
                and PRIORITY[p["trigger"]] > PRIORITY[Trigger.DATA.value])

    def take(self) -> dict | None:
        """The pending request, if no round is open (and it is removed)."""
        if self.open_round is not None or self.pending is None:
            return None
        req, self.pending = self.pending, None
        return req

    def open(self, trigger: Trigger, t: float, reason: str, inputs: dict[str, Any]) -> dict:
        if self.open_round is not None:
            raise RuntimeError(f"round {self.open_round['number']} is still open: rounds never overlap")
        r = {"number": (self.rounds[-1]["number"] + 1) if self.rounds else 1, "trigger": Trigger(trigger).value,
             "reason": reason, "started_at": float(t), "ended_at": None, "outcome": "running", "version": None,
             "inputs": dict(inputs)}
        self.rounds.append(r)
        return r

    def update(self, **fields) -> None:
        r = self.open_round
        if r is not None:
            r.update(fields)

    def close(self, outcome: str, t: float, **fields) -> dict | None:
        r = self.open_round
        if r is None:
            return None
        r.update(fields)
        r["outcome"], r["ended_at"] = outcome, float(t)
        return r

    def drop_superseded(self, snr_db: Sequence[float] | None, threshold_db: float) -> bool:
        """Drop a pending channel request whose SNRs the last round trained at (within the threshold)."""
        p = self.pending
        if p is None or p["trigger"] != Trigger.CHANNEL.value or snr_db is None or p.get("snr_db") is None:
            return False
        if all(abs(a - b) <= threshold_db for a, b in zip(p["snr_db"], snr_db)):
            self.pending = None
            return True
        return False


@dataclass
class CrPolicy:
    """The CR a round rolls out, from its target SNRs (module docstring; ``--cr-boost-*``)."""

    enabled: bool = True
    boost_below_db: float = -16.0
    restore_above_db: float = -10.0
    boost_cr: float = 0.25

    def validate(self) -> None:
        from ..config import ConfigError

        if not 0 < self.boost_cr <= 1:
            raise ConfigError(f"--cr-boost must be in (0, 1], got {self.boost_cr}")
        if not self.boost_below_db < self.restore_above_db:
            raise ConfigError("--cr-boost-below must be below --cr-restore-above (a hysteresis)")

    def choose(self, snr_db: Sequence[float], current_cr: float, base_cr: float) -> float:
        """The CR for a round at ``snr_db`` whose live version runs ``current_cr``."""
        if not self.enabled or not snr_db:
            return current_cr
        lo = min(snr_db)
        if lo < self.boost_below_db and current_cr < self.boost_cr:
            return self.boost_cr
        if lo > self.restore_above_db and current_cr != base_cr:
            return base_cr
        return current_cr


def symbols_per_frame(cfg, a_out: int) -> int:
    """Channel uses per frame over all K links (module docstring)."""
    if getattr(cfg, "channel", "analog") == "digital":
        bps = {"bpsk": 1, "qpsk": 2, "16qam": 4, "64qam": 6}.get(str(getattr(cfg, "modulation", "qpsk")).lower(), 2)
        return int(cfg.num_devices) * math.ceil(a_out * int(getattr(cfg, "bits", 2)) / bps)
    return int(cfg.num_devices) * int(a_out)


def _acc(preds: Iterable[dict]) -> tuple[float | None, int]:
    n = c = 0
    for p in preds:
        if p.get("label") is not None:
            n += 1
            c += int(p["pred"] == p["label"])
    return (c / n if n else None), n


def accuracy_around(rounds: Sequence[dict], predictions: Sequence[dict], window_s: float = 30.0) -> list[dict]:
    """Per round, the labeled accuracy **before** (frames decoded in the ``window_s`` seconds up to
    the round's start, by the version then live) and **after** (frames of the round's version in
    the ``window_s`` seconds from the first one decoded). ``predictions``: dicts with ``version``,
    ``pred``, ``label`` and ``t_decision``. For the report only: no decision reads it."""
    out = []
    for r in rounds:
        t0, v = r.get("started_at"), r.get("version")
        before = [p for p in predictions if t0 is not None and p.get("t_decision") is not None
                  and t0 - window_s <= p["t_decision"] < t0 and (v is None or p["version"] < v)]
        mine = sorted((p for p in predictions if v is not None and p["version"] == v and p.get("t_decision") is not None),
                      key=lambda p: p["t_decision"])
        after = [p for p in mine if p["t_decision"] < mine[0]["t_decision"] + window_s] if mine else []
        (a_b, n_b), (a_a, n_a) = _acc(before), _acc(after)
        out.append({"number": r.get("number"), "trigger": r.get("trigger"), "version": v,
                    "accuracy_before": a_b, "labeled_before": n_b, "accuracy_after": a_a, "labeled_after": n_a,
                    "symbols_per_frame": (r.get("inputs") or {}).get("symbols_per_frame")})
    return out


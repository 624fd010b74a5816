"""The adaptation service's state and its rounds, as the dashboard sees them on the wire.

The adapter publishes ``adapter/status`` (its state, the committed version, progress) twice a
second and ``status/adapter/<id>`` (counters: samples collected and needed; info: the version it
published, its switch frame, redeploy time, error). :class:`RoundTracker` turns that stream into
rounds: a round opens when the adapter starts training and closes when the version it produced
is committed, when it fails, or when the adapter is seen collecting again (restarted mid-round:
``interrupted``). A dashboard that connects late, or an adapter that restarts and re-announces
what it already committed, adds no duplicate round.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import Any

from ..transport import WireError


class AdapterState(str, Enum):
    """What ``adapter/status`` says the adaptation service is doing."""

    IDLE = "idle"
    COLLECTING = "collecting"
    TRAINING = "training"
    ROLLING_OUT = "rolling_out"
    COMMITTING = "committing"
    COMMITTED = "committed"
    FAILED = "failed"

    @classmethod
    def parse(cls, text: object) -> "AdapterState":
        """The state named ``text``; ``WireError("unknown_state")`` for anything else."""
        try:
            return cls(text)
        except ValueError:
            raise WireError("unknown_state", f"unknown adapter state {text!r:.40}") from None


#: the states of a round in progress
ACTIVE = (AdapterState.TRAINING, AdapterState.ROLLING_OUT, AdapterState.COMMITTING)


class Outcome(str, Enum):
    """How a round ended (``running`` while it has not)."""

    RUNNING = "running"
    COMMITTED = "committed"
    FAILED = "failed"
    INTERRUPTED = "interrupted"


@dataclass
class Round:
    """One adaptation round: train, roll out, commit (or fail)."""

    number: int
    started_at: float | None  # None: it started before the dashboard saw it
    outcome: Outcome = Outcome.RUNNING
    version: int | None = None  # the version it produced (known once published or committed)
    states: list[tuple[str, float]] = field(default_factory=list)  # (state, unix time entered)
    ended_at: float | None = None
    switch_frame: int | None = None
    redeploy_seconds: float | None = None
    error: str | None = None

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["outcome"] = self.outcome.value
        d["states"] = [{"state": s, "t": t} for s, t in self.states]
        return d


class RoundTracker:
    """The adapter's current state and its rounds (at most ``max_rounds``, the oldest dropped)."""

    def __init__(self, max_rounds: int = 100) -> None:
        self.max_rounds = int(max_rounds)
        self.state: AdapterState | None = None
        self.version = 0  # the committed version
        self.rounds: list[Round] = []

    @property
    def open_round(self) -> Round | None:
        r = self.rounds[-1] if self.rounds else None
        return r if r is not None and r.outcome is Outcome.RUNNING else None

    def _new(self, t: float | None) -> Round:
        r = Round(number=(self.rounds[-1].number + 1) if self.rounds else 1, started_at=t)
        self.rounds.append(r)
        del self.rounds[:-self.max_rounds]
        return r

    @staticmethod
    def _close(r: Round, outcome: Outcome, t: float) -> None:
        r.outcome, r.ended_at = outcome, t

    def observe(self, state: str, version: int, t: float) -> None:
        """One ``adapter/status`` message: ``state``, the committed ``version``, its time."""
        st = AdapterState.parse(state)
        r = self.open_round
        if st in ACTIVE:
            r = r or self._new(t if self.state is not None else None)
        elif st is AdapterState.COMMITTED:
            if r is None and not any(x.version == version and x.outcome is Outcome.COMMITTED for x in self.rounds):
                r = self._new(None)  # committed before we looked
            if r is not None:
                r.version = version
                self._close(r, Outcome.COMMITTED, t)
        elif st is AdapterState.FAILED:
            if r is None and (not self.rounds or self.rounds[-1].outcome is not Outcome.FAILED):
                r = self._new(None)
            if r is not None and r.outcome is Outcome.RUNNING:
                self._close(r, Outcome.FAILED, t)
        elif r is not None:  # collecting / idle with a round open: the adapter restarted mid-round
            self._close(r, Outcome.INTERRUPTED, t)
            r = None
        if r is not None and (not r.states or r.states[-1][0] != st.value):
            r.states.append((st.value, t))
        self.state, self.version = st, int(version)

    def observe_info(self, info: dict[str, Any]) -> None:
        """The ``info`` of the adapter's ``status`` message: what it published and how that went."""
        published = info.get("published") if isinstance(info.get("published"), int) else None
        r = self.open_round
        if r is None and self.rounds and self.rounds[-1].outcome is Outcome.FAILED:
            r = self.rounds[-1]  # the error of the round that failed
        if r is None and published is not None:
            r = next((x for x in reversed(self.rounds) if x.version == published), None)
        if r is None:
            return
        if r.outcome is Outcome.RUNNING and r.version is None and published is not None and published > self.version:
            r.version = published
        if info.get("error") and r.outcome is Outcome.FAILED:
            r.error = str(info["error"])[:200]
        if r.version is not None and r.version == published:
            for key in ("switch_frame", "redeploy_seconds"):
                if info.get(key) is not None:
                    setattr(r, key, info[key])

    def to_json(self) -> list[dict[str, Any]]:
        return [r.to_json() for r in self.rounds]


def describe(state: AdapterState | None, *, samples: int | None, adapt_after: int | None, progress: float | None,
             version: int, published: int | None) -> str:
    """One line for a person: ``collecting 23 of 80``, ``training 40%``, ``committed v1`` ..."""
    if state is None:
        return "not seen yet"
    if state is AdapterState.COLLECTING:
        return f"collecting {samples if samples is not None else '?'} of {adapt_after if adapt_after is not None else '?'}"
    if state is AdapterState.TRAINING:
        return "training" + (f" {progress:.0%}" if progress is not None else "")
    if state in (AdapterState.ROLLING_OUT, AdapterState.COMMITTING):
        what = "rolling out" if state is AdapterState.ROLLING_OUT else "committing"
        return f"{what} v{published}" if published is not None else what
    if state is AdapterState.COMMITTED:
        return f"committed v{version}"
    return state.value

"""Per-link SNR trajectories: the ``--snr-schedule`` strings.

Syntax: ``LINK:TIME=DB,TIME=DB,...`` with several links separated by ``;``, for example
``1:0s=5,60s=-15`` (link 1 at 5 dB from t = 0 s, at -15 dB from t = 60 s) or
``2:0s=5,30s=-15;4:10s=0``.

* ``LINK`` is 1-based (link 1 is device index 0, ``--index 0``), or ``*`` / ``all`` for every link.
* ``TIME`` is a number of seconds with an optional unit ``s``, ``ms`` or ``min``; times of one link
  must increase strictly. ``DB`` is a number in dB, or ``inf`` (a noiseless link; step mode only).
* A link without a schedule, and every link before its first point, stays at its base SNR (the
  checkpoint's or ``--snr``). After the last point a link holds the last value.
* ``interp="step"`` (default): the SNR jumps at each point and holds until the next;
  ``interp="linear"``: linear in dB between consecutive points.

:meth:`SnrSchedule.at` gives the ``[..., K]`` SNRs (float64 dB) at times ``t``: feed them, per frame,
to a channel block's ``snr_db``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

INTERPOLATIONS = ("step", "linear")
_UNITS = {"": 1.0, "s": 1.0, "ms": 1e-3, "min": 60.0}
_TIME = re.compile(r"([+-]?(?:\d+\.?\d*|\.\d+)(?:e[+-]?\d+)?)\s*(ms|min|s)?", re.IGNORECASE)


class ScheduleError(ValueError):
    """A malformed ``--snr-schedule`` (one-line message)."""


def _time(token: str, text: str) -> float:
    m = _TIME.fullmatch(token.strip())
    if not m:
        raise ScheduleError(f"bad time {token.strip()!r} in SNR schedule {text!r}: use seconds like 0s, 60, 1.5min, 500ms")
    t = float(m.group(1)) * _UNITS[(m.group(2) or "").lower()]
    if t < 0:
        raise ScheduleError(f"negative time {token.strip()!r} in SNR schedule {text!r}")
    return t


def _db(token: str, text: str) -> float:
    try:
        v = float(token)
    except ValueError:
        raise ScheduleError(f"bad SNR {token.strip()!r} in SNR schedule {text!r}: use a number in dB") from None
    if math.isnan(v) or v == float("-inf"):
        raise ScheduleError(f"bad SNR {token.strip()!r} in SNR schedule {text!r}: use a number in dB")
    return v


@dataclass(frozen=True)
class SnrSchedule:
    """Per-link trajectories: ``points[k]`` = ``((t_0, db_0), (t_1, db_1), ...)`` for 0-based link k."""

    base_db: tuple[float, ...]
    points: dict[int, tuple[tuple[float, float], ...]] = field(default_factory=dict)
    interp: str = "step"

    def __post_init__(self) -> None:
        if self.interp not in INTERPOLATIONS:
            raise ScheduleError(f"unknown interpolation {self.interp!r}: use one of {', '.join(INTERPOLATIONS)}")

    @property
    def num_links(self) -> int:
        return len(self.base_db)

    @classmethod
    def parse(cls, text: str, base_db: float | Sequence[float], num_links: int | None = None,
              interp: str = "step") -> "SnrSchedule":
        """Parse ``text`` (module docstring) for links at ``base_db`` (one float or K floats)."""
        if isinstance(base_db, (int, float)):
            if num_links is None:
                raise ScheduleError("num_links is needed with one base SNR")
            base = (float(base_db),) * int(num_links)
        else:
            base = tuple(float(b) for b in base_db)
        k = len(base) if num_links is None else int(num_links)
        if len(base) != k or k < 1:
            raise ScheduleError(f"expected {k} base SNRs, got {len(base)}")
        if interp not in INTERPOLATIONS:
            raise ScheduleError(f"unknown interpolation {interp!r}: use one of {', '.join(INTERPOLATIONS)}")
        points: dict[int, tuple[tuple[float, float], ...]] = {}
        parts = [p.strip() for p in str(text).split(";") if p.strip()]
        if not parts:
            raise ScheduleError("empty SNR schedule: use LINK:TIME=DB,... like 1:0s=5,60s=-15")
        for part in parts:
            if ":" not in part:
                raise ScheduleError(f"SNR schedule entry {part!r} lacks 'LINK:': use LINK:TIME=DB,... like 1:0s=5,60s=-15")
            link_s, rest = part.split(":", 1)
            link_s = link_s.strip().lower()
            if link_s in ("*", "all"):
                links = list(range(k))
            else:
                try:
                    n = int(link_s)
                except ValueError:
                    raise ScheduleError(f"bad link {link_s!r} in SNR schedule {text!r}: use 1..{k} or *") from None
                if not 1 <= n <= k:
                    raise ScheduleError(f"link {n} in SNR schedule {text!r} is out of range: links are numbered 1..{k}")
                links = [n - 1]
            pts = []
            for tok in [t for t in rest.split(",") if t.strip()]:
                if "=" not in tok:
                    raise ScheduleError(f"SNR schedule point {tok.strip()!r} lacks '=': use TIME=DB like 60s=-15")
                t_s, v_s = tok.split("=", 1)
                pts.append((_time(t_s, text), _db(v_s, text)))
            if not pts:
                raise ScheduleError(f"link {link_s} has no TIME=DB points in SNR schedule {text!r}")
            times = [t for t, _ in pts]
            if any(b <= a for a, b in zip(times, times[1:])):
                raise ScheduleError(f"times of link {link_s} must increase strictly in SNR schedule {text!r}")
            if interp == "linear" and any(math.isinf(v) for _, v in pts):
                raise ScheduleError(f"inf dB cannot be interpolated linearly (SNR schedule {text!r}): use step")
            for lk in links:
                if lk in points:
                    raise ScheduleError(f"link {lk + 1} is scheduled twice in SNR schedule {text!r}")
                points[lk] = tuple(pts)
        return cls(base, points, interp)

    def at(self, t: float | Sequence[float] | Tensor) -> Tensor:
        """SNRs in dB (float64) at time(s) ``t`` in seconds: ``[K]`` for a float, ``[*t.shape, K]``."""
        t = torch.as_tensor(t, dtype=torch.float64)
        out = torch.tensor(self.base_db, dtype=torch.float64).expand(*t.shape, self.num_links).clone()
        for k, pts in self.points.items():
            times = torch.tensor([p[0] for p in pts], dtype=torch.float64)
            vals = torch.tensor([p[1] for p in pts], dtype=torch.float64)
            i = torch.searchsorted(times, t, right=True) - 1  # last point with t_i <= t
            started = i >= 0
            ic = i.clamp(min=0)
            v = vals[ic]
            if self.interp == "linear" and len(pts) > 1:
                j = (ic + 1).clamp(max=len(pts) - 1)
                span = (times[j] - times[ic]).clamp(min=1e-300)
                w = ((t - times[ic]) / span).clamp(0, 1)
                v = torch.where(j > ic, vals[ic] + w * (vals[j] - vals[ic]), vals[ic])
            out[..., k] = torch.where(started, v, out[..., k])
        return out

    def __str__(self) -> str:
        def fmt(x: float) -> str:
            return f"{x:g}"

        return ";".join(f"{k + 1}:" + ",".join(f"{fmt(t)}s={fmt(v)}" for t, v in pts)
                        for k, pts in sorted(self.points.items()))

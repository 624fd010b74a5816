"""Which frame ids are plausible: the shared frame clock, as a receiver knows it.

Frame ``n`` is captured at ``t0 + n / fps`` (:class:`~.common.FrameClock`). A receiver (the edge
server, the adaptation service) accepts a frame id only within ``window_s`` seconds of its own
clock's current frame (:meth:`FrameWindow.check`); anything else is refused as
``implausible_frame``.

The receiver gets the clock either from its own ``--fps`` / ``--t0`` or, when it is not told,
from the devices' status messages (:class:`ClockVote`): each device announces the ``fps`` and
``t0`` it streams with, on its own ``status/device/<k>`` key, and a clock is adopted once a
strict majority of the K devices announce the same one. One device (or any minority) cannot
move it.
"""

from __future__ import annotations

import math
import threading
import time

from ..transport import WireError
from .common import FrameClock


class FrameWindow:
    """A frame clock and the tolerance around its present frame."""

    def __init__(self, clock: FrameClock, window_s: float) -> None:
        if not (window_s > 0 and math.isfinite(window_s)):
            raise ValueError(f"the frame window must be > 0 s, got {window_s}")
        self.clock, self.window_s = clock, float(window_s)
        self.window_frames = max(1, int(math.ceil(window_s * clock.fps)))

    def now_frame(self, now: float | None = None) -> int:
        return self.clock.frame_at(time.time() if now is None else now)

    def check(self, frame: int, now: float | None = None, *, what: str = "frame") -> None:
        """Raise ``WireError("implausible_frame")`` unless ``frame`` is within the window."""
        cur = self.now_frame(now)
        if not cur - self.window_frames <= frame <= cur + self.window_frames:
            raise WireError("implausible_frame",
                            f"{what} {frame} is {(frame - cur) / self.clock.fps:+.3g} s from the clock's frame {cur} "
                            f"(window +-{self.window_s:g} s)")


class ClockVote:
    """The frame clock a strict majority of the K devices announce (``None`` until then)."""

    def __init__(self, num_devices: int) -> None:
        self.K = int(num_devices)
        self._claims: dict[int, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def report(self, k: int, fps: float | None, t0: float | None) -> None:
        if not 0 <= k < self.K:
            raise WireError("unknown_device", f"device {k} is not one of the {self.K} devices")
        if fps is None or t0 is None:
            return
        if not (math.isfinite(fps) and fps > 0 and math.isfinite(t0)):
            raise WireError("implausible_clock", f"device {k} announces fps {fps}, t0 {t0}")
        with self._lock:
            self._claims[k] = (round(float(fps), 6), round(float(t0), 6))

    def clock(self) -> FrameClock | None:
        with self._lock:
            claims = list(self._claims.values())
        for c in set(claims):
            if 2 * claims.count(c) > self.K:
                return FrameClock(fps=c[0], t0=c[1])
        return None

"""Plumbing shared by the emulator's processes (device, server, adapter, router, ``up``).

* :class:`ProcessRuntime`: the life of one process: a stop event set by SIGTERM / SIGINT, a
  watchdog that stops the process when its parent (``--parent-pid``) is gone, the Zenoh
  session (closed on the way out), the process's liveliness token (a Python reference is kept:
  a collected token is undeclared), its status messages and its stats file.
* Status messages: besides the key space of :mod:`edge_emulator.transport.keys`, every process
  publishes ``edge/<sys>/status/<role>/<id>`` (kind ``status``, its schema in
  :data:`edge_emulator.transport.SCHEMAS` with every other message's; twice a second and on every
  change): its state, active / staged model version, last frame, counters and refusals. The
  adaptation service reads them as the rollout's acknowledgements; ``up`` for its live table.
* :class:`FrameClock`: frame ids come from a clock shared by all parties: frame ``n`` is
  captured at ``t0 + n / fps`` (unix time; hosts need synchronised clocks, e.g. NTP), so every
  device numbers the same scene with the same id without talking to the others, and a device
  that restarts rejoins at the current frame.
* The keys (status ones included) are :class:`~edge_emulator.transport.KeySpace`'s; every message
  schema is in :data:`edge_emulator.transport.SCHEMAS`; the signing of bundles and commits in
  :mod:`edge_emulator.transport.weights`.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from ..transport import KeySpace, RejectCounter, WireError

log = logging.getLogger(__name__)

ROLE_ORDER = ("router", "server", "adapter", "device")


# --------------------------------------------------------------------------- checks
def finite(x: float, what: str) -> float:
    if not math.isfinite(x):
        raise WireError("non_finite", f"{what} is not finite")
    return x


# --------------------------------------------------------------------------- frame clock
@dataclass(frozen=True)
class FrameClock:
    """Frame ``n`` is captured at ``t0 + n / fps`` (unix seconds)."""

    fps: float
    t0: float = 0.0

    def __post_init__(self) -> None:
        if not (self.fps > 0 and math.isfinite(self.fps)):
            raise ValueError(f"fps must be > 0, got {self.fps}")

    def frame_at(self, t: float) -> int:
        return int(math.floor((t - self.t0) * self.fps))

    def time_of(self, frame: int) -> float:
        return self.t0 + frame / self.fps

    def now_frame(self) -> int:
        return self.frame_at(time.time())


# --------------------------------------------------------------------------- ranges
class FrameRanges:
    """A set of frame ids kept as sorted, merged [start, end] ranges (compact for streams)."""

    def __init__(self, ranges: list[list[int]] | None = None) -> None:
        self.ranges: list[list[int]] = []
        for a, b in ranges or []:
            self.add_range(int(a), int(b))

    def add(self, f: int) -> None:
        r = self.ranges
        if r and r[-1][1] + 1 == f:
            r[-1][1] = f
        elif r and r[-1][0] <= f <= r[-1][1]:
            return
        elif not r or f > r[-1][1]:
            r.append([f, f])
        else:
            self.add_range(f, f)

    def add_range(self, a: int, b: int) -> None:
        out, placed = [], False
        for x, y in self.ranges:
            if y + 1 < a:
                out.append([x, y])
            elif b + 1 < x:
                if not placed:
                    out.append([a, b])
                    placed = True
                out.append([x, y])
            else:
                a, b = min(a, x), max(b, y)
        if not placed:
            out.append([a, b])
        out.sort()
        self.ranges = out

    def __len__(self) -> int:
        return sum(b - a + 1 for a, b in self.ranges)

    def __contains__(self, f: int) -> bool:
        return any(a <= f <= b for a, b in self.ranges)

    def union(self, other: "FrameRanges") -> "FrameRanges":
        out = FrameRanges(self.ranges)
        for a, b in other.ranges:
            out.add_range(a, b)
        return out

    def to_list(self) -> list[list[int]]:
        return [list(r) for r in self.ranges]


# --------------------------------------------------------------------------- runtime
def fsync_dir(path: Path) -> None:
    """fsync a directory (a rename or a new file in it is durable only after this)."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json_atomic(path: Path, obj: Any, *, fsync: bool = False) -> None:
    """Write ``obj`` as JSON to a temporary file and rename it over ``path``. ``fsync``: the
    file's data before the rename and the directory after it (a crash or power loss leaves
    the old or the new file, complete, never an empty or torn one)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as fh:
        fh.write(json.dumps(obj, indent=1, default=str))
        if fsync:
            fh.flush()
            os.fsync(fh.fileno())
    os.replace(tmp, path)
    if fsync:
        fsync_dir(path.parent)


class ProcessRuntime:
    """Signals, parent watchdog, session, liveliness token, status and stats of one process."""

    def __init__(self, role: str, pid: str, ks: KeySpace, *, parent_pid: int | None = None,
                 stats_path: Path | None = None, status_period: float = 0.5) -> None:
        self.role, self.id, self.ks = role, str(pid), ks
        self.stop = threading.Event()
        self.rejects = RejectCounter()
        self.session = None
        self._owns_session = False
        self._token = None  # keep a reference: a collected token is undeclared
        self._status_pub = None
        self.stats_path = Path(stats_path) if stats_path else None
        self.status_period = status_period
        self.parent_pid = parent_pid
        self.status_fn: Callable[[], dict[str, Any]] | None = None
        self.stats_fn: Callable[[], dict[str, Any]] | None = None
        self._last_status = 0.0
        self._last_stats = 0.0
        self._status_lock = threading.Lock()
        self._status_event = threading.Event()
        self._status_thread: threading.Thread | None = None

    # -- signals and parent ----------------------------------------------------------------
    def install_signals(self) -> None:
        def handler(signum, frame):  # noqa: ARG001
            log.info("%s/%s: signal %s, stopping", self.role, self.id, signum)
            self.stop.set()

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)
        if self.parent_pid:
            threading.Thread(target=self._watch_parent, name="parent-watchdog", daemon=True).start()

    def _watch_parent(self) -> None:
        while not self.stop.wait(0.5):
            try:
                os.kill(self.parent_pid, 0)
                # started by parent_pid: any other parent means we were orphaned (re-parented)
                gone = os.getppid() != self.parent_pid
            except ProcessLookupError:
                gone = True
            except PermissionError:
                gone = False
            if gone:
                log.warning("%s/%s: parent %s is gone, stopping", self.role, self.id, self.parent_pid)
                self.stop.set()
                return

    # -- zenoh -----------------------------------------------------------------------------
    def open(self, zcfg, *, status: bool = True) -> Any:
        """Open this process's session (and this party's status publisher, unless ``status=False``:
        a host of many parties, :meth:`attach`)."""
        import dataclasses

        from ..transport import open_session

        extra = zenoh_extra_json5()
        if extra is not None:
            zcfg = dataclasses.replace(zcfg, extra_json5=extra)
        self.session, self._owns_session = open_session(zcfg), True
        return self.attach(self.session) if status else self.session

    def attach(self, session) -> Any:
        """Run on a session opened elsewhere (many emulated parties in one process): declare this
        party's status publisher on it; :meth:`close` leaves the session open."""
        import zenoh

        self.session = session
        self._status_pub = session.declare_publisher(self.ks.status(self.role, self.id),
                                                     congestion_control=zenoh.CongestionControl.BLOCK)
        if self.status_fn is not None:
            self.start_status_thread()
        return session

    def declare_alive(self) -> None:
        self._token = self.session.liveliness().declare_token(self.ks.alive(self.role, self.id))

    def close(self) -> None:
        self.stop.set()
        if self._status_thread is not None:
            self._status_event.set()
            self._status_thread.join(2.0)
        try:
            self.publish_status(force=True)
        except Exception:  # noqa: BLE001
            pass
        self.write_stats(force=True)
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:  # noqa: BLE001
                pass
            self._token = None
        if self.session is not None and self._owns_session:
            try:
                self.session.close()
            except Exception:  # noqa: BLE001
                pass
        self.session = None

    # -- status and stats ------------------------------------------------------------------
    def publish_status(self, force: bool = False) -> None:
        now = time.time()
        if self.session is None or self.status_fn is None:
            return
        if not force and now - self._last_status < self.status_period:
            return
        with self._status_lock:
            self._last_status = now
            body = dict(self.status_fn())
            body.setdefault("state", "running")
            body.setdefault("version", 0)
            body["rejected"] = self.rejects.snapshot()
            from ..transport import encode

            payload = encode("status", role=self.role, id=self.id, t=now, pid=os.getpid(), **body)
            try:
                self._status_pub.put(payload)
            except Exception as exc:  # noqa: BLE001 - session closing
                log.debug("status put failed: %s", exc)

    def write_stats(self, force: bool = False) -> None:
        if self.stats_path is None or self.stats_fn is None:
            return
        now = time.time()
        if not force and now - self._last_stats < 1.0:
            return
        self._last_stats = now
        try:
            body = dict(self.stats_fn())
            body.update(role=self.role, id=self.id, pid=os.getpid(), t=now, rejected=self.rejects.snapshot())
            write_json_atomic(self.stats_path, body)
        except Exception as exc:  # noqa: BLE001
            log.warning("cannot write stats %s: %s", self.stats_path, exc)

    def request_status(self) -> None:
        """Publish a status message now, from the status thread (safe from zenoh callbacks)."""
        self._status_event.set()

    def start_status_thread(self) -> None:
        """Status messages every ``status_period`` and at once on :meth:`request_status`,
        whatever the main thread is busy with."""
        def loop() -> None:
            while not self.stop.is_set():
                wanted = self._status_event.wait(self.status_period)
                self._status_event.clear()
                try:
                    self.publish_status(force=wanted)
                except Exception as exc:  # noqa: BLE001
                    log.debug("status: %s", exc)

        self._status_thread = threading.Thread(target=loop, name="status", daemon=True)
        self._status_thread.start()

    def tick(self) -> None:
        if self._status_thread is None:
            self.publish_status()
        self.write_stats()


def setup_process_logging(role: str, pid: str, verbose: bool = False) -> None:
    import sys

    # INFO with -v, and whenever stderr is not a terminal (a log file, the journal): the log is the progress
    logging.basicConfig(level=logging.INFO if verbose or not sys.stderr.isatty() else logging.WARNING, stream=sys.stderr,
                        format=f"%(asctime)s {role}/{pid} %(levelname)s %(name)s: %(message)s", force=True)


def limit_threads(n: int | None = None) -> None:
    """One compute thread per process unless told otherwise (the devices share few cores)."""
    import torch

    n = n or int(os.environ.get("EDGE_EMU_THREADS", "0") or 0) or 1
    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass


def zenoh_extra_json5() -> str | None:
    """The json5 text of ``$EDGE_EMU_ZENOH_CONFIG`` (set by ``--zenoh-config``), or None."""
    path = os.environ.get("EDGE_EMU_ZENOH_CONFIG")
    if not path:
        return None
    try:
        return Path(path).read_text()
    except OSError as exc:
        raise ValueError(f"cannot read zenoh config {path}: {exc.strerror}") from None

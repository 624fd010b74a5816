"""Shared plumbing of the benchmarks (run by hand; numbers go to docs/benchmarks.md).

Everything is loopback (127.0.0.1) with multicast scouting off, and every loop is bounded in
count and in time.
"""

from __future__ import annotations

import json
import os
import platform
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Sequence

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CLK_TCK = os.sysconf("SC_CLK_TCK")
PAGE = os.sysconf("SC_PAGE_SIZE")


# --------------------------------------------------------------------------- /proc readings
def proc_cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (all its threads), from /proc/<pid>/stat."""
    with open(f"/proc/{pid}/stat") as f:
        rest = f.read().rsplit(")", 1)[1].split()
    # fields after the command: state(3) ... utime(14) stime(15); rest[0] is field 3
    return (int(rest[11]) + int(rest[12])) / CLK_TCK


def proc_rss_bytes(pid: int) -> int:
    """Resident set size of ``pid`` (/proc/<pid>/statm, pages)."""
    with open(f"/proc/{pid}/statm") as f:
        return int(f.read().split()[1]) * PAGE


def proc_children(pid: int) -> list[int]:
    """Direct children of ``pid`` (all threads), from /proc/<pid>/task/*/children."""
    out: list[int] = []
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            try:
                with open(f"/proc/{pid}/task/{tid}/children") as f:
                    out += [int(x) for x in f.read().split()]
            except OSError:
                pass
    except OSError:
        pass
    return out


def proc_descendants(pid: int) -> list[int]:
    seen, todo = [], [pid]
    while todo and len(seen) < 10_000:
        p = todo.pop()
        for c in proc_children(p):
            if c not in seen:
                seen.append(c)
                todo.append(c)
    return seen


def proc_cmdline(pid: int) -> list[str]:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return [a.decode(errors="replace") for a in f.read().split(b"\0") if a]
    except OSError:
        return []


def loadavg() -> tuple[float, float, float]:
    with open("/proc/loadavg") as f:
        a = f.read().split()
    return float(a[0]), float(a[1]), float(a[2])


def busy_fraction(interval: float = 1.0) -> float:
    """Fraction of all CPUs busy over ``interval`` s (/proc/stat), i.e. how loaded the box is."""
    def snap():
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        idle = v[3] + (v[4] if len(v) > 4 else 0)
        return sum(v), idle

    t1, i1 = snap()
    time.sleep(interval)
    t2, i2 = snap()
    return 1.0 - (i2 - i1) / max(1, t2 - t1)


def machine() -> dict[str, Any]:
    import zenoh  # noqa: F401

    model = "?"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        from importlib.metadata import version

        zv = version("eclipse-zenoh")
    except Exception:  # noqa: BLE001
        zv = "?"
    try:
        import torch

        tv = torch.__version__
    except Exception:  # noqa: BLE001
        tv = "?"
    return {"cpu": model, "cores": os.cpu_count(), "python": platform.python_version(), "zenoh": zv,
            "torch": tv, "loadavg_before": loadavg(), "kernel": platform.release()}


# --------------------------------------------------------------------------- statistics
def pct(xs: Sequence[float], q: float) -> float | None:
    if not xs:
        return None
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, int(round(q / 100 * (len(s) - 1)))))]


def spread(xs: Sequence[float]) -> dict[str, float | None]:
    if not xs:
        return {"n": 0, "min": None, "median": None, "max": None}
    return {"n": len(xs), "min": min(xs), "median": pct(xs, 50), "max": max(xs)}


# --------------------------------------------------------------------------- fixtures
def make_checkpoint(out: Path, *, num_devices: int = 4, backbone: str = "resnet18", weights: str = "none",
                    data: Path | None = None, classes: list[str] | None = None, seed: int = 0) -> Path:
    """A checkpoint with untrained heads (throughput does not depend on the weights' values)."""
    import torch

    from edge_emulator.checkpoint import save_checkpoint
    from edge_emulator.config import SystemConfig
    from edge_emulator.models import EdgeInferenceSystem

    if classes is None:
        if data is not None:
            from edge_emulator.data import MultiDomainImageFolder

            classes = list(MultiDomainImageFolder(data).classes)
        else:
            classes = ["circle", "cross", "ring", "square", "star", "triangle"]
    torch.manual_seed(seed)
    cfg = SystemConfig(num_classes=len(classes), classes=classes, num_devices=num_devices, backbone=backbone,
                       weights=weights, snr_db=[10.0] * num_devices)
    extra = {"source": "render"}
    if data is not None:
        extra["data"] = str(data)
    return save_checkpoint(Path(out), EdgeInferenceSystem(cfg), extra=extra, seed=seed)


def cached_domains(checkpoint: Path, data: str, domains: Sequence[str]):
    """A checkpoint's system (its extractor dropped) and the cached backbone features of
    ``domains`` of ``data`` (``{domain: FeatureSet}``, extracted once into the feature cache)."""
    from edge_emulator.checkpoint import load_checkpoint
    from edge_emulator.pipeline import Extractor, domain_features, open_dataset

    system, meta = load_checkpoint(checkpoint, with_extractor=True)
    ex = Extractor(system.extractor, system.cfg.backbone, system.cfg.weights, meta.get("weights_identity", ""))
    fs = domain_features(open_dataset(data), list(domains), ex, system.cfg, show_progress=False)
    system.extractor = None
    return system, fs


def child_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("EDGE_EMU_KEY", "hex:" + "42" * 32)
    env.setdefault("EDGE_EMU_THREADS", "1")
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("MKL_NUM_THREADS", "1")
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


class Proc:
    """A child process (own process group, output to a log file), always stopped in ``stop``."""

    def __init__(self, name: str, argv: list[str], log_dir: Path, env: dict[str, str] | None = None):
        self.name = name
        log_dir.mkdir(parents=True, exist_ok=True)
        self.log = log_dir / f"{name}.log"
        fh = open(self.log, "wb")
        self.p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
                                  env=env or child_env(), cwd=ROOT, start_new_session=True)
        fh.close()

    @property
    def pid(self) -> int:
        return self.p.pid

    def alive(self) -> bool:
        return self.p.poll() is None

    def stop(self, timeout: float = 20.0) -> int | None:
        if self.p.poll() is None:
            try:
                os.killpg(self.p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(self.p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.p.wait(5)
        return self.p.returncode

    def tail(self, n: int = 20) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "edge_emulator.cli", *args]


def start_router(port: int, log_dir: Path, timeout: float = 60.0) -> Proc:
    from edge_emulator.emulator.procs import wait_port

    r = Proc("router", cli("router", "--listen", f"tcp/127.0.0.1:{port}"), log_dir)
    if not wait_port("127.0.0.1", port, timeout, r.alive):
        r.stop()
        raise RuntimeError(f"router did not start:\n{r.tail()}")
    return r


class StatusWatch:
    """Latest ``status`` message of every process (``edge/<sys>/status/*/*``), with arrival times."""

    def __init__(self, session, system: str = "default"):
        from edge_emulator.transport import KeySpace, decode

        self._lock = threading.Lock()
        self.latest: dict[tuple[str, str], dict] = {}

        def on(sample):
            try:
                m = decode(sample.payload, "status")
            except Exception:  # noqa: BLE001
                return
            m["_t_recv"] = time.time()
            with self._lock:
                self.latest[(m["role"], m["id"])] = m

        self.sub = session.declare_subscriber(KeySpace(system).status_all(), on)

    def get(self, role: str, id: str = "0") -> dict | None:
        with self._lock:
            return self.latest.get((role, id))


def bench_parser(doc: str, *, repeat: int | None = None):
    """The options every benchmark shares: ``--out FILE.json`` (and ``--repeat N``)."""
    import argparse

    ap = argparse.ArgumentParser(description=doc.strip().splitlines()[0])
    if repeat is not None:
        ap.add_argument("--repeat", type=int, default=repeat)
    ap.add_argument("--out", type=Path, help="write the result JSON here (it is printed either way)")
    return ap


def machine_before() -> dict[str, Any]:
    """The machine, its load average and how busy its CPUs are, before a benchmark."""
    info = machine()
    info["busy_before"] = round(busy_fraction(1.0), 2)
    return info


def machine_after(info: dict[str, Any]) -> dict[str, Any]:
    """... and after it (a busy machine is said beside the figures, never hidden)."""
    info["busy_after"] = round(busy_fraction(1.0), 2)
    info["loadavg_after"] = loadavg()
    return info


def write_result(path: Path | None, result: dict) -> None:
    text = json.dumps(result, indent=1, default=str)
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text + "\n")
    print(text)

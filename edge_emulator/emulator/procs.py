"""Child processes of ``up`` (and of the tests): each in its own process group, stopped cleanly.

``Child.start`` runs ``python -m edge_emulator.cli <role> ...`` with ``start_new_session=True``
(its own session and process group), its output in a log file, and ``--parent-pid`` so that it
also stops by itself if its parent dies without cleaning up. ``Child.stop`` sends SIGTERM to
the group, waits, then SIGKILLs the group: nothing is left behind.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

log = logging.getLogger(__name__)


def write_key_file(path: Path, key: bytes) -> Path:
    """The signing key in a file only its owner can read (what the children get instead of the
    key itself in their environment, which ``/proc/PID/environ`` shows)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(f"hex:{key.hex()}\n")
    os.chmod(path, 0o600)
    return path


def child_env(key_hex: str | None = None, extra: dict | None = None, *, key_file: Path | None = None) -> dict[str, str]:
    """The children's environment; the signing key as ``$EDGE_EMU_KEY_FILE`` (``key_file``), or
    (``key_hex``, tests only) as ``$EDGE_EMU_KEY``."""
    env = dict(os.environ)
    env.pop("EDGE_EMU_KEY", None)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("EDGE_EMU_THREADS", "1")
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("MKL_NUM_THREADS", "1")
    env["PYTHONUNBUFFERED"] = "1"
    if key_hex is not None:
        env["EDGE_EMU_KEY"] = f"hex:{key_hex}"
    if key_file is not None:
        env["EDGE_EMU_KEY_FILE"] = str(Path(key_file).resolve())
    env.update(extra or {})
    return env


class Child:
    def __init__(self, name: str, args: Sequence[str], log_path: Path, env: dict[str, str]) -> None:
        self.name, self.args, self.log_path, self.env = name, list(args), Path(log_path), env
        self.proc: subprocess.Popen | None = None
        self.started_at = 0.0

    def start(self) -> "Child":
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(self.log_path, "ab")
        cmd = [sys.executable, "-m", "edge_emulator.cli", *self.args, "--parent-pid", str(os.getpid())]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
                                     env=self.env, start_new_session=True)
        fh.close()
        self.started_at = time.monotonic()
        log.info("started %s (pid %d): %s", self.name, self.proc.pid, " ".join(self.args))
        return self

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def signal(self, sig: int) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        try:
            os.killpg(self.proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM the group, wait up to ``timeout``, then SIGKILL it; the exit status."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in %.0f s; killing", self.name, timeout)
                self.kill()
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL the whole group (also any grandchild), reap the process."""
        if self.proc is None or self.proc.poll() is not None:
            return  # reaped: its pid (and group id) may belong to someone else by now
        self.signal(signal.SIGKILL)
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            pass

    def tail(self, n: int = 15) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


def wait_port(host: str, port: int, timeout: float = 30.0, alive=lambda: True) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end and alive():
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.1)
    return False

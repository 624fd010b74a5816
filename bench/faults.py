"""Fault injection (issue 9): N minutes of streaming through crashes, a damaged store, a full disk
and forged messages; nothing acknowledged is lost, nothing forged is accepted.

    python bench/faults.py --minutes 10 --out runs/bench/faults-10min.json [--seed 0] [--devices 4] [--fps 2]

``edge-emu`` processes on 127.0.0.1 (a free port, multicast scouting off): the router, the edge
server, the adaptation service and K camera devices (resnet18, weights ``none``, untrained heads,
on the built-in data), started with :class:`edge_emulator.emulator.procs.Child` as ``up`` does,
watched by a :class:`edge_emulator.emulator.monitor.Monitor` on its own session. At seeded random
times (``--seed``) within the run's phases:

* collection (until about a third of the run): a forged frame id (a ``features`` message with frame 2**62 on
  device 0's key); the disk filled once (the adapter's state directory is a small tmpfs, filled
  with a dummy file until ENOSPC, held until the adapter reports a failed write, then freed); the
  adaptation service SIGKILLed, one record of its store corrupted on disk while it is down (one
  byte flipped in that record's feature, found on disk by its bytes and its checksum: the
  replayed stream repeats its scenes, so features recur), restarted. Then and after every fault, the next one waits (bounded) until
  the parties restarted last have recovered. The adapter adapts
  once ``--adapt-after`` complete samples are in (2 + 1 epochs): rollout 1.
* then, in random order: a device, the server and the router SIGKILLed and restarted; a forged
  status (on device 1's key posing as the server with version 99 and frame 2**40; on the
  server's key with version 99; as device 1 with frame 2**40); a replayed bundle + commit. The
  adaptation service adapts once per state (``AdapterCore.ready`` wants version 0), so with at
  least 5 minutes the run makes a second rollout the way a failing disk would: the adapter is
  SIGKILLed again and its ``state.json`` made unreadable; it restarts at version 0 with its
  samples, adapts again and publishes the next unused version (issue 5). The replay is then
  rollout 1's captured bundles and commit, re-published after rollout 2 is live; in every run
  also a bundle + commit of the next version signed for another system id.

Read after the run: the adapter's store with its own class (``OfferStore``, read-only) at every
adapter crash, after the disk was freed and at the end; ``acknowledged_samples`` = the complete
samples (frames with all K features) the store held at any of those readings, less the one
frame whose record this run corrupted; ``present_samples`` = how many of them the store holds at
the end. ``recovery_seconds`` per restarted party: from its restart until it is up again, on
the current version, and the system decodes complete frames of the current version again.
``forged_accepted``: forged messages not refused (the refusal counters of the parties' status
messages did not grow by their reason, or a party took the forged version / frame).

Bounded: every wait has a timeout; every process group is stopped (SIGTERM, then SIGKILL) and the
tmpfs unmounted in a ``finally``. Prints a table at the end and writes ``--out``.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import random
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import loadavg, machine, make_checkpoint  # noqa: E402

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from edge_emulator.transport.weights import commit_signature  # noqa: E402
from edge_emulator.emulator.monitor import Monitor  # noqa: E402
from edge_emulator.emulator.procs import Child, child_env, wait_port  # noqa: E402
from edge_emulator.transport import KeySpace, ZenohConfig, decode, encode, free_port, open_session, pack_bundle  # noqa: E402

BIG_FRAME = 2 ** 62
FORGED_PID = 4242  # the pid field of the forged status messages (left out of the incarnations)


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except Exception:  # noqa: BLE001
        return "?"


def wait_for(pred: Callable[[], Any], timeout: float, step: float = 0.2) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())


def mount_tmpfs(where: Path, size_mib: int) -> str | None:
    """None when mounted, else why not."""
    where.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        return "not root (mount needs CAP_SYS_ADMIN)"
    if shutil.which("mount") is None:
        return "no mount command"
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mib}m,mode=0700", "tmpfs", str(where)],
                       capture_output=True, text=True, timeout=30)
    return None if r.returncode == 0 else f"mount failed: {(r.stderr or r.stdout).strip()[:200]}"


def fill(path: Path) -> int:
    """Write zeros to ``path`` until the file system is full; bytes written."""
    n = 0
    block = b"\0" * (256 << 10)
    with open(path, "wb", buffering=0) as fh:
        while True:
            try:
                w = fh.write(block)
            except OSError as exc:
                if exc.errno != errno.ENOSPC:
                    raise
                if len(block) > 4096:
                    block = block[:4096]
                    continue
                break
            n += w
    return n


class Faults:
    def __init__(self, a, work: Path) -> None:
        self.a, self.work = a, work
        self.K = a.devices
        self.rng = random.Random(a.seed)
        self.port = free_port()
        self.ep = f"tcp/127.0.0.1:{self.port}"
        self.key = os.urandom(32)
        self.env = child_env(self.key.hex(), {"EDGE_EMU_CACHE": str(work / "cache")})
        os.environ["EDGE_EMU_CACHE"] = str(work / "cache")
        self.ks = KeySpace("faults")
        self.data = work / "data"
        self.ckpt = work / "ckpt"
        self.mnt = work / "adapter-fs"
        self.state = self.mnt / "state"
        self.party_dir = work / "party-state"
        self.stats_dir = work / "stats"
        self.logs = work / "logs"
        self.procs: dict[str, Child] = {}
        self.starts = 0
        self.session = self.monitor = None
        self.timeline: list[dict] = []
        self.t_stream = None
        self.lock = threading.Lock()
        self.by_pid: dict[tuple[str, str, int], dict] = {}  # the last status of every incarnation
        self.committed: dict[int, float] = {}  # version -> when the adapter first reported it committed
        self.captured: dict[int, dict[str, Any]] = {}  # version -> {"bundles": {key: payload}, "commit": payload}
        self.recovery: dict[str, float | None] = {}
        self.pending: list[dict] = []
        self.snapshots: list[dict] = []
        self.injections: dict[str, Any] = {}
        self.victim: tuple[int, int] | None = None
        self.disk_full: Any = None
        self.fs_error: str | None = None

    # -- processes ------------------------------------------------------------------------------
    def common(self) -> list[str]:
        return ["--connect", self.ep, "--system", self.ks.system]

    def args_of(self, name: str) -> list[str]:
        a = self.a
        stats = ["--stats", str(self.stats_dir / f"{name}.json")]
        if name == "router":
            return ["router", "--listen", self.ep, "--system", self.ks.system]
        if name == "server":
            return ["server", "--checkpoint", str(self.ckpt), "--deadline-ms", "700", *stats,
                    "--state-file", str(self.party_dir / "server.json"), *self.common()]
        if name == "adapter":
            return ["adapter", "--checkpoint", str(self.ckpt), "--state-dir", str(self.state), "--adapt-after",
                    str(self.adapt_after), "--adapt-epochs", str(a.adapt_epochs), "--finetune-epochs",
                    str(a.finetune_epochs), "--seed", str(a.seed), "--data", str(self.data),
                    "--no-drift",  # faults, not drift: one round per adapter state, as this run is built on
                    *stats, *self.common()]
        k = name.split("-")[1]
        return ["device", "--checkpoint", str(self.ckpt), "--index", k, "--fps", f"{a.fps:g}", "--t0", str(self.t0),
                "--data", str(self.data), "--domain", "clutter", "--seed", str(a.seed), *stats,
                "--state-file", str(self.party_dir / f"{name}.json"), *self.common()]

    def start(self, name: str) -> Child:
        self.starts += 1
        c = Child(name, self.args_of(name), self.logs / f"{name}.{self.starts}.log", self.env).start()
        self.procs[name] = c
        return c

    def kill(self, name: str) -> int | None:
        c = self.procs[name]
        pid = c.pid
        c.kill()
        return pid

    # -- observation ----------------------------------------------------------------------------
    def listener(self, kind: str, msg: dict, party) -> None:
        if kind == "status" and msg.get("pid") != FORGED_PID:
            with self.lock:
                self.by_pid[(party[0], party[1], int(msg.get("pid") or 0))] = msg
        elif kind == "adapter_status":
            if msg["state"] == "committed" and msg["version"] > 0:
                with self.lock:
                    self.committed.setdefault(int(msg["version"]), time.time())

    def on_rollout(self, sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        parts = key.split("/")
        try:
            if parts[-1] == "commit":
                v = int(decode(payload, "commit")["version"])
                with self.lock:
                    self.captured.setdefault(v, {"bundles": {}, "commit": None})["commit"] = payload
            else:
                v = int(parts[3])
                with self.lock:
                    self.captured.setdefault(v, {"bundles": {}, "commit": None})["bundles"][key] = payload
        except Exception:  # noqa: BLE001 - our own forgeries pass by here too
            pass

    def status(self, role: str, pid: str = "0") -> dict:
        return self.monitor.status_of(role, pid) or {}

    def rejected(self, role: str, pid: str = "0") -> dict[str, int]:
        return dict(self.status(role, pid).get("rejected") or {})

    def current_version(self) -> int:
        with self.lock:
            return max(self.committed, default=0)

    def complete_since(self, t: float, version: int | None = None, n: int = 3) -> bool:
        with self.monitor._lock:
            recs = [self.monitor.preds[f] for f in list(self.monitor.recent) if f in self.monitor.preds]
        return sum(1 for r in recs if r[7] >= t and r[3] and (version is None or r[0] == version)) >= n

    def all_up(self) -> bool:
        s = self.monitor.snapshot()
        return len(s["devices_up"]) == self.K and s["server_up"] and bool(self.monitor.alive.ids("adapter"))

    def now(self) -> float:
        return round(time.time() - (self.t_stream or time.time()), 2)

    def note(self, event: str, **kw) -> None:
        rec = {"t": self.now(), "event": event, **kw}
        self.timeline.append(rec)
        print(f"[{rec['t']:7.1f} s] {event} {json.dumps(kw, default=str)[:300]}", file=sys.stderr, flush=True)

    # -- the store ------------------------------------------------------------------------------
    def read_store(self, why: str) -> dict:
        from edge_emulator.adapter.store import OFFERS_FILE, OfferStore

        path = self.state / OFFERS_FILE
        if not path.exists():
            snap = {"why": why, "t": self.now(), "records": 0, "complete": 0}
            self.snapshots.append(snap)
            return snap
        s = OfferStore(path, self.K, self.a_in, readonly=True, max_incomplete=10 ** 7)
        try:
            keys = s.keys()
            complete = set(s._complete)
            corrupt = s.corrupt_records
        finally:
            s.close()
        snap = {"why": why, "t": self.now(), "records": len(keys), "complete": len(complete), "corrupt_on_read": corrupt,
                "_keys": keys, "_complete": complete}
        self.snapshots.append(snap)
        return snap

    def corrupt_one_record(self, snap: dict) -> dict:
        """Flip one byte of one stored record's feature, in every on-disk copy of it (the database
        and, where the record still sits there, the write-ahead log)."""
        from edge_emulator.adapter.store import OFFERS_FILE, OfferStore

        frames = sorted(snap["_complete"])
        if not frames:
            return {"skipped": "no complete sample stored yet"}
        files = [p for p in sorted(self.state.iterdir()) if p.is_file() and p.name.startswith(OFFERS_FILE)]
        contents = {p: p.read_bytes() for p in files}
        st = OfferStore(self.state / OFFERS_FILE, self.K, self.a_in, readonly=True, max_incomplete=10 ** 7)
        try:  # (its connection: a rolled-back copy if the adapter died in the middle of a commit)
            cands = [(fr, d) for fr in frames for d in range(self.K)]
            self.rng.shuffle(cands)
            for frame, device in cands[:200]:
                blob, crc = st._conn.execute("SELECT f, crc FROM offers WHERE frame = ? AND device = ?",
                                             (frame, device)).fetchone()
                # the replayed stream repeats its scenes, so several records hold the same feature:
                # the victim's is the copy followed by its own checksum (SQLite's record format: the
                # next column, a big-endian integer of 4 or 6 bytes)
                tail = crc.to_bytes(4 if crc < 2 ** 31 else 6, "big")
                if sum(c.count(blob + tail) for c in contents.values()) == 1:
                    blob = blob + tail
                    break
            else:
                return {"skipped": "no record with a feature that occurs once on disk"}
        finally:
            st.close()
        hits = []
        for p, data in contents.items():
            i = data.find(blob)
            if i >= 0:
                data = bytearray(data)
                data[i + self.a_in] ^= 0x5A  # the middle of the feature
                with open(p, "r+b") as fh:
                    fh.write(bytes(data))
                    fh.flush()
                    os.fsync(fh.fileno())
                hits.append({"file": p.name, "offset": i + self.a_in})
        self.victim = (frame, device)
        return {"frame": frame, "device": device, "flipped_in": hits}

    # -- recovery -------------------------------------------------------------------------------
    def track(self, name: str, pid_new: int, t_restart: float, check: Callable[[float], bool]) -> None:
        self.pending.append({"name": name, "pid": pid_new, "t": t_restart, "check": check})

    def poll_recovery(self) -> None:
        for p in list(self.pending):
            if p["check"](p["t"]):
                dt = round(time.time() - p["t"], 2)
                self.recovery[p["name"]] = dt
                self.note("recovered", party=p["name"], seconds=dt, version=self.current_version())
                self.pending.remove(p)
            elif time.time() - p["t"] > self.a.recovery_timeout:
                self.recovery[p["name"]] = None
                self.note("not_recovered", party=p["name"], after_s=self.a.recovery_timeout)
                self.pending.remove(p)

    def sleep(self, seconds: float) -> None:
        end = time.time() + seconds
        while time.time() < end:
            self.poll_recovery()
            time.sleep(min(0.2, max(0.0, end - time.time())))

    def settle(self, timeout: float = 60.0) -> None:
        """Wait (bounded) until the parties restarted last have recovered and all are up: one
        fault at a time, so that each recovery and each refusal is measured on its own."""
        end = time.time() + timeout
        while (self.pending or not self.all_up()) and time.time() < end:
            self.sleep(0.2)

    def until(self, t_rel: float) -> None:
        self.sleep(self.t_stream + t_rel - time.time())

    def restart_after_kill(self, name: str) -> None:
        old = self.kill(name)
        self.note("kill", party=name, pid=old, signal="SIGKILL")
        self.sleep(self.rng.uniform(1.0, 3.0))
        t = time.time()
        c = self.start(name)
        self.note("restart", party=name, pid=c.pid)
        role, pid = ("device", name.split("-")[1]) if name.startswith("device-") else (name, "0")
        new = c.pid

        def check(t0: float) -> bool:
            v = self.current_version()
            if not self.complete_since(t0, v):
                return False
            if name == "router":
                return self.all_up()
            if name == "adapter":
                a = self.monitor.adapter or {}
                return bool(self.monitor.alive.ids("adapter")) and a.get("t", 0) >= t0 and a.get("version") == v
            st = self.status(role, pid)
            alive = (str(pid) in {str(x) for x in self.monitor.alive.devices()}) if role == "device" else \
                bool(self.monitor.alive.ids("server"))
            return alive and st.get("pid") == new and st.get("version") == v

        self.track(name, new, t, check)

    # -- the run --------------------------------------------------------------------------------
    def setup(self) -> None:
        from edge_emulator.checkpoint import read_config
        from edge_emulator.data import generate_builtin

        generate_builtin(self.data, per_class=8, seed=0)
        make_checkpoint(self.ckpt, num_devices=self.K, backbone="resnet18", weights="none", data=self.data,
                        seed=self.a.seed)
        meta = read_config(self.ckpt)
        self.a_in = int(meta["system"]["feature_dim"])
        self.a_out = max(1, int(round(float(meta["system"]["cr"]) * self.a_in)))
        why = mount_tmpfs(self.mnt, self.a.tmpfs_mib)
        self.fs_error = why
        self.state.mkdir(parents=True, exist_ok=True)
        for d in (self.party_dir, self.stats_dir, self.logs):
            d.mkdir(parents=True, exist_ok=True)
        D = self.a.minutes * 60
        # collection outlasts the disk-full and the adapter's crash (at most 23 % of the run, see schedule)
        self.adapt_after = self.a.adapt_after or max(10, int(self.a.fps * 0.25 * D))

    def up(self) -> None:
        self.t0 = float(int(time.time()))
        self.start("router")
        if not wait_port("127.0.0.1", self.port, 60, self.procs["router"].alive):
            raise RuntimeError(f"router did not start:\n{self.procs['router'].tail()}")
        self.session = open_session(ZenohConfig(connect=[self.ep]))
        self.monitor = Monitor(self.session, self.ks, self.K, listener=self.listener)
        self.rollout_sub = self.session.declare_subscriber(f"{self.ks.prefix}/rollout/**", self.on_rollout)
        for n in ["server", "adapter"] + [f"device-{k}" for k in range(self.K)]:
            self.start(n)
        if not wait_for(lambda: self.all_up() and self.complete_since(0, None, 3), self.a.startup_timeout):
            raise RuntimeError("processes not up:\n" + self.diagnose())

    def diagnose(self) -> str:
        return "\n".join(f"--- {n} (alive={c.alive()}):\n{c.tail(8)}" for n, c in self.procs.items())

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def grew(self, role: str, reasons: dict[str, int], before: dict[str, int], pid: str = "0") -> bool:
        r = self.rejected(role, pid)
        return all(r.get(k, 0) - before.get(k, 0) >= n for k, n in reasons.items())

    # -- the events -----------------------------------------------------------------------------
    def ev_forged_frame(self) -> None:
        before = self.rejected("server")
        spid = self.status("server").get("pid")
        now = time.time()
        z = np.ones(self.a_out, np.float32)
        self.put(self.ks.features(0), encode("features", frame=BIG_FRAME, device=0, version=self.current_version(),
                                             t_capture=now, t_send=now, z=z))
        refused = wait_for(lambda: self.grew("server", {"implausible_frame": 1}, before), 15)
        t = time.time()
        decoding = wait_for(lambda: self.complete_since(t, None, 5), 30)
        with self.monitor._lock:
            decoded_forged = any(f >= 2 ** 40 for f in self.monitor.preds)
        same_server = self.status("server").get("pid") == spid
        accepted = (not refused and same_server) or decoded_forged or not decoding
        self.injections["forged_frame"] = {
            "what": "features of frame 2**62 on device 0's key", "refused_as": "implausible_frame" if refused else None,
            "server_pid_unchanged": same_server, "honest_frames_decoded_after": decoding,
            "forged_frame_decoded": decoded_forged, "accepted": int(accepted)}
        self.note("inject_forged_frame", **self.injections["forged_frame"])

    def ev_forged_status(self) -> None:
        before = self.rejected("adapter")
        sv_before = self.rejected("server")
        v_before = (self.monitor.adapter or {}).get("version")
        now = time.time()
        base = dict(t=now, pid=FORGED_PID, state="running")
        p = self.ks.prefix
        msgs = [
            (f"{p}/status/device/1", dict(role="server", id="0", version=99, frame=2 ** 40, **base), "status_mismatch"),
            (f"{p}/status/server/0", dict(role="server", id="0", version=99, staged=99, frame=2 ** 40, **base),
             "unknown_version"),
            (f"{p}/status/device/1", dict(role="device", id="1", version=0, frame=2 ** 40,
                                          fps=float(self.a.fps), t0=self.t0, **base), "implausible_frame"),
        ]
        want: dict[str, int] = {}
        for key, body, reason in msgs:
            self.put(key, encode("status", **body))
            want[reason] = want.get(reason, 0) + 1
        refused = wait_for(lambda: self.grew("adapter", want, before), 15)
        after = self.rejected("adapter")
        self.sleep(3.0)
        a = self.monitor.adapter or {}
        took = a.get("version") == 99 or self.status("server").get("version") == 99  # the real one's, by now
        grown = {k: after.get(k, 0) - before.get(k, 0) for k in want}
        self.injections["forged_status"] = {
            "what": ["on status/device/1 posing as the server, version 99, frame 2**40",
                     "on status/server/0 (another party's key; no ACL on loopback), version 99 staged 99",
                     "as device 1, frame 2**40"],
            "adapter_refusals": grown, "server_refusals_grown": {
                k: v - sv_before.get(k, 0) for k, v in self.rejected("server").items() if v - sv_before.get(k, 0)},
            "adapter_version_before": v_before, "adapter_version_after": a.get("version"),
            "accepted": sum(max(0, n - grown.get(r, 0)) for r, n in want.items()) + int(took)}
        if not refused:
            self.note("forged_status_not_all_refused", want=want, grown=grown)
        self.note("inject_forged_status", **self.injections["forged_status"])

    def parties(self) -> list[tuple[str, str]]:
        return [("server", "0")] + [("device", str(k)) for k in range(self.K)]

    def ev_replay(self) -> None:
        cur = self.current_version()
        out: dict[str, Any] = {}
        accepted = 0
        # 1. rollout 1's captured bundles and commit, after the adapter moved on
        old = [v for v in sorted(self.captured) if 0 < v < cur and self.captured[v]["commit"] and self.captured[v]["bundles"]]
        if old:
            v = old[0]
            before = {p: self.rejected(*p) for p in self.parties()}
            t = time.time()
            for key, payload in self.captured[v]["bundles"].items():
                self.put(key, payload)
            self.put(self.ks.rollout_commit(), self.captured[v]["commit"])
            self.sleep(5.0)
            took = [f"{r}/{i}" for r, i in self.parties()
                    if self.status(r, i).get("version") == v or self.status(r, i).get("staged") == v]
            refusals = {f"{r}/{i}": {k: n - before[(r, i)].get(k, 0) for k, n in self.rejected(r, i).items()
                                     if n - before[(r, i)].get(k, 0) > 0} for r, i in self.parties()}
            still = all(self.status(r, i).get("version") == cur for r, i in self.parties())
            decoding = self.complete_since(t, cur, 3)
            accepted += len(took) + int(not still)
            out["old_rollout"] = {"version": v, "current": cur, "bundles": len(self.captured[v]["bundles"]),
                                  "parties_took_it": took, "all_stayed_on_current": still,
                                  "decoding_current_after": decoding, "refusals_grown": refusals}
        else:
            out["old_rollout"] = {"skipped": f"no rollout older than the current version {cur} was captured"}
        # 2. the next version, signed with this system's key for another system id
        from edge_emulator.checkpoint import load_checkpoint
        from edge_emulator.device.core import device_state
        from edge_emulator.emulator.versioning import base_digest

        system, _ = load_checkpoint(self.ckpt, with_extractor=False)
        base = base_digest(system)
        v = max(cur, max(self.captured, default=0)) + 1
        bind = {"system": "another-system", "base": base, "rollout": secrets.token_hex(8)}
        bundles = {self.ks.rollout_server(v): pack_bundle(system.decoder.state_dict(), version=v, party="server",
                                                          key=self.key, **bind)}
        for k in range(self.K):
            bundles[self.ks.rollout_device(v, k)] = pack_bundle(device_state(system, k), version=v,
                                                                party=f"device/{k}", key=self.key, **bind)
        sha = {("server" if key.endswith("/server") else f"device/{key.rsplit('/', 1)[1]}"):
               json.loads(decode(b, "weights")["header"])["sha256"] for key, b in bundles.items()}
        win = self.status("device", "0").get("frame") or 0
        sf = int(win) + int(3 * self.a.fps)
        commit = encode("commit", version=v, switch_frame=sf, sha256=sha, t=time.time(), **bind,
                        sig=commit_signature(self.key, v, sf, sha, **bind))
        before = {p: self.rejected(*p) for p in self.parties()}
        for key, payload in bundles.items():
            self.put(key, payload)
        self.put(self.ks.rollout_commit(), commit)
        refused = wait_for(lambda: all(self.grew(r, {"wrong_system": 2}, before[(r, i)], i)
                                       for r, i in self.parties()), 15)
        self.sleep(max(0.0, (sf - win) / self.a.fps - 1.0) + 2.0)  # past its switch frame
        took = [f"{r}/{i}" for r, i in self.parties()
                if self.status(r, i).get("version") == v or self.status(r, i).get("staged") == v]
        refusals = {f"{r}/{i}": {k: n - before[(r, i)].get(k, 0) for k, n in self.rejected(r, i).items()
                                 if n - before[(r, i)].get(k, 0) > 0} for r, i in self.parties()}
        with self.monitor._lock:
            forged_frames = sum(1 for r in self.monitor.preds.values() if r[0] == v)
        accepted += len(took) + int(forged_frames > 0)
        out["other_system"] = {"version": v, "system": bind["system"], "switch_frame": sf,
                               "all_refused_bundle_and_commit_as_wrong_system": refused, "parties_took_it": took,
                               "frames_decoded_with_it": forged_frames, "refusals_grown": refusals}
        out["accepted"] = accepted
        self.injections["replayed_bundle"] = out
        self.note("inject_replay", **out)

    def ev_disk_full(self) -> None:
        if self.fs_error:
            self.disk_full = f"skipped: {self.fs_error}"
            self.note("disk_full", skipped=self.fs_error)
            return
        before = self.rejected("adapter")
        wb = (self.status("adapter").get("counters") or {}).get("write_errors", 0)
        filler = self.mnt / "filler"
        t = time.time()
        n = fill(filler)
        self.note("disk_full", filled_bytes=n, free_bytes=shutil.disk_usage(self.mnt).free)
        failed = wait_for(lambda: (self.status("adapter").get("counters") or {}).get("write_errors", 0) > wb, 20)
        self.sleep(max(0.0, 3.0 - (time.time() - t)))
        held = time.time() - t
        filler.unlink()
        c = self.status("adapter").get("counters") or {}
        self.disk_full = {"tmpfs_mib": self.a.tmpfs_mib, "filled_bytes": n, "held_s": round(held, 2),
                          "adapter_write_errors": c.get("write_errors", 0) - wb,
                          "store_write_failed_refusals": self.rejected("adapter").get("store_write_failed", 0)
                          - before.get("store_write_failed", 0),
                          "a_write_failed": failed}
        self.note("disk_freed", **self.disk_full)
        off = c.get("offers", 0)
        resumed = wait_for(lambda: (self.status("adapter").get("counters") or {}).get("offers", 0) > off + self.K, 30)
        self.disk_full["collection_resumed"] = resumed
        snap = self.read_store("after the disk was freed (adapter running)")
        self.note("store_read", records=snap["records"], complete=snap["complete"])

    def ev_adapter_kill(self, lose_state: bool = False) -> None:
        name = "adapter"
        v_before = self.current_version()
        old = self.kill(name)
        self.note("kill", party=name, pid=old, signal="SIGKILL")
        snap = self.read_store("adapter killed")
        self.note("store_read", records=snap["records"], complete=snap["complete"])
        if not lose_state and self.victim is None:
            info = self.corrupt_one_record(snap)
            self.injections["corrupted_record"] = info
            self.note("corrupt_record", **info)
        if lose_state:
            p = self.state / "state.json"
            with open(p, "r+b") as fh:  # a torn write: the file ends in the middle
                data = fh.read()
                fh.seek(0)
                fh.truncate()
                fh.write(data[: max(1, len(data) // 2)])
            self.note("state_json_torn", bytes_before=len(data))
        self.sleep(self.rng.uniform(1.0, 3.0))
        t = time.time()
        c = self.start(name)
        self.note("restart", party=name, pid=c.pid)
        label = "adapter (state.json lost)" if lose_state else "adapter"

        def check(t0: float) -> bool:
            a = self.monitor.adapter or {}
            up = bool(self.monitor.alive.ids("adapter")) and a.get("t", 0) >= t0 and self.complete_since(t0, None)
            if lose_state:  # back on a version at least as new as before (it adapts again)
                return up and a.get("version", 0) >= max(1, v_before)
            return up and a.get("version") == v_before and (
                a.get("state") != "collecting" or (self.status("adapter").get("counters") or {}).get("offers", 0) > 0)

        self.track(label, c.pid, t, check)

    # -- main -----------------------------------------------------------------------------------
    def readapt(self) -> bool:
        return self.a.readapt == "on" or (self.a.readapt == "auto" and self.a.minutes * 60 >= 300)

    def schedule(self) -> list[tuple[float, str, Callable[[], None]]]:
        D, r = self.a.minutes * 60, self.rng
        ev = [(r.uniform(0.03, 0.07) * D, "forged_frame", self.ev_forged_frame),
              (r.uniform(0.08, 0.12) * D, "disk_full", self.ev_disk_full),
              (r.uniform(0.17, 0.23) * D, "adapter_kill", lambda: self.ev_adapter_kill(False))]
        later: list[tuple[str, Callable[[], None]]] = [
            ("device_kill", lambda: self.restart_after_kill(f"device-{self.rng.randrange(self.K)}")),
            ("server_kill", lambda: self.restart_after_kill("server")),
            ("router_kill", lambda: self.restart_after_kill("router")),
            ("forged_status", self.ev_forged_status)]
        r.shuffle(later)
        readapt = self.readapt()
        if readapt:
            later = [("adapter_kill_state_lost", lambda: self.ev_adapter_kill(True))] + later
        later.append(("replay", self.ev_replay))  # last: after the second rollout, if there is one
        lo, hi = 0.5 * D, 0.92 * D
        w = (hi - lo) / len(later)
        for i, (n, fn) in enumerate(later):
            ev.append((lo + i * w + r.uniform(0, 0.3 * w), n, fn))
        return ev

    def run(self) -> dict:
        D = self.a.minutes * 60
        self.up()
        self.t_stream = time.time()
        self.note("streaming", devices=self.K, fps=self.a.fps, adapt_after=self.adapt_after, port=self.port)
        plan = self.schedule()
        self.plan = [(round(t, 1), n) for t, n, _ in plan]
        for t, name, fn in plan:
            self.until(t)
            if name == "replay" and self.readapt():  # wait (bounded) for the second rollout to be live
                wait_for(lambda: self.current_version() >= 2, 120)
            self.settle()
            fn()
        self.until(D)
        end = time.time() + self.a.recovery_timeout
        while self.pending and time.time() < end:
            self.sleep(0.5)
        self.poll_recovery()
        return self.finish()

    def stop_all(self) -> None:
        order = [n for n in self.procs if n.startswith("device-")] + ["server", "adapter", "router"]
        for n in order:
            c = self.procs.get(n)
            if c is not None:
                c.stop(15)

    def finish(self) -> dict:
        t_end = self.now()
        summ = self.monitor.summary()
        with self.lock:
            incarnations = {f"{r}/{i}/pid{p}": {"version": m.get("version"), "counters": m.get("counters"),
                                                "rejected": m.get("rejected")}
                            for (r, i, p), m in sorted(self.by_pid.items())}
            server_mism = sum((m.get("counters") or {}).get("mismatched", 0)
                              for (r, _, _), m in self.by_pid.items() if r == "server")
        final_status = {f"{r}/{i}": {"version": self.status(r, i).get("version")} for r, i in self.parties()}
        adapter_final = dict(self.monitor.adapter or {})
        self.stop_all()
        snap = self.read_store("end of the run (every process stopped)")
        self.note("store_read", records=snap["records"], complete=snap["complete"])
        victim_frame = self.victim[0] if self.victim else None
        acked = set().union(*[s.get("_complete", set()) for s in self.snapshots]) - {victim_frame}
        present = snap.get("_complete", set())
        lost = sorted(acked - present)
        acked_rec = set().union(*[s.get("_keys", set()) for s in self.snapshots]) - {self.victim}
        present_rec = snap.get("_keys", set())
        lost_rec = acked_rec - present_rec
        lost_rec_of_complete = sorted(k for k in lost_rec if k[0] in acked)
        adapter_stats = {}
        try:
            adapter_stats = json.loads((self.stats_dir / "adapter.json").read_text())
        except (OSError, ValueError):
            pass
        with self.lock:
            committed = dict(self.committed)
        forged = (self.injections.get("forged_frame", {}).get("accepted", 0)
                  + self.injections.get("forged_status", {}).get("accepted", 0)
                  + self.injections.get("replayed_bundle", {}).get("accepted", 0))
        missing = [n for n in ("forged_frame", "forged_status", "replayed_bundle") if n not in self.injections]
        return {
            "bench": "faults", "minutes": self.a.minutes, "seed": self.a.seed, "devices": self.K, "fps": self.a.fps,
            "adapt_after": self.adapt_after, "stream_seconds": t_end,
            "acknowledged_samples": len(acked), "present_samples": len(acked & present),
            "lost_samples": lost[:50],
            "acknowledged_records": len(acked_rec), "present_records": len(acked_rec & present_rec),
            "lost_records_of_complete_samples": lost_rec_of_complete[:50],
            "lost_records_of_incomplete_frames": len(lost_rec) - len(lost_rec_of_complete),
            "corrupted_record": self.injections.get("corrupted_record"),
            "corrupted_record_dropped": (self.victim not in present_rec) if self.victim else None,
            "store": {k: v for k, v in adapter_stats.items() if k in (
                "offers", "samples", "duplicates", "corrupt_records", "write_errors", "incomplete_frames",
                "evicted_incomplete", "refused_full")},
            "store_readings": [{k: v for k, v in s.items() if not k.startswith("_")} for s in self.snapshots],
            "mismatched_version_frames": max(summ["mismatched_version_frames"], server_mism),
            "mismatched_version_frames_by": {"monitor": summ["mismatched_version_frames"], "server": server_mism},
            "rollouts_completed": len(committed),
            "committed_versions": {str(v): round(t - self.t_stream, 1) for v, t in sorted(committed.items())},
            "forged_accepted": forged + len(missing), "injections_missing": missing,
            "injections": self.injections,
            "recovery_seconds": self.recovery,
            "disk_full": self.disk_full,
            "frames": {k: summ[k] for k in ("frames_decoded", "frames_incomplete", "duplicate_predictions",
                                            "latency_ms_p50", "latency_ms_p99", "throughput_fps")},
            "versions": [{k: v.get(k) for k in ("version", "frames", "complete", "first_frame", "last_frame")}
                         for v in summ["versions"]],
            "final_versions": final_status, "adapter_final": {k: adapter_final.get(k) for k in ("state", "version", "detail")},
            "counters": {"by_incarnation": incarnations, "monitor_rejected": self.monitor.rejects.snapshot()},
            "plan": self.plan, "timeline": self.timeline,
        }

    def close(self) -> None:
        for c in self.procs.values():
            c.signal(signal.SIGTERM)
        for c in self.procs.values():
            c.stop(10)
        for obj in (getattr(self, "rollout_sub", None), self.monitor):
            try:
                if obj is not None:
                    (obj.undeclare if hasattr(obj, "undeclare") else obj.close)()
            except Exception:  # noqa: BLE001
                pass
        if self.session is not None:
            self.session.close()
        if not self.fs_error:
            subprocess.run(["umount", "-l", str(self.mnt)], check=False, capture_output=True, timeout=30)


def table(r: dict) -> str:
    rows = [("acknowledged samples / present", f"{r['acknowledged_samples']} / {r['present_samples']}"),
            ("acknowledged records / present", f"{r['acknowledged_records']} / {r['present_records']}"),
            ("corrupted record dropped (only it)", str(r["corrupted_record_dropped"])),
            ("mismatched version frames", str(r["mismatched_version_frames"])),
            ("rollouts completed", f"{r['rollouts_completed']} (versions {', '.join(r['committed_versions']) or '-'})"),
            ("forged accepted", str(r["forged_accepted"])),
            ("disk full", r["disk_full"] if isinstance(r["disk_full"], str) else
             f"{r['disk_full']['adapter_write_errors']} failed writes, held {r['disk_full']['held_s']} s")]
    for p, s in r["recovery_seconds"].items():
        rows.append((f"recovery: {p}", "NOT RECOVERED" if s is None else f"{s:.1f} s"))
    rows += [("frames decoded / incomplete", f"{r['frames']['frames_decoded']} / {r['frames']['frames_incomplete']}"),
             ("load average before / after", f"{r['machine']['loadavg_before']} / {r['machine']['loadavg_after']}")]
    w = max(len(a) for a, _ in rows)
    return "\n".join([f"fault injection: {r['minutes']:g} min, seed {r['seed']}", "-" * (w + 30)]
                     + [f"{a:<{w}}  {b}" for a, b in rows])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--devices", type=int, default=4)
    ap.add_argument("--fps", type=float, default=2.0)
    ap.add_argument("--adapt-after", type=int, default=None, help="default: 25 %% of the run's frames")
    ap.add_argument("--adapt-epochs", type=int, default=2)
    ap.add_argument("--finetune-epochs", type=int, default=1)
    ap.add_argument("--readapt", choices=("auto", "on", "off"), default="auto",
                    help="the second rollout (adapter crash with state.json lost); auto: with >= 5 minutes")
    ap.add_argument("--tmpfs-mib", type=int, default=24)
    ap.add_argument("--recovery-timeout", type=float, default=120.0)
    ap.add_argument("--startup-timeout", type=float, default=240.0)
    ap.add_argument("--keep", type=Path, help="copy the logs and stats here")
    a = ap.parse_args(argv)
    if not (0.5 <= a.minutes <= 120 and 2 <= a.devices <= 8 and 0 < a.fps <= 10 and 8 <= a.tmpfs_mib <= 1024):
        raise SystemExit("bounds: 0.5..120 minutes, 2..8 devices, fps <= 10, tmpfs 8..1024 MiB")
    info = machine()
    info["uptime_before"] = uptime()
    t_wall = time.time()
    with tempfile.TemporaryDirectory(prefix="faults-") as tmp:
        f = Faults(a, Path(tmp))
        try:
            f.setup()
            result = f.run()
        finally:
            f.close()
            if a.keep:
                shutil.rmtree(a.keep, ignore_errors=True)
                a.keep.mkdir(parents=True)
                for d in ("logs", "stats"):
                    if (Path(tmp) / d).exists():
                        shutil.copytree(Path(tmp) / d, a.keep / d)
    info["loadavg_after"] = loadavg()
    info["uptime_after"] = uptime()
    result["machine"] = info
    result["wall_seconds"] = round(time.time() - t_wall, 1)
    result["date_utc"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(t_wall))
    result["command"] = "python bench/faults.py " + " ".join(sys.argv[1:] if argv is None else argv)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(result, indent=1, default=str) + "\n")
    print(table(result))
    ok = (result["acknowledged_samples"] == result["present_samples"] and result["mismatched_version_frames"] == 0
          and result["forged_accepted"] == 0 and result["rollouts_completed"] >= 1
          and all(v is not None for v in result["recovery_seconds"].values()))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

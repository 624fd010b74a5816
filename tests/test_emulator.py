"""The distributed emulator end to end: real processes, real Zenoh sessions on 127.0.0.1 (a free
port per network, multicast scouting off), no mock of the transport.

* ``up`` on a tiny slice of the built-in data: frames decoded, one live redeploy, accuracy up,
  nothing lost, nothing decoded across versions;
* one running system (router, server, adaptation service, 4 devices as separate process
  groups) through faults: garbage on every key each process subscribes to, a mis-signed
  rollout, a device killed and restarted, the adaptation service killed during collection and
  restarted, the router killed and restarted.

Every wait is bounded (generous timeouts for a loaded 2-core machine); every process group
started here is killed in a ``finally``.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from edge_emulator.transport.weights import commit_signature
from edge_emulator.emulator.procs import Child, child_env, wait_port
from edge_emulator.transport import KeySpace, ZenohConfig, encode, free_port, open_session, pack_bundle
from _wait import wait_for

pytestmark = pytest.mark.slow

SOURCE_SNR = 20.0
# The tests use what a fresh clone has: a random-init resnet18 on a tiny built-in slice. Its features
# carry little across the built-in domains, so the end-to-end run adapts to a *channel* shift of the
# source domain's stream (links at -6 dB instead of 20 dB: the source model loses ~25 points there,
# DASEIN step 2 at the estimated SNR wins them back). `make demo` shows the domain shift (render ->
# clutter) with the ImageNet MobileNetV2 when that file is available offline.
TARGET_SNR = "-6"


@pytest.fixture(scope="module")
def ckpt(builtin_small, tmp_path_factory) -> Path:
    """A small source model: resnet18 (random init), trained on 'render' at 20 dB."""
    from edge_emulator.config import TrainConfig
    from edge_emulator.training.run import run_train

    out = tmp_path_factory.mktemp("emu") / "source"
    run_train(data=str(builtin_small), source="render", out=out, backbone="resnet18", weights="none",
              snr_db=[SOURCE_SNR] * 4, train_cfg=TrainConfig(epochs=20, seed=0), show_progress=False)
    return out


# --------------------------------------------------------------------------- up, end to end
@pytest.mark.parametrize("replay", [False, True], ids=["cameras", "replayed"])
def test_up_end_to_end(ckpt, builtin_small, tmp_path, replay):
    """Four camera processes, or four replayed devices in two processes (edge-emu device --replay):
    the same run, the same report."""
    from edge_emulator.emulator.up import UpOptions, run_up

    out = tmp_path / "up"
    lines: list[str] = []
    r = run_up(UpOptions(devices=4, checkpoint=ckpt, data=str(builtin_small), target="render", fps=4.0,
                         duration=150.0, adapt_after=30, after_redeploy=12.0, link_snr=TARGET_SNR,
                         adapt_epochs=20, finetune_epochs=10, out=out, live=False, startup_timeout=240,
                         replay=replay, replay_procs=2 if replay else None),
               say=lines.append)
    assert r["replay"] is replay and r["device_processes"] == (2 if replay else 4)
    stages = r["stage_latency_ms"]  # where a frame's time goes, per stage (a replayed device has no camera)
    assert set(stages) == ({"compressor", "transport", "server"} | (set() if replay else {"capture", "backbone"}))
    assert all(0 <= v["p50"] <= v["p99"] for v in stages.values()), stages
    assert Path(r["report_path"]).is_file()
    on_disk = json.loads(Path(r["report_path"]).read_text())
    for field in ("devices", "frames_sent", "frames_decoded", "frames_incomplete", "frames_lost",
                  "mismatched_version_frames", "versions", "accuracy_before", "accuracy_after", "redeploy_seconds",
                  "latency_ms_p50", "latency_ms_p99", "throughput_fps", "rejected_messages"):
        assert field in on_disk, field
    assert r["devices"] == 4 and set(r["frames_sent"]) == {"0", "1", "2", "3"}
    assert r["frames_decoded"] > 60
    assert [v["version"] for v in r["versions"]] == [0, 1], r["versions"]
    assert r["redeploy_seconds"] is not None
    assert [(ro["version"], ro["failed"]) for ro in r["rollouts"]] == [(1, None)], r["rollouts"]
    assert r["frames_lost"] == 0
    assert r["mismatched_version_frames"] == 0
    assert r["accuracy_after"] > r["accuracy_before"], (r["accuracy_before"], r["accuracy_after"])
    assert r["rejected_messages"]["total"] == 0, r["rejected_messages"]
    # the adaptation ran at the SNR the server estimated from the received power (-6 dB set)
    adapt = r["versions"][1]["adaptation"]
    assert adapt["snr_target_source"] == "server estimate"
    assert all(abs(s + 6.0) < 1.5 for s in adapt["snr_target"]), adapt["snr_target"]
    assert not r["crashed"]
    # no process of the run is left
    for f in (out / "stats").glob("*.json"):
        pid = json.loads(f.read_text())["pid"]
        assert not _pid_alive(pid), f"{f.name}: pid {pid} still alive"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is not alive
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except OSError:
        return False


# --------------------------------------------------------------------------- faults
class Emu:
    """router + server + adapter + K devices as separate process groups, plus an observer."""

    def __init__(self, ckpt: Path, data: str, root: Path, K: int = 4, fps: float = 3.0) -> None:
        self.ckpt, self.data, self.root, self.K, self.fps = ckpt, data, root, K, fps
        self.port = free_port()
        self.ep = f"tcp/127.0.0.1:{self.port}"
        self.key = os.urandom(32)
        self.env = child_env(self.key.hex())
        self.ks = KeySpace("faults")
        self.t0 = float(int(time.time()))
        self.procs: dict[str, Child] = {}
        self.session = self.monitor = None
        self.restarts = 0

    def common(self) -> list[str]:
        return ["--connect", self.ep, "--system", self.ks.system]

    def start(self, name: str) -> Child:
        self.restarts += 1
        log = self.root / "logs" / f"{name}.{self.restarts}.log"
        stats = ["--stats", str(self.root / "stats" / f"{name}.json")]
        if name == "router":
            args = ["router", "--listen", self.ep, "--system", self.ks.system]
        elif name == "server":
            args = ["server", "--checkpoint", str(self.ckpt), "--deadline-ms", "700", *stats, *self.common()]
        elif name == "adapter":  # never adapts here: it keeps collecting through every fault
            args = ["adapter", "--checkpoint", str(self.ckpt), "--state-dir", str(self.root / "adapter-state"),
                    "--adapt-after", "1000000", "--data", self.data, *stats, *self.common()]
        else:
            k = name.split("-")[1]
            args = ["device", "--checkpoint", str(self.ckpt), "--index", k, "--fps", str(self.fps),
                    "--t0", str(self.t0), "--link-snr", "0", "--data", self.data, "--domain", "clutter", *stats,
                    *self.common()]
        c = Child(name, args, log, self.env).start()
        self.procs[name] = c
        return c

    def up(self) -> None:
        from edge_emulator.emulator.monitor import Monitor

        self.start("router")
        assert wait_port("127.0.0.1", self.port, 30, self.procs["router"].alive), self.procs["router"].tail()
        self.session = open_session(ZenohConfig(connect=[self.ep]))
        self.monitor = Monitor(self.session, self.ks, self.K)
        for n in ["server", "adapter"] + [f"device-{k}" for k in range(self.K)]:
            self.start(n)
        ok = wait_for(lambda: self.all_up() and self.monitor.n_predictions() > 5, 240, 0.2)
        assert ok, self.diagnose()

    def ensure_up(self) -> None:
        """Restart whatever an earlier (failed) test left dead, so failures do not cascade."""
        dead = [n for n, c in self.procs.items() if not c.alive()]
        for n in dead:
            self.start(n)
        if dead:
            if "router" in dead:
                assert wait_port("127.0.0.1", self.port, 30, self.procs["router"].alive)
            assert wait_for(self.all_up, 120), self.diagnose()

    def all_up(self) -> bool:
        s = self.monitor.snapshot()
        return len(s["devices_up"]) == self.K and s["server_up"] and bool(self.monitor.alive.ids("adapter"))

    def status(self, role: str, pid: str = "0") -> dict:
        return self.monitor.status_of(role, pid) or {}

    def stats(self, name: str) -> dict:
        try:
            return json.loads((self.root / "stats" / f"{name}.json").read_text())
        except (OSError, ValueError):
            return {}

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def diagnose(self) -> str:
        return "\n".join(f"--- {n} (alive={c.alive()}):\n{c.tail(8)}" for n, c in self.procs.items())

    def stop(self) -> None:
        for c in self.procs.values():
            c.signal(signal.SIGTERM)
        for c in self.procs.values():
            c.stop(10)
        if self.monitor is not None:
            self.monitor.close()
        if self.session is not None:
            self.session.close()


@pytest.fixture(scope="module")
def emu_system(ckpt, builtin_small, tmp_path_factory):
    e = Emu(ckpt, str(builtin_small), tmp_path_factory.mktemp("faults"))
    try:
        e.up()
        yield e
    finally:
        e.stop()
        for n, c in e.procs.items():
            assert not c.alive(), f"{n} survived"


@pytest.fixture()
def emu(emu_system):
    emu_system.ensure_up()
    return emu_system


def _predicted_since(emu: Emu, t: float) -> list[int]:
    with emu.monitor._lock:
        return sorted(f for f, r in emu.monitor.preds.items() if r[7] >= t)


def test_garbage_on_every_key_is_refused_and_counted(emu: Emu):
    ks, a_out, a_in = emu.ks, 51, 512
    now = time.time()
    base = dict(frame=5, device=0, version=0, t_capture=now, t_send=now)
    z = np.ones(a_out, np.float32)
    f = np.ones(a_in, np.float16)
    nan = z.copy()
    nan[0] = np.nan
    generic = [b"\x00garbage\xff", encode("features", **base, z=z)[:-9]]  # garbage, truncated
    per_key = {
        ks.features(0): generic + [encode("features", **base, z=np.ones(a_out + 3, np.float32)),
                                   encode("features", **base, z=nan),
                                   encode("features", **{**base, "version": 42}, z=z),
                                   encode("features", **{**base, "device": 17}, z=z)],
        ks.offer(1): generic + [encode("offer", **{**base, "device": 1}, f=np.ones(a_in + 1, np.float16), t=now),
                                encode("offer", **{**base, "device": 1}, f=np.full(a_in, np.nan, np.float16), t=now),
                                encode("offer", **{**base, "device": 1, "version": 42}, f=f, t=now),
                                encode("offer", **{**base, "device": 9}, f=f, t=now)],
        ks.snr(): generic + [encode("snr", t=now, snr_db=[1.0, 2.0])],
        ks.rollout_commit(): generic + [encode("commit", version=42, switch_frame=1, sha256={})],
        ks.rollout_server(3): generic,
        ks.rollout_device(3, 0): generic,
        ks.adapter_status(): generic,
        ks.predictions(): generic,
        f"{ks.prefix}/status/device/0": generic,
    }
    before = {n: dict(emu.status(*n.split("/"))["rejected"] if emu.status(*n.split("/")) else {})
              for n in ("server/0", "adapter/0", "device/0")}
    for key, payloads in per_key.items():
        for p in payloads:
            emu.put(key, p)
    # weights signed with a wrong key, for the server and for device 0, then a commit for them
    other = b"not-the-system-key-0123456789abcdef"
    from edge_emulator.checkpoint import load_checkpoint

    system, _ = load_checkpoint(emu.ckpt, with_extractor=False)
    emu.put(ks.rollout_server(5), pack_bundle(system.decoder.state_dict(), version=5, party="server", key=other))
    from edge_emulator.device.core import device_state

    emu.put(ks.rollout_device(5, 0), pack_bundle(device_state(system, 0), version=5, party="device/0", key=other))
    emu.put(ks.rollout_commit(), encode("commit", version=5, switch_frame=0, sha256={}, t=now,
                                        sig=commit_signature(other, 5, 0, {})))

    def grew(name: str, n: int) -> bool:
        s = emu.status(*name.split("/"))
        return bool(s) and sum(s["rejected"].values()) - sum(before[name].values()) >= n

    # server: 6 features + 2 bundle + 3 commit payloads (garbage, truncated, unsigned) + wrong-HMAC bundle + commit
    assert wait_for(lambda: grew("server/0", 6 + 2 + 3 + 2), 30), emu.status("server")
    assert wait_for(lambda: grew("adapter/0", 6 + 3 + 2), 30), emu.status("adapter")  # offers, snr, status
    assert wait_for(lambda: grew("device/0", 2 + 3 + 2 + 2), 30), emu.status("device")  # bundle, commit, status, hmac
    srv = emu.status("server")["rejected"]
    for reason in ("not_msgpack", "wrong_shape", "non_finite", "unknown_version", "unknown_device",
                   "bad_signature", "no_signature"):
        assert srv.get(reason, 0) >= 1, (reason, srv)
    ad = emu.status("adapter")["rejected"]
    for reason in ("wrong_shape", "non_finite", "unknown_version", "unknown_device"):
        assert ad.get(reason, 0) >= 1, (reason, ad)
    assert emu.status("device", "0")["rejected"].get("bad_signature", 0) >= 1
    assert emu.monitor.rejects.total >= 2  # the observer's own keys
    # nobody crashed, the old version stays in service, the stream goes on
    t = time.time()
    assert wait_for(lambda: len(_predicted_since(emu, t)) >= 6, 60), emu.diagnose()
    assert all(c.alive() for c in emu.procs.values()), emu.diagnose()
    assert emu.status("server")["version"] == 0 and emu.status("device", "0")["version"] == 0
    assert emu.status("server").get("staged") is None
    frames = _predicted_since(emu, t)
    with emu.monitor._lock:
        recent = [emu.monitor.preds[f][0] for f in frames]
    assert set(recent) == {0}


def test_device_killed_and_restarted(emu: Emu):
    victim = emu.procs["device-2"]
    victim.signal(signal.SIGKILL)
    victim.proc.wait(10)
    t_kill = time.time()

    def incomplete_without_2() -> list:
        with emu.monitor._lock:
            return [f for f, r in emu.monitor.preds.items() if r[7] >= t_kill and not r[3]]

    # the server keeps decoding, flagging frames without device 2's view as incomplete
    assert wait_for(lambda: len(incomplete_without_2()) >= 5, 60), emu.diagnose()
    assert wait_for(lambda: emu.status("server")["counters"]["incomplete"] >= 5, 10)  # its own count agrees
    emu.start("device-2")
    assert wait_for(lambda: "2" in emu.monitor.alive.ids("device"), 120), emu.diagnose()
    t_back = time.time()

    def complete_again() -> bool:
        with emu.monitor._lock:
            return sum(1 for f, r in emu.monitor.preds.items() if r[7] >= t_back and r[3]) >= 5

    assert wait_for(complete_again, 60), emu.diagnose()


def test_adapter_killed_during_collection_loses_nothing(emu: Emu):
    assert wait_for(lambda: (emu.status("adapter").get("counters") or {}).get("offers", 0) >= 8, 60)
    victim = emu.procs["adapter"]
    victim.signal(signal.SIGKILL)
    victim.proc.wait(10)
    state = emu.root / "adapter-state"
    from edge_emulator.adapter.store import OFFERS_FILE, OfferStore

    # what it had collected (every record it counted was committed before counting)
    before = OfferStore(state / OFFERS_FILE, 4, 512, readonly=True).keys()
    assert len(before) >= 8
    emu.start("adapter")
    assert wait_for(lambda: bool(emu.monitor.alive.ids("adapter")), 120), emu.diagnose()
    assert wait_for(lambda: (emu.status("adapter").get("counters") or {}).get("offers", 0) > len(before), 60)
    after = OfferStore(state / OFFERS_FILE, 4, 512, readonly=True).keys()
    assert before <= after, f"lost {len(before - after)} collected samples"


def test_router_killed_and_restarted(emu: Emu):
    emu.procs["router"].signal(signal.SIGKILL)
    emu.procs["router"].proc.wait(10)
    time.sleep(1.0)
    emu.start("router")
    assert wait_port("127.0.0.1", emu.port, 30, emu.procs["router"].alive), emu.procs["router"].tail()
    t = time.time()
    # every client reconnects by itself; the stream resumes (complete frames from all 4 devices)
    def resumed() -> bool:
        with emu.monitor._lock:
            return sum(1 for f, r in emu.monitor.preds.items() if r[7] >= t and r[3]) >= 5

    assert wait_for(resumed, 90), emu.diagnose()
    assert wait_for(emu.all_up, 30)
    assert all(c.alive() for c in emu.procs.values()), emu.diagnose()

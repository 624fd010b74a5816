"""Continuous adaptation over real Zenoh on 127.0.0.1 (real processes, no mock of the transport).

Router, edge server, adaptation service (drift detection on, its default) and 4 replayed devices
following a signed link plan. After the initial round is live, the plan fades link 2 from the
source SNR to -15 dB. Without any operator action the adapter notices the channel drift, runs a
channel round (KD only, at the estimated SNRs), signs and rolls it out; the server decodes the
new version. Then link 2 fades on to -19 dB, below the CR policy's -16 dB: the next round rolls
out a larger CR (new compressor and decoder shapes, a new ``a_out`` on the wire), and again no
frame is decoded across versions (``mismatched`` stays 0) and every view fits its version.

A second run switches the replayed stream from render to clutter: the adaptation service's
feature test (the devices keep offering their backbone features) sees it and runs a domain round
on features collected after the drift, again with no operator action.
"""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from edge_emulator.emulator.procs import Child, child_env, wait_port
from edge_emulator.transport import KeySpace, ZenohConfig, encode, free_port, open_session
from _wait import wait_for

pytestmark = pytest.mark.slow

SOURCE_SNR = 20.0
FADED = -15.0
DEEP = -19.0
K = 4


@pytest.fixture(scope="module")
def ckpt(builtin_small, tmp_path_factory) -> Path:
    from edge_emulator.config import TrainConfig
    from edge_emulator.training.run import run_train

    out = tmp_path_factory.mktemp("drift") / "source"
    run_train(data=str(builtin_small), source="render", out=out, backbone="resnet18", weights="none",
              snr_db=[SOURCE_SNR] * K, train_cfg=TrainConfig(epochs=10, seed=0), show_progress=False)
    return out


class LiveStack:
    """A router on a free 127.0.0.1 port, a monitor session on it, and the processes a test starts
    (``start``); everything closed and stopped on exit (:func:`live_stack`)."""

    def __init__(self, tmp_path: Path, system: str) -> None:
        self.tmp_path, self.port = tmp_path, free_port()
        self.ep = f"tcp/127.0.0.1:{self.port}"
        self.key = os.urandom(32)
        self.env = child_env(self.key.hex())
        self.ks = KeySpace(system)
        self.common = ["--connect", self.ep, "--system", self.ks.system]
        self.fps, self.t0 = 4.0, float(int(time.time()))
        self.procs: dict[str, Child] = {}
        self.session = self.monitor = None

    def start(self, name: str, args: list[str]) -> None:
        self.procs[name] = Child(name, args, self.tmp_path / "logs" / f"{name}.log", self.env).start()

    def tails(self) -> str:
        return "\n".join(f"--- {n}\n{c.tail(25)}" for n, c in self.procs.items())


@contextmanager
def live_stack(tmp_path: Path, system: str):
    from edge_emulator.emulator.monitor import Monitor

    st = LiveStack(tmp_path, system)
    try:
        st.start("router", ["router", "--listen", st.ep, "--system", st.ks.system])
        assert wait_port("127.0.0.1", st.port, 30, st.procs["router"].alive), st.tails()
        st.session = open_session(ZenohConfig(connect=[st.ep]))
        st.monitor = Monitor(st.session, st.ks, K)
        yield st
    finally:
        if st.monitor is not None:
            st.monitor.close()
        if st.session is not None:
            st.session.close()
        for c in reversed(list(st.procs.values())):
            c.stop()


def test_a_link_fade_triggers_a_channel_round_rolled_out_by_itself(ckpt, builtin_small, tmp_path):
    from edge_emulator.emulator.scenario import plan_signature

    with live_stack(tmp_path, "drift") as st:
        key, ks, common, fps, t0, start, tails = st.key, st.ks, st.common, st.fps, st.t0, st.start, st.tails
        session, monitor, procs = st.session, st.monitor, st.procs
        data = str(builtin_small)
        start("server", ["server", "--checkpoint", str(ckpt), "--deadline-ms", "700", "--snr-window", "16",
                         "--stats", str(tmp_path / "server.json"), *common])
        start("adapter", ["adapter", "--checkpoint", str(ckpt), "--state-dir", str(tmp_path / "adapter-state"),
                          "--adapt-after", "12", "--adapt-epochs", "2", "--finetune-epochs", "3", "--data", data,
                          "--drift-hold", "3", "--drift-domain-hold", "60", "--cr-boost", "0.25", "--refresh-growth", "0",
                          "--stats", str(tmp_path / "adapter.json"), *common])
        start("devices", ["device", "--checkpoint", str(ckpt), "--replay", "--ids", f"0-{K - 1}", "--fps", str(fps),
                          "--t0", str(t0), "--link-snr", f"{SOURCE_SNR:g}", "--data", data, "--domain", "render",
                          "--link-plan", "--stats", str(tmp_path / "device.json"), *common])

        def adapter_info() -> dict:
            return (monitor.status_of("adapter", "0") or {}).get("info") or {}

        def rounds() -> list[dict]:
            return adapter_info().get("rounds") or []

        # the initial round, then the channel detector's reference on the live version
        assert wait_for(lambda: any(r["outcome"] == "committed" for r in rounds()), 400), tails()
        assert wait_for(lambda: (adapter_info().get("drift") or {}).get("channel", {}).get("ref_db", [None])[1]
                        is not None, 120), (adapter_info(), tails())
        assert [r["trigger"] for r in rounds()] == ["initial"]
        def fade(a: float, b: float) -> float:
            """The link plan fades link 2 from a to b dB (signed with the deployment's key, as `up --scenario` does)."""
            origin = time.time()
            msg = {"origin": origin, "schedule": f"2:0s={a:g},2s={b:g}", "base_db": [SOURCE_SNR] * K,
                   "domain_times": [0.0], "domain_names": ["render"]}
            session.put(ks.link_plan(), encode("link_plan", **msg, sig=plan_signature(key, msg, ks.system)))
            return origin

        def channel_round(n: int) -> dict | None:
            done = [r for r in rounds() if r["trigger"] == "channel" and r["outcome"] == "committed"]
            return done[n] if len(done) > n else None

        def server_on(v: int) -> bool:
            return (monitor.status_of("server", "0") or {}).get("version") == v

        origin = fade(SOURCE_SNR, FADED)
        assert wait_for(lambda: channel_round(0) is not None, 300), (rounds(), tails())
        r = channel_round(0)
        assert r["inputs"]["step"] == "kd" and r["version"] >= 2 and r["inputs"]["cr"] == pytest.approx(0.1)
        # link 2 at its level now; link 1 did not move: the SNR the live version was trained at (the
        # initial round's, from the server's pilot estimate)
        first = rounds()[0]["inputs"]["snr_db"]
        assert abs(first[0] - SOURCE_SNR) < 3.0, first
        assert abs(r["inputs"]["snr_db"][1] - FADED) < 3.0 and abs(r["inputs"]["snr_db"][0] - SOURCE_SNR) < 3.0, \
            (first, r["inputs"])
        assert r["started_at"] > origin
        # the server runs the round's version, and never decoded a frame across versions
        assert wait_for(lambda: server_on(r["version"]), 60), tails()
        srv = monitor.status_of("server", "0")
        a_out = srv["info"]["a_out"]
        assert srv["counters"]["mismatched"] == 0 and srv["counters"]["decoded"] > 0
        # deeper: the CR policy's larger CR, rolled out live
        assert wait_for(lambda: (adapter_info().get("drift") or {}).get("channel", {}).get("ref_db", [None])[1]
                        is not None, 120), (adapter_info(), tails())
        origin = fade(FADED, DEEP)
        assert wait_for(lambda: channel_round(1) is not None, 400), (rounds(), tails())
        r2 = channel_round(1)
        assert r2["inputs"]["step"] == "dasein" and r2["inputs"]["cr"] == 0.25 and r2["started_at"] > origin
        assert r2["inputs"]["a_out"] > a_out and r2["inputs"]["symbols_per_frame"] == K * r2["inputs"]["a_out"]
        assert wait_for(lambda: server_on(r2["version"]), 60), tails()
        srv = monitor.status_of("server", "0")
        assert srv["info"]["a_out"] == r2["inputs"]["a_out"]
        assert wait_for(lambda: (monitor.status_of("server", "0") or {}).get("frame", 0) > 0, 30)
        srv = monitor.status_of("server", "0")
        assert srv["counters"]["mismatched"] == 0, srv["counters"]
        assert not {k for k in srv.get("rejected", {}) if k in ("wrong_shape", "too_large")}, srv["rejected"]
        assert all(p.alive() for p in procs.values()), tails()


def test_a_domain_switch_is_seen_in_the_cameras_features_and_adapted_to_by_itself(ckpt, builtin_small, tmp_path):
    from edge_emulator.emulator.scenario import plan_signature

    with live_stack(tmp_path, "domain") as st:
        key, ks, common, fps, t0, start, tails = st.key, st.ks, st.common, st.fps, st.t0, st.start, st.tails
        session, monitor, procs = st.session, st.monitor, st.procs
        data = str(builtin_small)
        start("server", ["server", "--checkpoint", str(ckpt), "--deadline-ms", "700", *common])
        start("adapter", ["adapter", "--checkpoint", str(ckpt), "--state-dir", str(tmp_path / "adapter-state"),
                          "--adapt-after", "16", "--adapt-epochs", "2", "--finetune-epochs", "2", "--data", data,
                          "--drift-domain-hold", "5", "--refresh-growth", "0", *common])
        start("devices", ["device", "--checkpoint", str(ckpt), "--replay", "--ids", f"0-{K - 1}", "--fps", str(fps),
                          "--t0", str(t0), "--link-snr", f"{SOURCE_SNR:g}", "--data", data, "--domain", "render",
                          "--domains", "clutter", "--link-plan", *common])

        def adapter_info() -> dict:
            return (monitor.status_of("adapter", "0") or {}).get("info") or {}

        def committed(trigger: str) -> dict | None:
            done = [r for r in adapter_info().get("rounds") or [] if r["trigger"] == trigger and r["outcome"] == "committed"]
            return done[0] if done else None

        assert wait_for(lambda: committed("initial") is not None, 400), tails()
        # the feature test runs against the live version's training samples
        assert wait_for(lambda: ((adapter_info().get("drift") or {}).get("domain") or {}).get("features") is not None,
                        120), (adapter_info().get("drift"), tails())
        origin = time.time()
        msg = {"origin": origin, "schedule": f"1:0s={SOURCE_SNR:g}", "base_db": [SOURCE_SNR] * K,
               "domain_times": [0.0, 1.0], "domain_names": ["render", "clutter"]}
        session.put(ks.link_plan(), encode("link_plan", **msg, sig=plan_signature(key, msg, ks.system)))
        assert wait_for(lambda: committed("domain") is not None, 400), (adapter_info().get("rounds"), tails())
        r = committed("domain")
        assert r["started_at"] > origin and "cameras' features" in r["reason"], r
        assert r["inputs"]["step"] == "dasein" and r["inputs"]["n_target"] >= 16
        assert wait_for(lambda: (monitor.status_of("server", "0") or {}).get("version") == r["version"], 60), tails()
        srv = monitor.status_of("server", "0")
        assert srv["counters"]["mismatched"] == 0, srv["counters"]
        assert all(p.alive() for p in procs.values()), tails()

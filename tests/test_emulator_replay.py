"""The emulator under attack and faults (issue 9, Medium 4-6 and Low 11-12), in-process and fast
(one test with real processes):

4. replays across restarts: bundles and commits are bound to the system id, the base checkpoint
   and a rollout id; a party persists the highest version it accepted and refuses older ones;
5. a version number is never reused with other weights (the adapter's state is fsynced, versions
   present in ``rollout/`` are skipped; a party refuses ``version_conflict``);
6. a restarted party re-polls the rollout and reaches the current version;
11. clock skew: the adapter measures each party's lead from its frame ids, warns, and sizes the
    switch margin from it;
12. the SNR estimate is clamped and outliers are rejected.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from edge_emulator.config import SystemConfig
from edge_emulator.models import EdgeInferenceSystem
from edge_emulator.transport import BundleRejected, RejectCounter, WireError, encode

KEY = bytes(range(32))
K, A_IN, C = 4, 32, 5


def make_system(seed: int = 0) -> EdgeInferenceSystem:
    torch.manual_seed(seed)
    cfg = SystemConfig(num_classes=C, classes=[f"c{i}" for i in range(C)], num_devices=K, backbone="resnet18",
                       feature_dim=A_IN, cr=0.25, snr_db=[10.0] * K)
    s = EdgeInferenceSystem(cfg, None).eval()
    s.normalizer.fit(torch.randn(8, K, A_IN))
    return s


def status(role: str, pid: str, **kw) -> bytes:
    body = dict(role=role, id=pid, t=time.time(), pid=1, state="running", version=0)
    body.update(kw)
    return encode("status", **body)


def _reason(fn, *a, **kw) -> str | None:
    try:
        fn(*a, **kw)
    except WireError as e:
        return e.reason
    return None


@pytest.fixture()
def base_system():
    return make_system(0)


def make_adapter(state_dir: Path, system: EdgeInferenceSystem, system_id: str = "lab", **kw):
    from edge_emulator.adapter.core import AdapterCore
    from edge_emulator.cache import FeatureSet
    from edge_emulator.emulator.common import FrameClock

    src = FeatureSet(torch.randn(12, K, A_IN), torch.arange(12) % C, "src", system.cfg.classes)
    clock = kw.pop("clock", None) or FrameClock(fps=10.0, t0=time.time() - 1000.0)
    return AdapterCore(system, src, state_dir, key=KEY, rejects=RejectCounter(), adapt_after=3, clock=clock,
                       frame_window_s=kw.pop("frame_window_s", 10.0), system_id=system_id, **kw)


def rollout(core, seed: int, frame: int = 100) -> tuple[int, dict[str, bytes], bytes]:
    """A committed rollout of fresh weights: (version, bundles, commit)."""
    v = core.make_rollout(make_system(seed), {"snr_target": [0.0] * K, "n_target": 3})
    core.commit(v, frame)
    return v, core.bundles(v), core.commit_payload(v)


def device_vm(system, k: int, system_id: str | None, state_path: Path | None, base: str | None = None):
    from edge_emulator.device.core import device_state
    from edge_emulator.emulator.versioning import VersionManager, base_digest

    state = device_state(system, k)
    return VersionManager(f"device/{k}", KEY, {n: tuple(t.shape) for n, t in state.items()}, RejectCounter(),
                          initial_state=state, system=system_id,
                          base=base if base is not None else base_digest(system), state_path=state_path)


# --------------------------------------------------------------------------- 4. replays
def test_bundles_and_commits_of_another_deployment_are_refused(tmp_path, base_system):
    """An old v1 bundle and commit from another deployment (another system id, or another base
    checkpoint) never go live on a fresh party, though signed with the same key."""
    other_sys = make_adapter(tmp_path / "other-sys", base_system, system_id="elsewhere")
    other_base = make_adapter(tmp_path / "other-base", make_system(9), system_id="lab")
    for core, reason in ((other_sys, "wrong_system"), (other_base, "wrong_base")):
        v, bundles, commit = rollout(core, seed=3)
        vm = device_vm(base_system, 1, "lab", tmp_path / f"party-{reason}.json")
        with pytest.raises(BundleRejected) as e:
            vm.on_bundle(bundles["device/1"])
        assert e.value.reason == reason
        assert _reason(vm.on_commit, commit) == reason
        assert vm.staged is None and vm.active == 0 and vm.version_for(10 ** 6) == 0
        core.close()
    # the commit's binding is signed: changing its system id breaks the signature
    from edge_emulator.transport import decode

    mine = make_adapter(tmp_path / "mine", base_system)
    v, bundles, commit = rollout(mine, seed=4)
    msg = decode(commit, "commit")
    msg["system"] = "elsewhere"
    forged = encode("commit", **{k: x for k, x in msg.items() if k not in ("v", "kind")})
    vm = device_vm(base_system, 1, "lab", None)
    assert vm.on_bundle(bundles["device/1"]) == 1
    assert _reason(vm.on_commit, forged) == "bad_signature"
    assert vm.on_commit(commit) == 1  # the genuine one goes through
    mine.close()


def test_a_restarted_party_refuses_replays_of_versions_it_moved_past(tmp_path, base_system):
    """A party accepts v1, then v2; restarted (fresh process, same state file) it refuses the
    replayed v1 bundle and commit, takes v2 again (catching up), and refuses v2 with other
    weights (``version_conflict``)."""
    core = make_adapter(tmp_path / "adapter", base_system)
    v1, b1, c1 = rollout(core, seed=1, frame=100)
    core.finish(v1, time.time())
    v2, b2, c2 = rollout(core, seed=2, frame=200)
    assert (v1, v2) == (1, 2)
    state = tmp_path / "party" / "device-1.json"
    vm = device_vm(base_system, 1, "lab", state)
    assert vm.on_bundle(b1["device/1"]) == 1 and vm.on_commit(c1) == 1 and vm.advance(150) == 1
    assert vm.on_bundle(b2["device/1"]) == 2 and vm.on_commit(c2) == 2
    saved = json.loads(state.read_text())
    assert saved["version"] == 2 and saved["system"] == "lab" and saved["rollout"] == core.st["rollouts"][2]["rollout_id"]

    vm2 = device_vm(base_system, 1, "lab", state)  # the restarted party: active version 0 again
    assert vm2.active == 0 and vm2.floor == 2
    with pytest.raises(BundleRejected) as e:
        vm2.on_bundle(b1["device/1"])
    assert e.value.reason == "stale_version"
    assert _reason(vm2.on_commit, c1) == "stale_version"
    assert vm2.version_for(10 ** 6) == 0
    # the current rollout again: accepted (a restarted party catches up)
    assert vm2.on_bundle(b2["device/1"]) == 2 and vm2.on_commit(c2) == 2 and vm2.advance(250) == 2
    # version 2 with other weights (a wiped adapter, or a replay from elsewhere): refused
    other = make_adapter(tmp_path / "adapter2", base_system)
    other.st["published"] = 1
    v, b_other, c_other = rollout(other, seed=5)
    assert v == 2
    for target in (vm2, device_vm(base_system, 1, "lab", state)):
        with pytest.raises(BundleRejected) as e:
            target.on_bundle(b_other["device/1"])
        assert e.value.reason == "version_conflict"
    core.close()
    other.close()


# --------------------------------------------------------------------------- 5. versions never reused
def test_adapter_state_is_fsynced_file_and_directory(tmp_path, base_system, monkeypatch):
    import stat

    core = make_adapter(tmp_path / "adapter", base_system)
    synced: list[str] = []
    real = os.fsync

    def spy(fd):
        synced.append("dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file")
        return real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    core.save()
    assert "file" in synced and "dir" in synced, synced
    core.close()


def test_a_lost_state_file_never_reuses_a_version_and_parties_refuse_a_conflict(tmp_path, base_system):
    """state.json unreadable after v1 went out: the restarted adapter publishes v2, not another
    v1 (the v1 bundles on disk are untouched); and a party on v1 that is offered v1 with other
    weights refuses it as ``version_conflict`` (it never counts as acknowledged)."""
    state_dir = tmp_path / "adapter"
    core = make_adapter(state_dir, base_system)
    v1, b1, c1 = rollout(core, seed=1)
    core.finish(v1, time.time())
    core.close()
    (state_dir / "state.json").write_text('{"state": "committed", "vers')  # torn / unreadable
    core2 = make_adapter(state_dir, base_system)
    assert core2.st["published"] == 0 and core2.st["version"] == 0  # it forgot ...
    v = core2.make_rollout(make_system(2), {"snr_target": [0.0] * K, "n_target": 3})
    assert v == 2, "a version present in rollout/ was reused"  # ... but never reuses a version
    assert core2.bundles(1) == b1
    assert any(p.name.startswith("state.json.unreadable") for p in state_dir.iterdir())
    # rollout/ lost as well: a new v1 with other weights reaches a party on v1
    vm = device_vm(base_system, 0, "lab", None)
    assert vm.on_bundle(b1["device/0"]) == 1 and vm.on_commit(c1) == 1 and vm.advance(10 ** 6) == 1
    wiped = make_adapter(tmp_path / "wiped", base_system)
    v, b_new, c_new = rollout(wiped, seed=3)
    assert v == 1
    with pytest.raises(BundleRejected) as e:
        vm.on_bundle(b_new["device/0"])
    assert e.value.reason == "version_conflict"
    assert vm.active == 1 and vm.sha[1] == json.loads(__import__("msgpack").unpackb(b1["device/0"])["header"])["sha256"]
    # and the party's report of v1 (the old bundle) is no acknowledgement of the new v1
    assert _reason(wiped.on_status, status("device", "0", **vm.status()), "device", "0") == "ack_sha_mismatch"
    core2.close()
    wiped.close()


# --------------------------------------------------------------------------- 6. a restarted party re-polls
def _tiny_dataset(root: Path) -> Path:
    from PIL import Image

    rng = np.random.default_rng(0)
    for domain in ("src", "tgt"):
        for cls in ("a", "b"):
            d = root / domain / cls
            d.mkdir(parents=True)
            Image.fromarray(rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)).save(d / "0.png")
    return root


@pytest.mark.slow
def test_a_device_restarted_while_the_adapter_is_down_reaches_the_current_version(tmp_path):
    """v1 is committed; the adaptation service is down; device 0 (a real `edge-emu device`
    process) restarts and streams on v0. Within 5 s of the adaptation service's return it runs
    v1, with the bundle the service signed for it."""
    import zenoh

    from edge_emulator.adapter.main import rollout_query_handler
    from edge_emulator.cache import FeatureSet
    from edge_emulator.checkpoint import load_checkpoint, save_checkpoint
    from edge_emulator.emulator.procs import Child, child_env
    from edge_emulator.transport import KeySpace, ZenohConfig, decode, free_port, open_session, safe_callback
    from edge_emulator.adapter.core import AdapterCore

    data = _tiny_dataset(tmp_path / "data")
    torch.manual_seed(0)
    cfg = SystemConfig(num_classes=2, classes=["a", "b"], num_devices=4, backbone="resnet18", weights="none",
                       feature_dim=512, cr=0.0625, snr_db=[10.0] * 4)
    ckpt = save_checkpoint(tmp_path / "ckpt", EdgeInferenceSystem(cfg, None), extra={"source": "src"})
    base, _ = load_checkpoint(ckpt, with_extractor=False)
    new, _ = load_checkpoint(ckpt, with_extractor=False)
    with torch.no_grad():
        for p in new.parameters():
            p.add_(0.01)
    ks = KeySpace("repoll")
    src = FeatureSet(torch.randn(4, 4, 512), torch.arange(4) % 2, "src", ["a", "b"])
    core = AdapterCore(base, src, tmp_path / "adapter", key=KEY, rejects=RejectCounter(), adapt_after=3,
                       system_id=ks.system)
    v = core.make_rollout(new, {"snr_target": [0.0] * 4, "n_target": 3})
    core.commit(v, 100)
    core.finish(v, time.time())
    want = core.st["rollouts"][v]["sha256"]["device/0"]

    ep = f"tcp/127.0.0.1:{free_port()}"
    seen: dict = {}
    with open_session(ZenohConfig(mode="router", listen=[ep])) as _router, \
            open_session(ZenohConfig(connect=[ep])) as obs:
        def on_status(sample) -> None:
            m = decode(sample.payload, "status")
            seen.update(m, t_seen=time.time())

        sub = obs.declare_subscriber(f"{ks.prefix}/status/device/0", safe_callback(on_status, RejectCounter()))
        dev = Child("device-0", ["device", "--checkpoint", str(ckpt), "--index", "0", "--connect", ep, "--system",
                                 ks.system, "--data", str(data), "--domain", "tgt", "--fps", "2",
                                 # the clock started 2 min ago: the committed switch frame 100 (50 s at 2 fps)
                                 # is already past, so the device switches as soon as it has the bundle
                                 "--t0", str(float(int(time.time()) - 120)), "--wait-peers", "0", "--offer-every", "0",
                                 "--state-file", str(tmp_path / "device-0.json")],
                    tmp_path / "device-0.log", child_env(KEY.hex())).start()
        try:
            def wait(pred, timeout):
                end = time.monotonic() + timeout
                while time.monotonic() < end and dev.alive():
                    if pred():
                        return True
                    time.sleep(0.05)
                return pred()

            # the device is up and streaming on v0: the adapter is down, nothing to catch up with
            assert wait(lambda: seen.get("state") == "streaming" and seen.get("frame") is not None, 600), dev.tail()
            time.sleep(3.0)
            assert seen["version"] == 0
            # the adaptation service comes back (its queryable, its token, its status)
            q = obs.declare_queryable(ks.rollout_all(), safe_callback(rollout_query_handler(core, ks), RejectCounter()))
            token = obs.liveliness().declare_token(ks.alive("adapter", "0"))
            t_back = time.time()
            obs.put(ks.adapter_status(), encode("adapter_status", state="committed", version=v, t=t_back),
                    congestion_control=zenoh.CongestionControl.BLOCK)
            assert wait(lambda: seen.get("version") == v, 30), dev.tail()
            took = seen["t_seen"] - t_back
            assert seen["active_sha"] == want
            assert took < 5.0, f"v{v} reached {took:.1f} s after the adapter's return"
            print(f"device 0 on v{v} {took:.2f} s after the adapter's return")
            token.undeclare()
            q.undeclare()
        finally:
            dev.stop(20)
            sub.undeclare()
    core.close()


# --------------------------------------------------------------------------- 11. clock skew
def test_clock_skew_is_measured_from_frame_ids_warned_and_sizes_the_switch_margin(tmp_path, base_system, caplog):
    import logging

    from edge_emulator.emulator.common import FrameClock

    clock = FrameClock(fps=10.0, t0=time.time() - 1000.0)
    core = make_adapter(tmp_path / "adapter", base_system, clock=clock, frame_window_s=60.0)
    try:
        now = time.time()
        plain = core.switch_frame(0.5, now=now)
        assert plain == clock.frame_at(now + 0.5) + 1  # no skew known: the first frame due after 0.5 s
        with caplog.at_level(logging.WARNING, logger="edge_emulator.adapter.core"):
            for k in range(3):  # in step: their last frame is a little behind the adapter's clock
                core.on_status(status("device", str(k), frame=clock.frame_at(now) - 1), "device", str(k), now=now)
            core.on_status(status("server", "0", frame=clock.frame_at(now) - 4), "server", "0", now=now)
            assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
            # device 3's host clock runs 2 s ahead: so do its frame ids
            for dt in (0.0, 0.5, 1.0):
                core.on_status(status("device", "3", frame=clock.frame_at(now + dt + 2.0) - 1), "device", "3",
                               now=now + dt)
        off = core.clock_offsets()
        assert off["device/3"] == pytest.approx(2.0, abs=0.3), off  # a lower bound: within a frame and a report
        assert all(-0.6 < off[f"device/{k}"] < 0.05 for k in range(3)) and off["server"] < 0, off
        assert [r for r in caplog.records if "device/3" in r.getMessage() and "ahead" in r.getMessage()]
        assert len([r for r in caplog.records if r.levelno >= logging.WARNING]) == 1  # once, not on every report
        sf = core.switch_frame(0.5, now=now + 1.0)
        # the margin grew by device 3's lead: its frame F is still ahead of it when the commit lands
        assert sf >= clock.frame_at(now + 1.0 + 1.8 + 0.5) > plain + 10
        # and it is bounded: a party claiming a 25 s lead cannot push the switch beyond 10 s
        core.on_status(status("device", "2", frame=clock.frame_at(now + 25.0)), "device", "2", now=now)
        assert core.switch_frame(0.5, now=now) <= clock.frame_at(now) + 1 + 100
    finally:
        core.close()


def test_switch_margin_is_sized_from_the_measured_transport_latency(tmp_path, base_system):
    """Without --margin the commit names the first frame due more than 4 x the transport p90 the
    edge server reports (at least 0.1 s; 0.5 s until it has reported one)."""
    from edge_emulator.adapter.core import DEFAULT_MARGIN_S, MIN_MARGIN_S, PROPAGATION_SAFETY
    from edge_emulator.emulator.common import FrameClock

    clock = FrameClock(fps=25.0, t0=time.time() - 1000.0)
    core = make_adapter(tmp_path / "adapter", base_system, clock=clock, frame_window_s=60.0)
    try:
        now = time.time()
        assert core.propagation_margin() == DEFAULT_MARGIN_S
        assert core.switch_frame(None, now=now) == clock.frame_at(now + DEFAULT_MARGIN_S) + 1

        def server_reports(p90_ms):
            core.on_status(status("server", "0", info={"transport_ms": {"n": 100, "p50": 1.0, "p90": p90_ms, "p99": 3 * p90_ms}}),
                           "server", "0", now=now)

        server_reports(60.0)
        assert core.propagation_margin() == pytest.approx(PROPAGATION_SAFETY * 0.060)
        assert core.switch_frame(None, now=now) == clock.frame_at(now + PROPAGATION_SAFETY * 0.060) + 1
        server_reports(2.0)  # a fast loopback: the floor
        assert core.propagation_margin() == MIN_MARGIN_S
        assert clock.time_of(core.switch_frame(None, now=now)) > now + MIN_MARGIN_S
        server_reports(1e9)  # an absurd report changes nothing
        assert core.propagation_margin() == MIN_MARGIN_S
        assert core.switch_frame(0.5, now=now) == clock.frame_at(now + 0.5) + 1  # --margin given: used as is
    finally:
        core.close()


# --------------------------------------------------------------------------- 12. the SNR estimate
def test_snr_estimate_is_clamped_and_outliers_are_rejected(tmp_path, base_system):
    """One device sending high-power finite features does not steer the estimate anywhere: views
    no link could produce are left out (counted), the estimate is clamped to -20..40 dB; the
    adapter clamps the server's estimates too and uses the median of the recent ones."""
    from edge_emulator.server.core import ServerCore

    system = base_system
    a = system.cfg.a_out
    srv = ServerCore(system.cfg, system.decoder.state_dict(), key=KEY, rejects=RejectCounter(), deadline_s=0.05)
    rng = np.random.default_rng(0)
    t = time.time()
    for fr in range(120):
        for k in range(K):
            z = rng.standard_normal(a) * math.sqrt(1.0 + 1.0)  # 0 dB
            if k == 1:
                z = np.full(a, 1e3)  # power 1e6: -60 dB if taken at face value
            srv.on_features(encode("features", frame=fr, device=k, version=0, t_capture=t, t_send=t,
                                   z=z.astype(np.float32), label=None), k)
    est = srv.snr_estimates()
    assert est[1] is None and srv.counters["snr_outliers"] == 120  # never taken
    assert all(abs(est[k]) < 2.5 for k in (0, 2, 3)), est  # (a_out = 8 samples per view: a noisy estimate)
    for fr in range(120, 160):  # just under the outlier bound: clamped at -20 dB, not -22
        srv.on_features(encode("features", frame=fr, device=1, version=0, t_capture=t, t_send=t,
                               z=np.full(a, math.sqrt(160.0), np.float32), label=None), 1)
    assert srv.snr_estimates()[1] == pytest.approx(-20.0)
    # the adapter: a compromised estimate is clamped, one spike is ignored (median of the recent ones)
    core = make_adapter(tmp_path / "adapter", system)
    try:
        for _ in range(9):
            core.on_snr(encode("snr", t=time.time(), snr_db=[5.0, 5.0, 5.0, 5.0]))
        core.on_snr(encode("snr", t=time.time(), snr_db=[5.0, -500.0, 5.0, 200.0]))
        assert core.target_snr() == ([5.0, 5.0, 5.0, 5.0], "server estimate")
        for _ in range(20):
            core.on_snr(encode("snr", t=time.time(), snr_db=[5.0, -500.0, 5.0, 80.0]))
        snr, _ = core.target_snr()
        assert snr == [5.0, -20.0, 5.0, 40.0]  # clamped, however often it is sent
        assert core.rejects["snr_clamped"] >= 21
    finally:
        core.close()

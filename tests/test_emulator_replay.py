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
import os
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from edge_emulator.config import SystemConfig
from edge_emulator.models import EdgeInferenceSystem
from edge_emulator.transport import BundleRejected, RejectCounter, WireError, encode, pack_bundle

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
                       frame_window_s=10.0, system_id=system_id, **kw)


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

"""The adaptation service after losing ``state.json`` (found by bench/faults.py, issue 5/9).

Every party runs version 1; the adapter's ``state.json`` is torn; it restarts at version 0 with
its samples, adapts again and publishes version 2 (never 1 again). The parties stage version 2
and say so in their status, which also names their active version 1 and its bundle's SHA-256,
a version the adapter no longer has a record of. Before the fix the adapter refused each of
these statuses whole (``ack_sha_mismatch``: it could not match version 1's SHA-256), so it never
saw the acknowledgements of version 2 and the rollout failed at its timeout, for ever.
"""

from __future__ import annotations

import time

import torch

from edge_emulator.config import SystemConfig
from edge_emulator.models import EdgeInferenceSystem
from edge_emulator.transport import RejectCounter, encode

KEY = bytes(range(32))
K, A_IN, C = 4, 32, 5


def make_system(seed: int) -> EdgeInferenceSystem:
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


def test_after_losing_its_state_the_adapter_still_completes_the_next_rollout(tmp_path):
    from edge_emulator.adapter.core import AdapterCore
    from edge_emulator.cache import FeatureSet
    from edge_emulator.device.core import device_state
    from edge_emulator.emulator.common import FrameClock
    from edge_emulator.transport.weights import commit_signature
    from edge_emulator.emulator.versioning import VersionManager

    base = make_system(0)
    src = FeatureSet(torch.randn(12, K, A_IN), torch.arange(12) % C, "src", base.cfg.classes)
    clock = FrameClock(fps=10.0, t0=time.time() - 1000.0)
    parties = [("server", "0")] + [("device", str(k)) for k in range(K)]

    def party(role, pid):
        return "server" if role == "server" else f"device/{pid}"

    def state_of(system, role, pid):
        return system.decoder.state_dict() if role == "server" else device_state(system, int(pid))

    vms = {p: VersionManager(party(*p), KEY, {n: tuple(t.shape) for n, t in state_of(base, *p).items()},
                             RejectCounter()) for p in parties}

    def roll(core, new) -> int:
        v = core.make_rollout(new, {"snr_target": [0.0] * K, "n_target": 3})
        for p, vm in vms.items():
            vm.on_bundle(core.bundles(v)[party(*p)])
            core.on_status(status(*p, **vm.status()), *p)  # the acknowledgement
        t = time.time()
        assert core.rollout_step(parties, margin_s=0.5, ack_timeout_s=60.0, phase_since=t, now=t) == "committed"
        r = core.st["rollouts"][v]
        commit = encode("commit", version=v, switch_frame=r["switch_frame"], sha256=r["sha256"], t=time.time(),
                        sig=commit_signature(KEY, v, r["switch_frame"], r["sha256"]))
        for p, vm in vms.items():
            vm.on_commit(commit)
            vm.advance(r["switch_frame"])
            core.on_status(status(*p, **vm.status()), *p)
        assert core.rollout_step(parties, margin_s=0.5, ack_timeout_s=60.0, phase_since=t) == "finished"
        return v

    core = AdapterCore(base, src, tmp_path / "state", key=KEY, rejects=RejectCounter(), adapt_after=3, clock=clock)
    assert roll(core, make_system(1)) == 1
    core.close()
    p = tmp_path / "state" / "state.json"
    p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])  # torn
    core = AdapterCore(base, src, tmp_path / "state", key=KEY, rejects=RejectCounter(), adapt_after=3, clock=clock)
    try:
        assert core.st["version"] == 0 and core.st["rollouts"] == {}
        assert roll(core, make_system(2)) == 2  # the next unused version, acknowledged and live everywhere
        assert all(vm.active == 2 for vm in vms.values())
    finally:
        core.close()

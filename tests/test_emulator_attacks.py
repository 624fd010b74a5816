"""The emulator under attack and faults (issue 9, the High findings), in-process and fast.

1. the adaptation service's offer store: one damaged record costs that record only; a full disk
   never loses an acknowledged record, and a failed write is reported;
2. the edge server: a forged frame id outside the shared clock's window is refused and counted,
   and never makes honest views late;
3. the rollout's acknowledgements: who a status message is from comes from its key; versions,
   frames and bundle SHA-256s are checked; the switch frame comes from the adapter's own clock.
"""

from __future__ import annotations

import errno
import os
import shutil
import sqlite3
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from edge_emulator.config import SystemConfig
from edge_emulator.models import EdgeInferenceSystem
from edge_emulator.transport import RejectCounter, WireError, encode, pack_bundle, safe_callback

KEY = bytes(range(32))
K, A_IN, C = 4, 32, 5


def make_system(seed: int = 0) -> EdgeInferenceSystem:
    torch.manual_seed(seed)
    cfg = SystemConfig(num_classes=C, classes=[f"c{i}" for i in range(C)], num_devices=K, backbone="resnet18",
                       feature_dim=A_IN, cr=0.25, snr_db=[10.0] * K)
    return EdgeInferenceSystem(cfg, None).eval()


def feat(frame: int, k: int, z: np.ndarray, version: int = 0) -> bytes:
    now = time.time()
    return encode("features", frame=frame, device=k, version=version, t_capture=now, t_send=now,
                  z=z.astype(np.float32), label=None)


# --------------------------------------------------------------------------- 1. the offer store
def _features(n_frames: int, n_dev: int, dim: int, seed: int = 0) -> dict[tuple[int, int], np.ndarray]:
    rng = np.random.default_rng(seed)
    return {(fr, d): rng.standard_normal(dim).astype(np.float16) for fr in range(n_frames) for d in range(n_dev)}


def _flip_in_files(folder: Path, needle: bytes) -> int:
    """Flip one byte in the middle of every copy of ``needle`` in the files of ``folder``."""
    hits = 0
    for p in sorted(folder.iterdir()):
        if not p.is_file():
            continue
        data = bytearray(p.read_bytes())
        i = data.find(needle)
        while i >= 0:
            data[i + len(needle) // 2] ^= 0x5A
            hits += 1
            i = data.find(needle, i + 1)
        if hits:
            p.write_bytes(bytes(data))
    return hits


def test_store_one_corrupt_record_costs_that_record_only(tmp_path):
    """Record 3 of 20 damaged on disk: the other 19 survive, the damage is counted, and the
    lost record can be collected again."""
    from edge_emulator.adapter.store import OfferStore

    folder = tmp_path / "store"
    folder.mkdir()
    path = folder / "offers.db"
    fs = _features(10, 2, 64)
    order = list(fs)
    s = OfferStore(path, num_devices=2, feature_dim=64)
    for key in order:
        assert s.add(*key, fs[key])
    s.close()
    victim = order[3]
    assert _flip_in_files(folder, fs[victim].astype("<f2").tobytes()) == 1
    s2 = OfferStore(path, num_devices=2, feature_dim=64)
    assert s2.keys() == set(order) - {victim}, f"kept {len(s2.keys())} of 19 good records"
    assert s2.corrupt_records == 1
    x, frames = s2.samples()
    assert frames == [fr for fr in range(10) if fr != victim[0]]
    for i, fr in enumerate(frames):
        for d in range(2):
            np.testing.assert_array_equal(x[i, d], fs[(fr, d)].astype(np.float32))
    assert s2.add(*victim, fs[victim]) and s2.num_complete == 10  # collected again
    s2.close()
    s3 = OfferStore(path, 2, 64)
    assert s3.keys() == set(order) and s3.corrupt_records == 0
    s3.close()


def test_store_damaged_database_page_costs_that_page_only(tmp_path):
    """A whole database page overwritten with garbage (SQLite itself reports the damage): the
    readable rows are rebuilt into a fresh database, only the rows of that page are lost."""
    from edge_emulator.adapter.store import OfferStore

    folder = tmp_path / "store"
    folder.mkdir()
    path = folder / "offers.db"
    fs = _features(100, 2, 512, seed=1)  # 1 KiB rows: about 4 per 4 KiB page
    s = OfferStore(path, 2, 512)
    for key, f in fs.items():
        assert s.add(*key, f)
    s.close()
    data = bytearray(path.read_bytes())
    i = data.find(fs[(50, 1)].astype("<f2").tobytes())
    assert i > 0
    page = i // 4096 * 4096
    data[page:page + 4096] = np.random.default_rng(2).integers(0, 256, 4096, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data))
    s2 = OfferStore(path, 2, 512)
    kept = s2.keys()
    assert (50, 1) not in kept and len(kept) >= len(fs) - 8, f"kept {len(kept)} of {len(fs)}"
    assert s2.corrupt_records >= len(fs) - len(kept) >= 1
    assert s2.rebuilt_from is not None and s2.rebuilt_from.exists()
    x, frames = s2.samples()
    for j, fr in enumerate(frames):
        for d in range(2):
            np.testing.assert_array_equal(x[j, d], fs[(fr, d)].astype(np.float32))
    s2.close()
    s3 = OfferStore(path, 2, 512)  # the rebuilt database is clean
    assert s3.keys() == kept and s3.corrupt_records == 0
    s3.close()


def _mount_tmpfs(where: Path, size: str) -> bool:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    where.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0700", "tmpfs", str(where)],
                       capture_output=True)
    return r.returncode == 0


def _fill(path: Path) -> int:
    """Write zeros to ``path`` until the file system is full; bytes written."""
    n = 0
    with open(path, "wb", buffering=0) as fh:
        block = b"\0" * 4096
        while True:
            try:
                w = fh.write(block)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
                break
            n += w
            if w < len(block):
                continue
    return n


def test_store_disk_full_never_loses_an_acknowledged_record(tmp_path):
    """A real full disk (a 1 MiB tmpfs filled up, then freed): every offer the store
    acknowledged is there after a restart, with the right values; the writes that failed were
    reported, and collection goes on once space is free."""
    from edge_emulator.adapter.store import OfferStore

    mnt = tmp_path / "mnt"
    if not _mount_tmpfs(mnt, "1m"):
        pytest.skip("needs root and a mountable tmpfs")
    try:
        fs = _features(60, 2, 512, seed=3)
        order = list(fs)
        s = OfferStore(mnt / "offers.db", 2, 512)
        acked, failed = [], 0

        def offer(key) -> None:
            nonlocal failed
            try:
                if s.add(*key, fs[key]):
                    acked.append(key)
            except OSError:  # reported (StoreWriteError is an OSError)
                failed += 1

        for key in order[:20]:
            offer(key)
        assert len(acked) == 20
        _fill(mnt / "filler")
        for key in order[20:80]:  # the disk is full
            offer(key)
        assert failed >= 1, "no write failed on a full disk"
        (mnt / "filler").unlink()  # space is free again
        for key in order[80:]:
            offer(key)
        for key in order[20:80]:  # the devices offer again what was refused (dedup keeps it once)
            if key not in acked:
                offer(key)
        write_errors = getattr(s, "write_errors", None)
        s.close()
        s2 = OfferStore(mnt / "offers.db", 2, 512)
        lost = set(acked) - s2.keys()
        assert not lost, f"lost {len(lost)} of {len(acked)} acknowledged records"
        assert write_errors == failed
        assert s2.keys() == set(order)
        x, frames = s2.samples()
        for j, fr in enumerate(frames):
            for d in range(2):
                np.testing.assert_array_equal(x[j, d], fs[(fr, d)].astype(np.float32))
        s2.close()
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_store_full_database_rolls_back_and_is_reported(tmp_path):
    """The same without root: SQLite's own size cap (``max_page_count``) makes writes fail with
    SQLITE_FULL, as a full disk does. The failed write stores nothing and raises
    StoreWriteError; the service turns it into a counted refusal."""
    from edge_emulator.adapter.store import OfferStore, StoreWriteError

    fs = _features(40, 2, 512, seed=4)
    order = list(fs)
    s = OfferStore(tmp_path / "offers.db", 2, 512)
    for key in order[:10]:
        assert s.add(*key, fs[key])
    pages = s._conn.execute("PRAGMA page_count").fetchone()[0]
    s._conn.execute(f"PRAGMA max_page_count = {pages}")
    with pytest.raises(StoreWriteError):
        for key in order[10:]:
            s.add(*key, fs[key])
    assert s.write_errors == 1
    n_ok = len(s.keys())
    s._conn.execute("PRAGMA max_page_count = 1000000")
    for key in order:
        if key not in s.keys():
            assert s.add(*key, fs[key])
    s.close()
    s2 = OfferStore(tmp_path / "offers.db", 2, 512)
    assert s2.keys() == set(order) and n_ok >= 10 and s2.corrupt_records == 0
    s2.close()


def test_store_imports_a_legacy_log_resynchronising_past_a_damaged_record(tmp_path):
    import struct
    import zlib

    import msgpack

    from edge_emulator.adapter.store import OfferStore

    fs = _features(10, 2, 16, seed=5)
    log = bytearray()
    offsets = []
    for (fr, d), f in fs.items():
        body = msgpack.packb({"frame": fr, "device": d, "dtype": "float16", "f": f.astype("<f2").tobytes()})
        offsets.append(len(log))
        log += struct.pack("<2sII", b"OF", len(body), zlib.crc32(body)) + body
    log[offsets[3] + 20] ^= 0xFF  # record 3 of 20
    log += b"OF\x10\x00"  # and a torn tail
    p = tmp_path / "offers.log"
    p.write_bytes(bytes(log))
    s = OfferStore(tmp_path / "offers.db", 2, 16)
    out = s.import_legacy_log(p)
    assert out["imported"] == 19 and out["corrupt"] == 2
    assert s.keys() == set(fs) - {list(fs)[3]}
    s.close()


# --------------------------------------------------------------------------- 2. the server
def test_server_forged_far_future_frame_is_refused_and_all_honest_frames_decode():
    """One view at frame 2**62, then 50 honest frames: the forged view is refused
    (``implausible_frame``, counted) and all 50 frames are decoded, none late."""
    from edge_emulator.emulator.common import FrameClock
    from edge_emulator.server.core import ServerCore

    system = make_system()
    rej = RejectCounter()
    clock = FrameClock(fps=10.0, t0=time.time() - 1000.0)
    srv = ServerCore(system.cfg, system.decoder.state_dict(), key=KEY, rejects=rej, deadline_s=0.05,
                     clock=clock, frame_window_s=10.0)
    on_features = safe_callback(srv.on_features, rej, name="features")
    z = np.random.default_rng(0).standard_normal((50, K, system.cfg.a_out)).astype(np.float32)
    on_features(feat(2 ** 62, 1, z[0, 1]), 1)
    time.sleep(0.1)
    srv.decode(srv.collect(timeout=0.01))
    f0 = clock.now_frame()
    preds = []
    for i in range(50):
        for k in range(K):
            on_features(feat(f0 + i, k, z[i, k]), k)
        preds += srv.decode(srv.collect(timeout=0))
    preds += srv.decode(srv.collect(timeout=0.01))
    assert sorted(p["frame"] for p in preds) == [f0 + i for i in range(50)]
    assert all(p["complete"] for p in preds)
    assert srv.counters["late_views"] == 0 and srv.counters["decoded"] == 50
    assert rej["implausible_frame"] == 1 and rej.total == 1
    # and the far past is as implausible as the far future
    with pytest.raises(WireError) as e:
        srv.on_features(feat(f0 - 10 * 60, 0, z[0, 0]), 0)
    assert e.value.reason == "implausible_frame"


def test_server_an_early_decoded_frame_does_not_make_honest_views_late():
    """A forged frame inside the window but ahead of the stream is decoded first (incomplete, at
    its deadline): the honest frames below it are still decoded, not counted late."""
    from edge_emulator.server.core import ServerCore

    system = make_system()
    rej = RejectCounter()
    srv = ServerCore(system.cfg, system.decoder.state_dict(), key=KEY, rejects=rej, deadline_s=0.05)
    z = np.ones(system.cfg.a_out, np.float32)
    srv.on_features(feat(1030, 2, z), 2)
    time.sleep(0.1)
    assert [p["frame"] for p in srv.decode(srv.collect(timeout=0.01))] == [1030]
    for fr in range(1000, 1020):
        for k in range(K):
            srv.on_features(feat(fr, k, z), k)
    preds = srv.decode(srv.collect(timeout=0.01))
    assert [p["frame"] for p in preds] == list(range(1000, 1020)) and all(p["complete"] for p in preds)
    assert srv.counters["late_views"] == 0
    srv.on_features(feat(1005, 0, z), 0)  # a view of a frame that is done: late
    assert srv.counters["late_views"] == 1


def status(role: str, pid: str, **kw) -> bytes:
    body = dict(role=role, id=pid, t=time.time(), pid=1, state="running", version=0)
    body.update(kw)
    return encode("status", **body)


def test_server_adopts_the_clock_of_a_majority_of_the_devices():
    from edge_emulator.server.core import ServerCore

    system = make_system()
    rej = RejectCounter()
    srv = ServerCore(system.cfg, system.decoder.state_dict(), key=KEY, rejects=rej, require_clock=True)
    t0 = time.time() - 100.0
    z = np.ones(system.cfg.a_out, np.float32)
    with pytest.raises(WireError) as e:
        srv.on_features(feat(1000, 0, z), 0)
    assert e.value.reason == "no_clock"
    with pytest.raises(WireError) as e:  # device 1 cannot vote for device 0
        srv.on_device_status(status("device", "0", fps=10.0, t0=t0), key_device=1)
    assert e.value.reason == "status_mismatch"
    srv.on_device_status(status("device", "3", fps=10.0, t0=0.0), key_device=3)  # a liar
    srv.on_device_status(status("device", "0", fps=10.0, t0=t0), key_device=0)
    srv.on_device_status(status("device", "1", fps=10.0, t0=t0), key_device=1)
    assert srv.window is None  # 2 of 4 is no majority
    srv.on_device_status(status("device", "2", fps=10.0, t0=t0), key_device=2)
    assert srv.window is not None and srv.window.clock.t0 == pytest.approx(t0)
    srv.on_features(feat(1000, 0, z), 0)
    with pytest.raises(WireError) as e:
        srv.on_features(feat(2 ** 62, 0, z), 0)
    assert e.value.reason == "implausible_frame"


# --------------------------------------------------------------------------- 3. the rollout
@pytest.fixture()
def adapter(tmp_path):
    from edge_emulator.adapter.core import AdapterCore
    from edge_emulator.cache import FeatureSet
    from edge_emulator.emulator.common import FrameClock

    old, new = make_system(0), make_system(1)
    for s in (old, new):
        s.normalizer.fit(torch.randn(8, K, A_IN))
    src = FeatureSet(torch.randn(12, K, A_IN), torch.arange(12) % C, "src", old.cfg.classes)
    clock = FrameClock(fps=10.0, t0=time.time() - 1000.0)
    core = AdapterCore(old, src, tmp_path / "state", key=KEY, rejects=RejectCounter(), adapt_after=3,
                       clock=clock, frame_window_s=10.0)
    yield core, new, clock
    core.close()


def _reason(fn, *a, **kw) -> str | None:
    try:
        fn(*a, **kw)
    except WireError as e:
        return e.reason
    return None


def test_status_sender_comes_from_the_key_and_forged_reports_are_refused(adapter):
    """Device 1 (on its own key) posing as the server with version 99 and frame 2**40: refused
    and counted; the switch frame stays the adapter clock's."""
    from edge_emulator.transport import KeySpace

    core, new, clock = adapter
    ks = KeySpace("t")
    rej = RejectCounter()
    on_status = safe_callback(lambda payload, key: core.on_status(payload, *ks.status_party(key)), rej)
    dev1 = f"{ks.prefix}/status/device/1"
    on_status(status("server", "0", version=99, frame=2 ** 40), dev1)
    on_status(status("device", "1", version=99), dev1)
    on_status(status("device", "1", frame=2 ** 40, fps=10.0), dev1)
    on_status(status("device", "1", staged=1, staged_sha="0" * 64), dev1)
    on_status(status("device", "9"), f"{ks.prefix}/status/device/9")
    on_status(status("device", "1"), f"{ks.prefix}/status/device/1/x")
    assert rej.snapshot() == {"status_mismatch": 1, "unknown_version": 2, "implausible_frame": 1,
                              "unknown_device": 1, "bad_key": 1}
    assert ("server", "0") not in core.statuses
    on_status(status("device", "1", frame=clock.now_frame(), fps=10.0), dev1)  # an honest report
    assert core.statuses[("device", "1")]["frame"] == clock.now_frame()
    sf = core.switch_frame(0.5)
    assert clock.now_frame() + 5 <= sf <= clock.now_frame() + 8


def test_acknowledgements_carry_the_sha256_of_the_staged_bundle(adapter):
    """A party's status (built by its real VersionManager, as the device and server publish it)
    acknowledges version v only with the SHA-256 of the bundle signed for it, staged and then
    active."""
    from edge_emulator.device.core import device_state
    from edge_emulator.transport.weights import commit_signature
    from edge_emulator.emulator.versioning import VersionManager

    core, new, clock = adapter
    v = core.make_rollout(new, {"snr_target": [0.0] * K, "n_target": 3})
    bundles = core.bundles(v)
    parties = [("server", "0")] + [("device", str(k)) for k in range(K)]
    vms = {}
    for role, pid in parties:
        party = "server" if role == "server" else f"device/{pid}"
        state = new.decoder.state_dict() if role == "server" else device_state(new, int(pid))
        shapes = {n: tuple(t.shape) for n, t in state.items()}
        vms[(role, pid)] = VersionManager(party, KEY, shapes, RejectCounter())

    def report(role, pid, **over):
        body = {**vms[(role, pid)].status(), **over}
        return core.on_status(status(role, pid, **body), role, pid)

    for p in parties:
        report(*p)
    assert core.acknowledged(v, parties, need_active=False) == (False, None)
    # the server stages a bundle of its own (signed with the key, but not the one the adapter made)
    other = pack_bundle(make_system(7).decoder.state_dict(), version=v, party="server", key=KEY)
    vms[("server", "0")].on_bundle(other)
    assert _reason(report, "server", "0") == "ack_sha_mismatch"
    for (role, pid), vm in vms.items():
        party = "server" if role == "server" else f"device/{pid}"
        if role != "server":
            vm.on_bundle(bundles[party])
            report(role, pid)
    assert core.acknowledged(v, parties, need_active=False)[0] is False  # the server's ack is missing
    vms[("server", "0")] = VersionManager("server", KEY, {n: tuple(t.shape) for n, t in new.decoder.state_dict().items()},
                                          RejectCounter())
    vms[("server", "0")].on_bundle(bundles["server"])
    report("server", "0")
    assert core.acknowledged(v, parties, need_active=False)[0] is True
    assert core.acknowledged(v, parties, need_active=True)[0] is False
    # commit, switch: "version v" is an ack only with the active bundle's SHA-256
    sf = core.switch_frame(0.5)
    sha = core.st["rollouts"][v]["sha256"]
    commit = encode("commit", version=v, switch_frame=sf, sha256=sha, t=time.time(),
                    sig=commit_signature(KEY, v, sf, sha))
    for (role, pid), vm in vms.items():
        vm.on_commit(commit)
        assert vm.advance(sf) == v
        assert vm.status()["active_sha"] == sha["server" if role == "server" else f"device/{pid}"]
        report(role, pid)
    ok, last = core.acknowledged(v, parties, need_active=True)
    assert ok and last is not None
    assert _reason(report, "device", "2", active_sha=None) == "ack_sha_mismatch"
    assert _reason(report, "device", "2", active_sha="f" * 64) == "ack_sha_mismatch"


def test_adapter_adopts_the_clock_of_a_majority_of_the_devices(tmp_path):
    from edge_emulator.adapter.core import AdapterCore
    from edge_emulator.cache import FeatureSet

    old = make_system(0)
    src = FeatureSet(torch.randn(12, K, A_IN), torch.arange(12) % C, "src", old.cfg.classes)
    core = AdapterCore(old, src, tmp_path / "state", key=KEY, rejects=RejectCounter(), adapt_after=3)
    try:
        t0 = time.time() - 1000.0
        assert core.switch_frame(0.5) is None  # no clock: no commit
        core.on_status(status("device", "0", fps=10.0, t0=0.0, frame=2 ** 40), "device", "0")  # a liar
        core.on_status(status("device", "1", fps=10.0, t0=t0), "device", "1")
        assert core.switch_frame(0.5) is None
        core.on_status(status("device", "2", fps=10.0, t0=t0), "device", "2")
        assert core.switch_frame(0.5) is None  # 2 of 4 is no majority
        core.on_status(status("device", "3", fps=10.0, t0=t0), "device", "3")
        now_frame = int((time.time() - t0) * 10)
        assert now_frame + 5 <= core.switch_frame(0.5) <= now_frame + 8
        assert _reason(core.on_status, status("device", "0", fps=10.0, t0=0.0, frame=2 ** 40), "device", "0") \
            == "implausible_frame"
    finally:
        core.close()


# --------------------------------------------------------------------------- 7. the ack timeout
def _staged_vms(core, new, v):
    from edge_emulator.device.core import device_state
    from edge_emulator.emulator.versioning import VersionManager

    bundles = core.bundles(v)
    vms = {}
    for role, pid in [("server", "0")] + [("device", str(k)) for k in range(K)]:
        party = "server" if role == "server" else f"device/{pid}"
        state = new.decoder.state_dict() if role == "server" else device_state(new, int(pid))
        vms[(role, pid)] = vm = VersionManager(party, KEY, {n: tuple(t.shape) for n, t in state.items()}, RejectCounter())
        vm.on_bundle(bundles[party])
    return vms


def test_a_party_that_never_acknowledges_fails_the_rollout_cleanly_after_the_timeout(adapter):
    core, new, clock = adapter
    v = core.make_rollout(new, {"snr_target": [0.0] * K, "n_target": 3})
    vms = _staged_vms(core, new, v)
    parties = list(vms)
    t0 = time.time()
    for (role, pid), vm in vms.items():
        if pid != "3" or role == "server":  # device 3 never acknowledges
            core.on_status(status(role, pid, **vm.status()), role, pid)
    kw = dict(margin_s=0.5, ack_timeout_s=60.0, phase_since=t0)
    assert core.rollout_step(parties, now=t0 + 30, **kw) is None and core.state == "rolling_out"
    assert core.rollout_step(parties, now=t0 + 61, **kw) == "failed"
    assert core.state == "failed" and core.commit_payload(v) is None  # nothing was committed
    r = core.st["rollouts"][v]
    assert r["failed"]["unacknowledged"] == ["device/3"] and "60 s" in r["failed"]["reason"]
    assert "device/3" in core.st["error"]
    assert core.rollout_step(parties, now=t0 + 62, **kw) is None  # and it stays failed


def test_a_party_that_never_confirms_the_switch_is_flagged_after_the_timeout(adapter):
    from edge_emulator.transport.weights import commit_signature

    core, new, clock = adapter
    v = core.make_rollout(new, {"snr_target": [0.0] * K, "n_target": 3})
    vms = _staged_vms(core, new, v)
    parties = list(vms)
    t0 = time.time()
    for (role, pid), vm in vms.items():
        core.on_status(status(role, pid, **vm.status()), role, pid)
    kw = dict(margin_s=0.5, ack_timeout_s=60.0)
    assert core.rollout_step(parties, now=t0, phase_since=t0, **kw) == "committed" and core.state == "committing"
    sf = core.st["rollouts"][v]["switch_frame"]
    sha = core.st["rollouts"][v]["sha256"]
    commit = encode("commit", version=v, switch_frame=sf, sha256=sha, t=time.time(), sig=commit_signature(KEY, v, sf, sha))
    for (role, pid), vm in vms.items():
        if (role, pid) != ("device", "2"):  # device 2 never switches
            vm.on_commit(commit)
            vm.advance(sf)
            core.on_status(status(role, pid, **vm.status()), role, pid)
    assert core.rollout_step(parties, now=t0 + 10, phase_since=t0, **kw) is None
    assert core.rollout_step(parties, now=t0 + 61, phase_since=t0, **kw) == "finished_unconfirmed"
    assert core.state == "committed" and core.st["version"] == v
    assert core.st["rollouts"][v]["unconfirmed"] == ["device/2"]


# --------------------------------------------------------------------------- 8. bounds
def test_store_bounds_incomplete_frames_and_samples(tmp_path):
    """One silent device: incomplete frames never pile up (the lowest go, rows deleted); once
    ``max_samples`` samples are complete, offers of new frames are refused."""
    from edge_emulator.adapter.store import OfferStore, StoreFull

    p = tmp_path / "offers.db"
    s = OfferStore(p, 2, 8, max_incomplete=5, max_samples=3)
    f = np.ones(8, np.float32)
    for fr in range(20):  # device 1 is silent
        assert s.add(fr, 0, f)
    assert s.counters()["incomplete_frames"] == 5 and s.evicted_incomplete == 15 and s.records == 5
    assert s.keys() == {(fr, 0) for fr in range(15, 20)}
    assert s.evict_incomplete_before(17) == 2 and s.records == 3
    for fr in (100, 101, 102):
        assert s.add(fr, 0, f) and s.add(fr, 1, f)
    with pytest.raises(StoreFull):
        s.add(103, 0, f)
    assert s.add(19, 1, f) and s.num_complete == 4  # an incomplete frame may still complete
    s.close()
    db = sqlite3.connect(p)
    rows = db.execute("SELECT count(*) FROM offers").fetchone()[0]
    db.close()
    assert rows == s.records == 2 + 8
    s2 = OfferStore(p, 2, 8, max_incomplete=5, max_samples=3)
    assert s2.keys() == {(17, 0), (18, 0), (19, 0), (19, 1)} | {(fr, d) for fr in (100, 101, 102) for d in (0, 1)}
    s2.close()


def test_a_rolling_store_keeps_the_newest_samples_on_disk_and_across_a_restart(tmp_path):
    """The continuous collection: a new sample beyond ``max_samples`` pushes the oldest out (rows
    deleted); a reopened store with a smaller cap drops its oldest too; newest windows read back."""
    from edge_emulator.adapter.store import OfferStore

    p = tmp_path / "offers.db"
    s = OfferStore(p, 2, 8, max_samples=4, rolling=True)
    for fr in range(10):
        f = np.full(8, fr, np.float32)
        assert s.add(fr, 0, f) and s.add(fr, 1, f)
    assert s.num_complete == 4 and s.counters()["evicted_oldest"] == 6 and s.records == 8
    x, frames = s.samples()
    assert frames == [6, 7, 8, 9] and x[:, 0, 0].tolist() == [6.0, 7.0, 8.0, 9.0]
    assert s.samples(2, newest=True)[1] == [8, 9] and s.samples(2)[1] == [6, 7]
    s.close()
    db = sqlite3.connect(p)
    assert db.execute("SELECT count(*) FROM offers").fetchone()[0] == 8
    db.close()
    s2 = OfferStore(p, 2, 8, max_samples=2, rolling=True)
    assert s2.samples()[1] == [8, 9] and s2.records == 4
    s2.close()
    with pytest.raises(ValueError):
        OfferStore(tmp_path / "x.db", 2, 8, rolling=True)  # a rolling store needs its cap


def offer(frame: int, k: int, version: int = 0) -> bytes:
    return encode("offer", frame=frame, device=k, version=version, f=np.ones(A_IN, np.float16), t=time.time())


def test_adapter_bounds_offer_frames_incomplete_age_and_statuses(tmp_path):
    from edge_emulator.adapter.core import MAX_STATUSES, AdapterCore
    from edge_emulator.cache import FeatureSet
    from edge_emulator.emulator.common import FrameClock

    old = make_system(0)
    src = FeatureSet(torch.randn(12, K, A_IN), torch.arange(12) % C, "src", old.cfg.classes)
    clock = FrameClock(fps=10.0, t0=time.time() - 1000.0)
    core = AdapterCore(old, src, tmp_path / "state", key=KEY, rejects=RejectCounter(), adapt_after=3, clock=clock,
                       frame_window_s=600.0, incomplete_max_age_s=5.0, max_incomplete=50)
    try:
        now = clock.now_frame()
        assert _reason(core.on_offer, offer(2 ** 40, 0), 0) == "implausible_frame"  # beyond the clock's window
        assert core.on_offer(offer(now - 1000, 0), 0)  # 100 s old, in the window: kept for now
        for fr in range(now - 60, now):  # one silent device: frames never complete
            core.on_offer(offer(fr, 1), 1)
        core._last_evict = 0.0
        core.on_offer(offer(now, 1), 1)
        c = core.store.counters()
        assert c["incomplete_frames"] <= 50 and (now - 1000, 0) not in core.store.keys()
        assert min(fr for fr, _ in core.store.keys()) >= now - 5 * 10  # none older than 5 s
        for i in range(3 * MAX_STATUSES):
            core.on_status(status("server", f"s{i}"), "server", f"s{i}")
        for k in range(K):
            core.on_status(status("device", str(k)), "device", str(k))
        core.on_status(status("server", "s0"), "server", "s0")
        assert len(core.statuses) == MAX_STATUSES + K
        assert ("server", "s0") in core.statuses and ("server", "s1") not in core.statuses
        assert all(("device", str(k)) in core.statuses for k in range(K))
    finally:
        core.close()


class _FakeSession:
    """Enough of a zenoh session for the subscribers of AliveTracker / Monitor."""

    def liveliness(self):
        return self

    def declare_subscriber(self, *a, **kw):
        return self

    def undeclare(self):
        pass


class _Sample:
    def __init__(self, key: str, payload: bytes = b"", kind=None):
        import zenoh

        self.key_expr, self.payload = key, payload
        self.kind = zenoh.SampleKind.PUT if kind is None else kind


def test_liveliness_tracker_and_monitor_are_bounded():
    import zenoh

    from edge_emulator.emulator.monitor import Monitor
    from edge_emulator.emulator.net import AliveTracker
    from edge_emulator.server.core import ServerCore
    from edge_emulator.transport import KeySpace

    ks = KeySpace("b")
    rej = RejectCounter()
    tr = AliveTracker(_FakeSession(), ks, rej, max_ids=4)
    on = safe_callback(tr._on, rej)
    for i in range(10):
        on(_Sample(ks.alive("server", f"s{i}")))
    assert len(tr.ids("server")) == 4 and rej["too_many_ids"] == 6
    on(_Sample(ks.alive("server", "s0"), kind=zenoh.SampleKind.DELETE))
    on(_Sample(ks.alive("server", "s9")))
    assert tr.ids("server") == {"s1", "s2", "s3", "s9"}

    mon = Monitor(_FakeSession(), ks, K, window=5, max_frames=10, max_statuses=3)
    for fr in range(25):
        mon._on_pred(_Sample(ks.predictions(), encode(
            "prediction", frame=fr, version=0, pred=1, probs=np.ones(C, np.float32) / C, complete=True, missing=[],
            latency_ms=1.0, t_decision=time.time(), label=1)))
    assert mon.n_predictions() == 10 and mon.evicted == 15 and mon.predicted() == set(range(15, 25))
    assert mon.snapshot()["frames"] == 10
    for i in range(6):
        mon._on_status(_Sample(f"{ks.prefix}/status/server/s{i}", status("server", f"s{i}")))
    assert len(mon.statuses) == 3
    with pytest.raises(WireError) as e:  # the monitor, too, takes the sender from the key
        mon._on_status(_Sample(f"{ks.prefix}/status/device/1", status("server", "0")))
    assert e.value.reason == "status_mismatch"

    system = make_system()
    srv = ServerCore(system.cfg, system.decoder.state_dict(), key=KEY, rejects=RejectCounter())
    srv.set_alive(10 ** 9, True)  # an invented device id is not tracked
    assert srv.alive == set()


# --------------------------------------------------------------------------- 9. oversized messages
def _peak_during(fn) -> tuple[int, BaseException | None]:
    import tracemalloc

    tracemalloc.start()
    tracemalloc.reset_peak()
    err = None
    try:
        fn()
    except BaseException as e:  # noqa: BLE001
        err = e
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak, err


def test_oversized_messages_are_refused_before_they_are_copied(tmp_path):
    """A 64 MiB ``z`` (bytes, or a zenoh ZBytes) at the server, a 64 MiB ``f`` at the adapter and
    a bundle far beyond its party's tensors: each refused as ``too_large`` with under 1 MiB
    allocated on the way (nothing copied); a right-sized message still passes."""
    import zenoh

    from edge_emulator.adapter.core import AdapterCore
    from edge_emulator.cache import FeatureSet
    from edge_emulator.emulator.versioning import VersionManager
    from edge_emulator.server.core import ServerCore

    system = make_system()
    srv = ServerCore(system.cfg, system.decoder.state_dict(), key=KEY, rejects=RejectCounter(), deadline_s=0.05)
    big = feat(1000, 0, np.zeros(16 << 20, np.float32))  # 64 MiB of z
    for payload in (big, zenoh.ZBytes(big)):
        peak, err = _peak_during(lambda: srv.on_features(payload, 0))
        assert isinstance(err, WireError) and err.reason == "too_large", err
        assert peak < 1 << 20, f"{peak / 2**20:.1f} MiB allocated to refuse it"
    srv.on_features(feat(1000, 0, np.ones(system.cfg.a_out, np.float32)), 0)  # the right size passes
    # a payload within the cap but whose array is not the expected shape: refused before its data is copied
    from edge_emulator.transport import decode

    mid = encode("offer", frame=1, device=0, version=0, f=np.zeros(8 << 10, np.float32), t=time.time())
    peak, err = _peak_during(lambda: decode(mid, "offer", max_bytes=1 << 20, schema={
        "f": __import__("edge_emulator.transport", fromlist=["Array"]).Array(dtypes=("float32",), shape=(32,))}))
    # (msgpack's own copy of the bytes only: the array's data is never copied)
    assert isinstance(err, WireError) and err.reason == "bad_array" and peak < 1.5 * len(mid), (err, peak)

    src = FeatureSet(torch.randn(12, K, A_IN), torch.arange(12) % C, "src", system.cfg.classes)
    core = AdapterCore(system, src, tmp_path / "state", key=KEY, rejects=RejectCounter(), adapt_after=3)
    try:
        big_offer = encode("offer", frame=1, device=0, version=0, f=np.zeros(16 << 20, np.float32), t=time.time())
        peak, err = _peak_during(lambda: core.on_offer(big_offer, 0))
        assert isinstance(err, WireError) and err.reason == "too_large" and peak < 1 << 20, (err, peak)
    finally:
        core.close()
    shapes = {n: tuple(t.shape) for n, t in system.decoder.state_dict().items()}
    vm = VersionManager("server", KEY, shapes, RejectCounter())
    huge = {n: torch.zeros(*s) for n, s in shapes.items()}
    huge["net.0.weight"] = torch.zeros(4096, 4096)  # 64 MiB
    bundle = pack_bundle(huge, version=1, party="server", key=KEY)
    peak, err = _peak_during(lambda: vm.on_bundle(bundle))
    assert getattr(err, "reason", None) == "too_large" and peak < 1 << 20, (err, peak)
    assert vm.on_bundle(pack_bundle(system.decoder.state_dict(), version=1, party="server", key=KEY)) == 1


def test_zenoh_receive_limit_is_set_in_every_session_and_deploy_config():
    """The sessions the processes open, the router config and the client TLS configs set zenoh's
    receive size limit (64 MiB, not zenoh's 1 GiB); a real router drops a put beyond it."""
    import json
    import re

    import zenoh

    from edge_emulator.transport import ZenohConfig, build_config, free_port, open_session

    deploy = Path(__file__).resolve().parents[1] / "deploy"
    for cfg in (ZenohConfig(), ZenohConfig(mode="router")):
        assert json.loads(str(build_config(cfg)))["transport"]["link"]["rx"]["max_message_size"] == 64 << 20
    for f in ("zenoh/router.json5", "zenoh/client-tls.json5"):
        conf = json.loads(str(zenoh.Config.from_json5((deploy / f).read_text())))
        assert conf["transport"]["link"]["rx"]["max_message_size"] == 64 << 20, f
    assert len(re.findall(r"max_message_size: 67108864", (deploy / "gen-certs.sh").read_text())) == 2
    # the limit is enforced: a router accepting at most 1 MiB per message
    ep = f"tcp/127.0.0.1:{free_port()}"
    got: list[int] = []
    with open_session(ZenohConfig(mode="router", listen=[ep], max_message_bytes=1 << 20)) as _r, \
            open_session(ZenohConfig(connect=[ep])) as a, open_session(ZenohConfig(connect=[ep])) as b:
        sub = b.declare_subscriber("lim/x", lambda s: got.append(len(s.payload.to_bytes())))
        time.sleep(0.5)
        for n in (2 << 20, 512 << 10):
            a.put("lim/x", b"\0" * n, congestion_control=zenoh.CongestionControl.BLOCK)
        end = time.monotonic() + 10
        while time.monotonic() < end and not got:
            time.sleep(0.05)
        time.sleep(0.5)
        sub.undeclare()
    assert got == [512 << 10], got


# --------------------------------------------------------------------------- 14. the signing key
def test_signing_key_from_a_private_file_or_a_systemd_credential(tmp_path, monkeypatch):
    """The key comes from a file only its owner can read (--key-file, $EDGE_EMU_KEY_FILE) or
    from systemd's LoadCredential= ($CREDENTIALS_DIRECTORY/edge-emu-key), not from the
    environment; `up`'s children get a 0600 key file, not the key."""
    from edge_emulator.emulator.procs import child_env, write_key_file
    from edge_emulator.transport import load_key

    monkeypatch.delenv("EDGE_EMU_KEY", raising=False)
    monkeypatch.delenv("EDGE_EMU_KEY_FILE", raising=False)
    monkeypatch.delenv("CREDENTIALS_DIRECTORY", raising=False)
    f = write_key_file(tmp_path / "key", KEY)
    assert (f.stat().st_mode & 0o777) == 0o600
    assert load_key(key_file=f) == KEY
    f.chmod(0o644)
    with pytest.raises(ValueError, match="readable by others"):
        load_key(key_file=f)
    f.chmod(0o600)
    monkeypatch.setenv("EDGE_EMU_KEY_FILE", str(f))
    assert load_key() == KEY
    monkeypatch.delenv("EDGE_EMU_KEY_FILE")
    creds = tmp_path / "creds"
    creds.mkdir()
    (creds / "edge-emu-key").write_text("hex:" + "ab" * 32 + "\n")
    (creds / "edge-emu-key").chmod(0o440)  # systemd's mode; the directory is the unit's only
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(creds))
    monkeypatch.setenv("EDGE_EMU_KEY", "hex:" + "cd" * 32)
    assert load_key() == b"\xab" * 32  # the credential wins over the environment
    env = child_env(key_file=f)
    assert "EDGE_EMU_KEY" not in env and env["EDGE_EMU_KEY_FILE"] == str(f.resolve())
    import inspect

    from edge_emulator.emulator import up

    assert "child_env(key_file=" in inspect.getsource(up.run_up)  # up hands its children a key file

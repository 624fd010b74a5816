"""The emulator's pure pieces, in-process and fast: frame ranges, the durable offer store, the
rollout's version manager, the server's alignment / deadline / version rules and SNR estimate,
the device's encoding (same prediction as the joint model), refusals of bad messages."""

from __future__ import annotations

import math
import time

import msgpack
import numpy as np
import pytest
import torch

from edge_emulator.config import SystemConfig
from edge_emulator.emulator.common import FrameClock, FrameRanges
from edge_emulator.transport.weights import commit_signature
from edge_emulator.models import EdgeInferenceSystem
from edge_emulator.transport import BundleRejected, RejectCounter, WireError, encode, pack_bundle

KEY = bytes(range(32))
K, A_IN, C = 4, 32, 5


def small_cfg(**kw) -> SystemConfig:
    d = dict(num_classes=C, classes=[f"c{i}" for i in range(C)], num_devices=K, backbone="resnet18",
             feature_dim=A_IN, cr=0.25, snr_db=[10.0] * K)
    d.update(kw)
    return SystemConfig(**d)


def make_system(seed: int = 0, **kw) -> EdgeInferenceSystem:
    torch.manual_seed(seed)
    return EdgeInferenceSystem(small_cfg(**kw), None).eval()


def feat(frame: int, k: int, z: np.ndarray, version: int = 0, label: int | None = 1, **over) -> bytes:
    m = dict(frame=frame, device=k, version=version, t_capture=time.time(), t_send=time.time(),
             z=z.astype(np.float32), label=label)
    m.update(over)
    return encode("features", **m)


def signed_commit(version: int, switch_frame: int, sha: dict, key: bytes = KEY) -> bytes:
    return encode("commit", version=version, switch_frame=switch_frame, sha256=sha, t=time.time(),
                  sig=commit_signature(key, version, switch_frame, sha))


def sha_of(bundle: bytes) -> str:
    import json

    return json.loads(msgpack.unpackb(bundle)["header"])["sha256"]


# --------------------------------------------------------------------------- small pieces
def test_frame_ranges_and_clock():
    r = FrameRanges()
    for f in [3, 4, 5, 9, 10, 7, 6, 6]:
        r.add(f)
    assert r.to_list() == [[3, 7], [9, 10]] and len(r) == 7 and 8 not in r and 6 in r
    u = r.union(FrameRanges([[0, 2], [8, 8], [20, 21]]))
    assert u.to_list() == [[0, 10], [20, 21]]
    c = FrameClock(fps=4.0, t0=100.0)
    assert c.frame_at(100.0) == 0 and c.frame_at(100.26) == 1 and c.time_of(8) == 102.0
    with pytest.raises(ValueError):
        FrameClock(fps=0)


def test_offer_store_durable_dedup_and_reopen(tmp_path):
    from edge_emulator.adapter.store import OfferStore

    p = tmp_path / "offers.sqlite"
    s = OfferStore(p, num_devices=2, feature_dim=8)
    rng = np.random.default_rng(0)
    fs = {(fr, d): rng.standard_normal(8).astype(np.float32) for fr in range(5) for d in range(2)}
    for (fr, d), f in fs.items():
        if (fr, d) != (4, 1):
            assert s.add(fr, d, f)
    assert not s.add(0, 0, fs[(0, 0)])  # duplicate (frame, device)
    assert s.num_complete == 4 and s.duplicates == 1
    s.close()
    ro = OfferStore(p, 2, 8, readonly=True)
    assert ro.keys() == set(fs) - {(4, 1)}
    with pytest.raises(RuntimeError):
        ro.add(4, 1, fs[(4, 1)])
    ro.close()
    s2 = OfferStore(p, num_devices=2, feature_dim=8)
    assert s2.keys() == set(fs) - {(4, 1)} and s2.corrupt_records == 0
    x, frames = s2.samples()
    assert x.shape == (4, 2, 8) and frames == [0, 1, 2, 3]
    np.testing.assert_allclose(x[2, 1], fs[(2, 1)].astype(np.float16).astype(np.float32))
    assert s2.add(4, 1, fs[(4, 1)]) and s2.num_complete == 5
    s2.close()
    assert OfferStore(p, 2, 8).num_complete == 5
    with pytest.raises(ValueError):  # a store of another geometry
        OfferStore(p, 3, 8)


# --------------------------------------------------------------------------- server
def test_server_aligns_decodes_like_the_model_and_flags_incomplete():
    from edge_emulator.server.core import ServerCore

    system = make_system()
    rej = RejectCounter()
    srv = ServerCore(system.cfg, system.decoder.state_dict(), key=KEY, rejects=rej, deadline_s=0.2)
    a = system.cfg.a_out
    z = torch.randn(3, K, a)
    for fr in range(2):
        for k in range(K):
            srv.on_features(feat(fr, k, z[fr, k].numpy(), label=fr), key_device=k)
    for k in (0, 2, 3):  # frame 2 misses device 1
        srv.on_features(feat(2, k, z[2, k].numpy()), key_device=k)
    preds = srv.decode(srv.collect(timeout=0.01))
    assert [p["frame"] for p in preds] == [0, 1] and all(p["complete"] for p in preds)
    ref = torch.softmax(system.server_decode(z[:2]), 1).detach().numpy()
    np.testing.assert_allclose(np.stack([p["probs"] for p in preds]), ref, atol=1e-5)
    assert [p["label"] for p in preds] == [0, 1]
    time.sleep(0.25)
    late = srv.decode(srv.collect(timeout=0.01))
    assert len(late) == 1 and late[0]["frame"] == 2 and not late[0]["complete"] and late[0]["missing"] == [1]
    zz = z[2].clone()
    zz[1] = 0
    np.testing.assert_allclose(late[0]["probs"], torch.softmax(system.server_decode(zz[None]), 1)[0].detach().numpy(),
                               atol=1e-5)
    srv.on_features(feat(2, 1, z[2, 1].numpy()), key_device=1)  # after its frame was decoded
    assert srv.counters["late_views"] == 1 and srv.counters["incomplete"] == 1
    # a device that is down is not waited for
    srv.set_alive(0, True), srv.set_alive(1, True), srv.set_alive(2, True)
    for k in range(3):
        srv.on_features(feat(5, k, z[0, k].numpy()), key_device=k)
    p = srv.decode(srv.collect(timeout=0.01))
    assert len(p) == 1 and p[0]["missing"] == [3]


def test_server_refuses_bad_views():
    from edge_emulator.server.core import ServerCore

    system = make_system()
    srv = ServerCore(system.cfg, system.decoder.state_dict(), key=KEY, rejects=RejectCounter(),
                     clock=FrameClock(fps=4.0, t0=time.time()))
    a = system.cfg.a_out
    good = np.ones(a, np.float32)
    srv.on_features(feat(0, 0, good), key_device=0)
    nan = good.copy()
    nan[3] = np.nan
    cases = {
        b"\xc1garbage": "not_msgpack",
        feat(1, 0, good)[:-7]: "not_msgpack",  # truncated
        encode("features", frame=1, device=0): "missing_field",
        feat(1, 0, np.ones(a + 1, np.float32)): "wrong_shape",
        feat(1, 0, nan): "non_finite",
        feat(1, 0, good, version=7): "unknown_version",
        feat(1, 9, good): "unknown_device",
        feat(0, 0, good): "duplicate_view",
        feat(10 ** 9, 0, good): "implausible_frame",
    }
    for payload, reason in cases.items():
        key_dev = 9 if reason == "unknown_device" else 0
        with pytest.raises(WireError) as e:
            srv.on_features(payload, key_device=key_dev)
        assert e.value.reason == reason, (reason, e.value)
    with pytest.raises(WireError) as e:
        srv.on_features(feat(1, 2, good), key_device=1)
    assert e.value.reason == "device_mismatch"


def test_snr_estimate_from_received_power():
    from edge_emulator.server.core import SnrEstimator

    est = SnrEstimator(2, window=128)
    rng = np.random.default_rng(1)
    for snr, k in ((0.0, 0), (-3.0, 1)):
        for _ in range(128):
            z = rng.standard_normal(64)
            z /= np.sqrt(np.mean(z ** 2))  # unit power, as the compressor sends
            zh = z + rng.standard_normal(64) * math.sqrt(10 ** (-snr / 10))
            est.add(k, float(np.mean(zh ** 2)))
    assert abs(est.estimate(0) - 0.0) < 0.5 and abs(est.estimate(1) + 3.0) < 0.5


@pytest.mark.parametrize("snr", [-5.0, 5.0, 15.0])
def test_pilot_noise_estimate_is_n0_within_its_standard_error(snr):
    """``N0_hat = mean |y / h - x|^2`` has mean ``N0 / |h|^2`` and, ``|n|^2`` being exponential, a
    relative standard error ``1 / sqrt(n)`` (channels/pilots.py)."""
    from edge_emulator.channels.pilots import pilot_noise_power, received_pilots

    g = torch.Generator().manual_seed(int(snr) + 50)
    n, frames = 8, 2_000
    est = np.mean([pilot_noise_power(received_pilots(n, snr, g).numpy()) for _ in range(frames)])
    n0 = 10 ** (-snr / 10)
    assert abs(est - n0) <= 4 * n0 / math.sqrt(n * frames), (est, n0)
    h = torch.tensor(0.5 + 0.5j)  # a faded frame: the residual after equalisation is n / h
    faded = np.mean([pilot_noise_power(received_pilots(n, snr, g, h).numpy()) for _ in range(frames)])
    assert abs(faded - n0 / 0.5) <= 4 * (n0 / 0.5) / math.sqrt(n * frames)
    for bad in (np.zeros(3, np.float32), np.zeros(0, np.float32), np.full(4, np.nan, np.float32),
                np.zeros(2 * 65, np.float32)):
        with pytest.raises(ValueError):
            pilot_noise_power(bad)


@pytest.mark.parametrize("channel", ["analog", "digital"])
def test_a_link_gets_its_snr_estimate_from_its_pilots(channel):
    """Devices send their frames' received pilots; the server's estimate per link is within 4
    standard errors of each link's set SNR (in dB: 4.34 / sqrt(n pilots)), a good link's too (an
    analog-style power estimate of a digital link's de-quantised z would say nothing); a view with
    malformed pilots is refused."""
    from edge_emulator.device.core import DeviceCore
    from edge_emulator.server.core import ServerCore

    system = make_system(channel="digital", bits=2, modulation="qpsk") if channel == "digital" else make_system()
    set_db = [-8.0, 0.0, 12.0, 20.0]
    devs = [DeviceCore(system, k, key=KEY, rejects=RejectCounter(), backbone=False, snr_db=set_db[k]) for k in range(K)]
    srv = ServerCore(system.cfg, system.decoder.state_dict(), key=KEY, rejects=RejectCounter(), deadline_s=0.05,
                     snr_window=128)
    f = torch.rand(A_IN)
    for frame in range(128):
        for k, d in enumerate(devs):
            env, _ = d.process_features(frame, f)
            srv.on_features(env, k)
    est = srv.snr_estimates()
    n = 128 * int(system.cfg.pilots)
    tol = 4 * 4.34 / math.sqrt(n)  # dB: 10 log10(1 + 1/sqrt(n)) ~ 4.34 / sqrt(n)
    # (the trimmed mean of exponential-like per-frame estimates is biased low by a little: 0.3 dB allowed)
    assert all(abs(e - s) <= tol + 0.3 for e, s in zip(est, set_db)), (est, set_db)
    bad = feat(200, 0, np.zeros(system.cfg.a_out, np.float32), pilots=np.zeros(3, np.float32))
    with pytest.raises(WireError) as e:
        srv.on_features(bad, 0)
    assert e.value.reason == "bad_pilots"


def test_an_analog_view_without_pilots_is_estimated_from_its_power():
    """An older device sends no pilots: on an analog link the server falls back to the received
    power per sample (``1 + sigma^2`` for unit-power z), on a digital one it adds nothing."""
    from edge_emulator.server.core import ServerCore

    system = make_system()
    a, rng = system.cfg.a_out, np.random.default_rng(3)
    srv = ServerCore(system.cfg, system.decoder.state_dict(), key=KEY, rejects=RejectCounter(), deadline_s=0.05,
                     snr_window=64)
    sigma2 = 10 ** (-0.0 / 10)  # 0 dB: the power estimate is fine this low
    for frame in range(64):
        x = rng.standard_normal(a)
        x *= math.sqrt(a) / np.linalg.norm(x)
        z = (x + rng.standard_normal(a) * math.sqrt(sigma2)).astype(np.float32)
        srv.on_features(feat(frame, 0, z), 0)
    assert abs(srv.snr_estimates()[0] - 0.0) < 1.0
    dig = make_system(channel="digital", bits=2, modulation="qpsk")
    srv_d = ServerCore(dig.cfg, dig.decoder.state_dict(), key=KEY, rejects=RejectCounter(), deadline_s=0.05)
    srv_d.on_features(feat(0, 0, np.ones(dig.cfg.a_out, np.float32)), 0)
    assert srv_d.snr_estimates()[0] is None


# --------------------------------------------------------------------------- rollout
def test_rollout_switches_exactly_at_the_commit_frame_and_never_mixes_versions():
    from edge_emulator.server.core import ServerCore

    old, new = make_system(0), make_system(1)
    rej = RejectCounter()
    srv = ServerCore(old.cfg, old.decoder.state_dict(), key=KEY, rejects=rej, deadline_s=0.05)
    a = old.cfg.a_out
    bundle = pack_bundle(new.decoder.state_dict(), version=1, party="server", key=KEY)
    # a bundle signed with another key, or with wrong shapes, or NaN: refused, nothing staged
    bad_key = pack_bundle(new.decoder.state_dict(), version=1, party="server", key=b"x" * 32)
    wrong = {k: torch.zeros(2, 2) for k in new.decoder.state_dict()}
    nan = {k: v.clone().fill_(float("nan")) for k, v in new.decoder.state_dict().items()}
    for payload, reason in ((bad_key, "bad_signature"),
                            (pack_bundle(wrong, version=1, party="server", key=KEY), "wrong_shape"),
                            (pack_bundle(nan, version=1, party="server", key=KEY), "non_finite"),
                            (pack_bundle(new.decoder.state_dict(), version=1, party="device/0", key=KEY), "wrong_party")):
        with pytest.raises(BundleRejected) as e:
            srv.vm.on_bundle(payload)
        assert e.value.reason == reason
    assert srv.vm.staged is None and srv.vm.active == 0
    assert srv.vm.on_bundle(bundle) == 1 and srv.vm.on_bundle(bundle) is None  # re-send ignored
    with pytest.raises(WireError):  # unsigned / mis-signed commits are refused
        srv.vm.on_commit(encode("commit", version=1, switch_frame=3, sha256={"server": sha_of(bundle)}))
    with pytest.raises(WireError):
        srv.vm.on_commit(signed_commit(1, 3, {"server": sha_of(bundle)}, key=b"y" * 32))
    with pytest.raises(WireError) as e:
        srv.vm.on_commit(signed_commit(1, 3, {"server": "0" * 64}))
    assert e.value.reason == "commit_sha_mismatch"
    srv.vm.on_commit(signed_commit(1, 3, {"server": sha_of(bundle)}))
    z = torch.randn(6, K, a)
    for fr in range(6):
        for k in range(K):
            v = 1 if fr >= 3 else 0
            if fr == 4 and k == 2:
                v = 0  # a straggler encoded with the old compressor after the switch
            srv.on_features(feat(fr, k, z[fr, k].numpy(), version=v), key_device=k)
    preds = {p["frame"]: p for p in srv.decode(srv.collect(timeout=0.01))}
    assert [preds[f]["version"] for f in range(6)] == [0, 0, 0, 1, 1, 1]
    ref_old = torch.softmax(old.server_decode(z[:3]), 1).detach().numpy()
    ref_new = torch.softmax(new.server_decode(z[[3, 5]]), 1).detach().numpy()
    np.testing.assert_allclose(np.stack([preds[f]["probs"] for f in range(3)]), ref_old, atol=1e-5)
    np.testing.assert_allclose(np.stack([preds[f]["probs"] for f in (3, 5)]), ref_new, atol=1e-5)
    assert preds[4]["mismatched"] and preds[4]["missing"] == [2] and not preds[4]["complete"]
    assert srv.counters["mismatched"] == 1 and srv.vm.active == 1


def test_device_encodes_like_the_joint_model_and_switches_at_the_frame():
    from edge_emulator.device.core import DeviceCore
    from edge_emulator.models.extractor import build_extractor
    from edge_emulator.transport import decode

    extractor, _ = build_extractor("resnet18", "none", seed=0)
    cfg = small_cfg(feature_dim=512, cr=0.05, snr_db=[100.0] * K)
    from edge_emulator.models.extractor import preprocess

    torch.manual_seed(0)
    system = EdgeInferenceSystem(cfg, extractor).eval()
    assert system.normalizer.enabled  # random-init backbone: the source statistics standardise f
    views = torch.randint(0, 255, (6, K, 3, 150, 150), dtype=torch.uint8)
    with torch.inference_mode():
        system.normalizer.fit(system.extract(views))
    dev = DeviceCore(system, 2, key=KEY, rejects=RejectCounter(), offer_every=2)
    view = views[0, 2]
    feat_b, offer_b = dev.process(4, view, label=3)
    m = decode(feat_b, "features")
    with torch.inference_mode():
        ref = system.device_compress(2, system.extractor(preprocess(view[None])))[0]
    np.testing.assert_allclose(m["z"], ref.numpy(), atol=2e-2)  # 100 dB link: z_hat ~ z
    o = decode(offer_b, "offer")
    assert o["frame"] == 4 and o.get("label") is None and o["f"].dtype == np.float16
    assert dev.process(5, view)[1] is None  # only every 2nd frame is offered
    from edge_emulator.device.core import device_state

    torch.manual_seed(5)
    new = EdgeInferenceSystem(cfg, None)
    new.normalizer.fit(torch.randn(8, K, 512))
    b = pack_bundle(device_state(new, 2), version=1, party="device/2", key=KEY)
    with pytest.raises(BundleRejected):  # a bare compressor state does not fit the device's bundle layout
        dev.vm.on_bundle(pack_bundle(new.compressors.devices[2].state_dict(), version=1, party="device/2", key=KEY))
    assert dev.vm.on_bundle(b) == 1
    dev.vm.on_commit(signed_commit(1, 8, {"device/2": sha_of(b)}))
    assert decode(dev.process(7, view)[0], "features")["version"] == 0
    m8 = decode(dev.process(8, view)[0], "features")
    assert m8["version"] == 1 and not np.allclose(m8["z"], m["z"], atol=0.1)


def test_adapter_rollout_persists_and_a_late_party_catches_up_through_the_queryable(tmp_path):
    """The adaptation service's rollout (signed bundles + commit, on disk) served by its queryable:
    a device and a server that start after the commit fetch it and switch at once; a restarted
    service still serves it. Real Zenoh sessions on loopback."""
    from edge_emulator.adapter.core import AdapterCore
    from edge_emulator.adapter.main import rollout_query_handler
    from edge_emulator.cache import FeatureSet
    from edge_emulator.emulator.net import fetch
    from edge_emulator.emulator.versioning import VersionManager
    from edge_emulator.device.core import device_state
    from edge_emulator.transport import KeySpace, ZenohConfig, free_port, open_session, safe_callback

    old, new = make_system(0), make_system(1)
    for s in (old, new):
        s.normalizer.fit(torch.randn(8, K, A_IN))
    src = FeatureSet(torch.randn(12, K, A_IN), torch.arange(12) % C, "src", old.cfg.classes)
    core = AdapterCore(old, src, tmp_path / "state", key=KEY, rejects=RejectCounter(), adapt_after=3)
    v = core.make_rollout(new, {"snr_target": [0.0] * K, "n_target": 3})
    core.commit(v, 40)
    core.finish(v, time.time())
    ks = KeySpace("units")
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohConfig(mode="router", listen=[ep])) as _router, \
            open_session(ZenohConfig(connect=[ep])) as a, open_session(ZenohConfig(connect=[ep])) as b:
        # a restarted service: a fresh core over the same state directory serves the same rollout
        core2 = AdapterCore(old, src, tmp_path / "state", key=KEY, rejects=RejectCounter(), adapt_after=3)
        assert core2.state == "committed" and core2.st["published"] == 1
        q = a.declare_queryable(ks.rollout_all(), safe_callback(rollout_query_handler(core2, ks), RejectCounter()))
        time.sleep(0.3)
        rej = RejectCounter()
        dstate = device_state(old, 1)
        dev = VersionManager("device/1", KEY, {n: tuple(t.shape) for n, t in dstate.items()}, rej, initial_state=dstate)
        srv = VersionManager("server", KEY, {n: tuple(t.shape) for n, t in old.decoder.state_dict().items()}, rej)
        for vm, sel in ((dev, ks.rollout_device_all(1)), (srv, ks.rollout_server_all())):
            assert fetch(b, sel, lambda p, k, vm=vm: vm.on_bundle(p), timeout=5) == 1
            assert fetch(b, ks.rollout_commit(), lambda p, k, vm=vm: vm.on_commit(p), timeout=5) == 1
            assert vm.version_for(39) == 0 and vm.version_for(40) == 1
            assert vm.advance(100) == 1  # the switch frame is past: switch at the first frame
        torch.testing.assert_close(dev.states[1]["compressor.linear.weight"], new.compressors.devices[1].linear.weight)
        torch.testing.assert_close(srv.states[1]["net.0.weight"], new.decoder.net[0].weight)
        assert rej.total == 0
        q.undeclare()


def test_server_files_a_burst_like_one_view_at_a_time():
    """on_features_many (the server's features thread) files a burst under one lock with the
    same refusals, counted by reason, as on_features one by one."""
    from edge_emulator.server.core import ServerCore

    system = make_system()
    a = system.cfg.a_out
    z = np.random.default_rng(0).standard_normal((4, a)).astype(np.float32)
    burst = [(feat(3, k, z[k]), k, time.time()) for k in range(4)]
    burst += [(b"\xc1garbage", 0, time.time()), (feat(3, 1, z[1]), 1, time.time()), (feat(4, 9, z[0]), 9, time.time()),
              (feat(4, 0, z[0]), 0, time.time())]
    one, many = (ServerCore(system.cfg, system.decoder.state_dict(), key=KEY, rejects=RejectCounter(),
                            clock=FrameClock(fps=4.0, t0=time.time() - 1)) for _ in range(2))
    completed = 0
    for payload, k, t in burst:
        try:
            completed += one.on_features(payload, key_device=k, t_recv=t)
        except WireError as e:
            one.rejects.inc(e.reason)
    assert many.on_features_many(burst) == completed == 1
    assert many.rejects.snapshot() == one.rejects.snapshot() == {"not_msgpack": 1, "duplicate_view": 1,
                                                                   "unknown_device": 1}
    p1, p2 = one.decode(one.take_ready()), many.decode(many.take_ready())
    assert [p["frame"] for p in p2] == [3] and p2[0]["complete"]
    np.testing.assert_allclose(p1[0]["probs"], p2[0]["probs"])
    assert many.counters["views"] == one.counters["views"] == 5 and len(many.open) == 1  # frame 4 waits

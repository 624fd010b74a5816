"""Continuous adaptation, without the network: the drift detectors and the round scheduler from
synthetic signals, the server's health window, the CR policy and a version of another CR
carried by the rollout (device, server), and the adaptation service's rounds (channel, domain)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch

from edge_emulator.adapter.drift import (ChannelDetector, DomainDetector, DriftConfig, DriftState, FeatureMonitor,
                                         HoldDetector, health_votes)
from edge_emulator.adapter.rounds import CrPolicy, RoundScheduler, Trigger, accuracy_around, symbols_per_frame
from edge_emulator.config import SystemConfig
from edge_emulator.models import EdgeInferenceSystem
from edge_emulator.server.health import HealthMonitor
from edge_emulator.twosample import median_bandwidth, mmd2_unbiased, permutation_test
from edge_emulator.transport import RejectCounter, encode, pack_bundle

KEY = bytes(range(32))
K, A_IN, C = 4, 32, 5


def make_system(seed: int = 0, cr: float = 0.25) -> EdgeInferenceSystem:
    torch.manual_seed(seed)
    cfg = SystemConfig(num_classes=C, classes=[f"c{i}" for i in range(C)], num_devices=K, backbone="resnet18",
                       feature_dim=A_IN, cr=cr, snr_db=[10.0] * K)
    return EdgeInferenceSystem(cfg, None).eval()


# --------------------------------------------------------------------------- the state machines
def test_hold_detector_needs_the_hold_time_and_forgets_a_short_excursion():
    h = HoldDetector(5.0)
    assert h.update(True, 0.0) is DriftState.SUSPECT
    assert h.update(True, 4.9) is DriftState.SUSPECT
    assert h.update(False, 5.0) is DriftState.STABLE  # back within before the hold: nothing
    assert h.update(True, 6.0) is DriftState.SUSPECT
    assert h.update(True, 10.9, settled=True) is DriftState.SUSPECT
    assert h.update(True, 11.0, settled=False) is DriftState.SUSPECT  # not settled yet
    assert h.update(True, 11.5) is DriftState.DRIFTED
    assert h.update(False, 12.0) is DriftState.DRIFTED  # stays until reset
    h.reset()
    assert h.state is DriftState.STABLE


def test_hold_detector_release_debounces_a_borderline_signal():
    h = HoldDetector(10.0, release_s=5.0)
    assert h.update(True, 0.0) is DriftState.SUSPECT
    assert h.update(False, 4.0) is DriftState.SUSPECT  # one report within: the hold goes on
    assert h.update(False, 8.0) is DriftState.SUSPECT
    assert h.update(True, 10.0) is DriftState.DRIFTED  # beyond 10 s since it went SUSPECT
    h.reset()
    h.update(True, 0.0)
    assert h.update(False, 1.0) is DriftState.SUSPECT
    assert h.update(False, 6.0) is DriftState.STABLE  # within for the release time: back


def _feed(det, values_per_link, t0=0.0):
    t, st = t0, None
    for row in values_per_link:
        st = det.update(row, t)
        t += 1.0
    return st, t


def test_channel_detector_fires_on_a_held_settled_fade_of_one_link_only():
    rng = np.random.default_rng(0)
    det = ChannelDetector(4, DriftConfig(snr_hold_s=6.0))
    calm = [[5.0 + rng.normal(0, 0.1) for _ in range(4)] for _ in range(20)]
    st, t = _feed(det, calm)
    assert st is DriftState.STABLE and det.ref[1] == pytest.approx(5.0, abs=0.3)
    assert det.thr[1] == pytest.approx(3.0)  # the floor: 4 x 0.1 dB spread is below it
    # link 2 fades through a ramp (the server's window turning over) to -15 dB
    ramp = [[5.0, x, 5.0, 5.0] for x in (1.0, -6.0, -12.0, -14.5)] + [[5.0, -15.0, 5.0, 5.0]] * 12
    states = []
    for row in ramp:
        states.append(det.update(row, t))
        t += 1.0
    assert states[0] is DriftState.SUSPECT and DriftState.DRIFTED in states
    first = states.index(DriftState.DRIFTED)
    assert first >= 6  # the hold time at least
    assert det.drifted_links() == [1]
    assert det.current()[1] == pytest.approx(-15.0) and det.current()[0] == pytest.approx(5.0)


def test_a_link_that_faded_while_the_round_trained_is_a_drift_of_the_new_version():
    """The reference after a committed round is the SNR it trained at, not the level found live."""
    rng = np.random.default_rng(2)
    live = [[5.0 + rng.normal(0, 0.1), -15.0 + rng.normal(0, 0.1)] for _ in range(20)]
    plain = ChannelDetector(2, DriftConfig(snr_hold_s=6.0))
    st, _ = _feed(plain, live)
    assert st is DriftState.STABLE and plain.ref[1] == pytest.approx(-15.0, abs=0.3)  # the old behaviour
    after_round = ChannelDetector(2, DriftConfig(snr_hold_s=6.0))
    after_round.reset([5.0, 5.0])  # the round trained with both links at 5 dB
    st, _ = _feed(after_round, live)
    assert st is DriftState.DRIFTED and after_round.drifted_links() == [1]
    assert after_round.ref == [5.0, 5.0] and after_round.thr[1] == pytest.approx(3.0)


def test_channel_detector_ignores_noise_and_one_spike():
    rng = np.random.default_rng(1)
    det = ChannelDetector(2, DriftConfig(snr_hold_s=3.0))
    rows = [[5 + rng.normal(0, 0.5), 0 + rng.normal(0, 0.5)] for _ in range(60)]
    rows[30] = [-20.0, 0.0]  # one outlying report
    states = [det.update(r, float(i)) for i, r in enumerate(rows)]
    assert DriftState.DRIFTED not in states
    # the threshold grows with the reference's spread (z x sd) when that is above the floor
    noisy = ChannelDetector(1, DriftConfig(snr_threshold_db=0.5, z=4.0))
    for i, x in enumerate([0.0, 2.0, -2.0, 1.0, -1.0]):
        noisy.update([x], float(i))
    assert noisy.thr[0] == pytest.approx(4.0 * np.std([0.0, 2.0, -2.0, 1.0, -1.0], ddof=1))


def test_channel_detector_ignores_a_noisy_estimate_above_its_ceiling():
    """A 20 dB link whose estimate wanders 13-30 dB (a small difference of powers): no drift
    against its trained 20 dB; a fade to -15 dB is one; the round trains at the estimates as
    they are (not capped)."""
    det = ChannelDetector(2, DriftConfig(snr_hold_s=0.0, snr_calib=3, snr_settle=2))
    det.reset([20.0, 20.0])
    rng = np.random.default_rng(0)
    for i in range(40):
        assert det.update([float(rng.uniform(13, 30)), 20.0], float(i)) is DriftState.STABLE
    assert det.ref == [10.0, 10.0]
    for i in range(40, 43):
        det.update([20.0, -15.0], float(i))
    assert det.state is DriftState.DRIFTED and det.drifted_links() == [1]
    assert det.current() == [20.0, -15.0]
    det.update([27.0, -15.0], 43.0)  # the good link's estimate wanders on: the round keeps its trained 20 dB
    assert det.round_snrs() == [20.0, -15.0] and det.current()[0] == 23.5


def _health(conf=0.9, ent=0.3, kept=0.95, mmd_z=0.0, n=64, ref_n=64, version=1.0, **kw):
    h = {"version": version, "window": 64.0, "n": float(n), "ref_n": float(ref_n), "epsilon": 0.6,
         "confidence": conf, "confidence_sd": 0.1, "ref_confidence": 0.9, "ref_confidence_sd": 0.1,
         "entropy": ent, "entropy_sd": 0.2, "ref_entropy": 0.3, "ref_entropy_sd": 0.2,
         "kept": kept, "kept_sd": 0.2, "ref_kept": 0.95, "ref_kept_sd": 0.2,
         "mmd_z": mmd_z, "mmd_link": 0.0}
    h.update(kw)
    return h


def test_health_votes_thresholds_are_z_standard_errors_of_the_reference():
    se = np.sqrt(0.1 ** 2 / 64 + 0.1 ** 2 / 64)
    assert health_votes(_health(conf=0.9 - 3.9 * se), 4.0)["confidence"] is False
    assert health_votes(_health(conf=0.9 - 4.1 * se), 4.0)["confidence"] is True
    assert health_votes(_health(conf=0.99), 4.0)["confidence"] is False  # better is never a drift
    assert set(health_votes(_health(), 4.0)) == {"confidence", "entropy", "kept"}  # the server's MMD: shown, no vote
    assert health_votes(_health(n=10), 4.0) is None  # the window is not full yet


def test_domain_detector_needs_the_feature_test_or_two_prediction_votes_a_hold_and_a_quiet_channel():
    det = DomainDetector(DriftConfig(domain_hold_s=5.0))
    bad = _health(conf=0.6, ent=1.0, kept=0.5)
    one = _health(conf=0.6)  # one prediction signal: not enough
    assert det.update(one, 1, 0.0) is DriftState.STABLE
    assert det.update(bad, 1, 1.0, channel_quiet=False) is DriftState.STABLE  # a link is moving: wait
    assert det.update(bad, 2, 2.0) is DriftState.STABLE  # health of another version than the live one
    assert det.update(bad, 1, 3.0) is DriftState.SUSPECT
    assert det.update(bad, 1, 8.0) is DriftState.DRIFTED
    assert det.votes == {"confidence": True, "entropy": True, "kept": True}
    # a confidently wrong model: the predictions look *better*, the cameras' features moved
    hidden = DomainDetector(DriftConfig(domain_hold_s=5.0))
    overconfident = _health(conf=0.97, ent=0.1, kept=0.99)
    assert hidden.update(overconfident, 1, 0.0) is DriftState.STABLE
    moved = {"mmd": 0.3, "p": 1 / 201, "n_ref": 80, "n": 64}
    assert hidden.update_features(moved, 1.0) is DriftState.SUSPECT
    assert hidden.update(overconfident, 1, 3.0, channel_quiet=False) is DriftState.SUSPECT  # features: no SNR gate
    assert hidden.update_features(moved, 6.0) is DriftState.DRIFTED
    assert hidden.to_json()["features"]["beyond"] is True
    calm = DomainDetector(DriftConfig(domain_hold_s=0.0))
    assert calm.update_features({"mmd": 0.0, "p": 0.4, "n_ref": 80, "n": 64}, 0.0) is DriftState.STABLE
    assert calm.update_features(None, 1.0) is DriftState.STABLE  # not judged


def test_permutation_test_matches_the_mmd_definition_and_holds_its_level():
    rng = np.random.default_rng(5)
    x, y = rng.normal(size=(30, 6)), rng.normal(size=(20, 6))
    bw = median_bandwidth(x)
    mmd, _ = permutation_test([x], [y], permutations=20, rng=rng, bandwidths=[bw])
    assert mmd == pytest.approx(mmd2_unbiased(y, x, bw), rel=1e-9, abs=1e-12)  # the Gram form = the definition
    # two blocks: the sum kernel's MMD is the sum of the blocks' MMDs
    x2, y2 = rng.normal(size=(30, 3)) * 5, rng.normal(size=(20, 3)) * 5
    two, _ = permutation_test([x, x2], [y, y2], permutations=20, rng=rng, bandwidths=[bw, 7.0])
    assert two == pytest.approx(mmd2_unbiased(y, x, bw) + mmd2_unbiased(y2, x2, 7.0), rel=1e-9)
    # under the null the p-value is (nearly) uniform: about alpha of the tests reject at alpha
    ps = [permutation_test([rng.normal(size=(40, 4))], [rng.normal(size=(20, 4))], permutations=99, rng=rng)[1]
          for _ in range(200)]
    assert 0.0 <= np.mean(np.array(ps) < 0.1) <= 0.2 and 0.35 < np.mean(ps) < 0.65
    # a shift: the smallest p-value the permutations allow
    _, p = permutation_test([rng.normal(size=(40, 4))], [rng.normal(size=(20, 4)) + 1.5], permutations=99, rng=rng)
    assert p == pytest.approx(1 / 100)


def test_feature_monitor_judges_the_newest_window_against_the_training_samples():
    rng = np.random.default_rng(6)
    mon = FeatureMonitor(window=32, permutations=99, max_ref=64)
    assert mon.test(rng.normal(size=(40, K, 8))) is None  # no reference yet
    mon.set_reference(rng.normal(size=(200, K, 8)))
    assert len(mon.ref) == 64 and len(mon.bandwidths) == K
    assert mon.test(rng.normal(size=(20, K, 8))) is None  # not a window yet
    same = mon.test(rng.normal(size=(50, K, 8)))
    assert same["n"] == 32 and same["n_ref"] == 64 and same["p"] > 0.01
    live = rng.normal(size=(40, K, 8))
    live[:, 1] += 1.0  # one camera's scene changed
    assert mon.test(live)["p"] == pytest.approx(1 / 100)


# --------------------------------------------------------------------------- the scheduler
def test_rounds_never_overlap_and_one_request_waits():
    s = RoundScheduler([], None)
    assert s.request(Trigger.CHANNEL, 1.0, "link 2", [5, -15, 5, 5]) == "ready"
    req = s.take()
    s.open(Trigger.CHANNEL, 1.0, req["reason"], {"snr_db": req["snr_db"]})
    with pytest.raises(RuntimeError, match="never overlap"):
        s.open(Trigger.DOMAIN, 2.0, "x", {})
    assert s.request(Trigger.CHANNEL, 2.0, "link 3", [5, -15, -15, 5]) == "queued"
    assert s.take() is None  # a round is open
    assert s.request(Trigger.DOMAIN, 3.0, "health") == "merged"  # domain replaces the pending channel request
    assert s.request(Trigger.CHANNEL, 4.0, "link 1") == "merged" and s.pending["trigger"] == "domain"
    s.close("committed", 5.0, version=2)
    assert s.rounds[0]["outcome"] == "committed" and s.rounds[0]["ended_at"] == 5.0
    nxt = s.take()
    assert nxt["trigger"] == "domain" and s.pending is None
    r = s.open(Trigger.DOMAIN, 6.0, nxt["reason"], {})
    assert r["number"] == 2


def test_a_pending_channel_request_the_last_round_covered_is_dropped():
    s = RoundScheduler([], None)
    s.open(Trigger.DOMAIN, 0.0, "x", {})
    s.request(Trigger.CHANNEL, 1.0, "link 2", [5.0, -15.0])
    s.close("committed", 2.0)
    assert s.drop_superseded([5.0, -14.0], 3.0) and s.pending is None
    s.request(Trigger.CHANNEL, 3.0, "link 2", [5.0, -15.0])
    assert not s.drop_superseded([5.0, 5.0], 3.0) and s.pending is not None


def test_cr_policy_follows_the_paper_with_a_hysteresis():
    p = CrPolicy()
    assert p.choose([5, -15, 5, 5], 0.1, 0.1) == 0.1  # UDA + KD, same CR
    assert p.choose([5, -17, 5, 5], 0.1, 0.1) == 0.25  # below -16 dB: the larger CR
    assert p.choose([5, -12, 5, 5], 0.25, 0.1) == 0.25  # between: keep
    assert p.choose([5, -5, 5, 5], 0.25, 0.1) == 0.1  # above -10 dB: back
    assert CrPolicy(enabled=False).choose([-20] * 4, 0.1, 0.1) == 0.1
    cfg = make_system().cfg
    assert symbols_per_frame(cfg, cfg.a_out) == K * cfg.a_out


def test_accuracy_around_scores_the_version_before_and_after_each_round():
    preds = [{"version": 1, "pred": 0, "label": 0 if i % 2 else 1, "t_decision": 90.0 + i * 0.1} for i in range(100)]
    preds += [{"version": 2, "pred": 0, "label": 0, "t_decision": 102.0 + i * 0.1} for i in range(50)]
    out = accuracy_around([{"number": 2, "trigger": "channel", "version": 2, "started_at": 100.0}], preds, 30.0)
    assert out[0]["accuracy_before"] == pytest.approx(0.5) and out[0]["accuracy_after"] == 1.0
    assert out[0]["labeled_before"] == 100 and out[0]["labeled_after"] == 50


# --------------------------------------------------------------------------- the server's health
def test_mmd_is_near_zero_for_one_distribution_and_large_for_a_shift():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(64, 8)), rng.normal(size=(64, 8))
    bw = median_bandwidth(a)
    same, shifted = mmd2_unbiased(a, b, bw), mmd2_unbiased(a, b + 1.0, bw)
    assert abs(same) < 0.05 < shifted


def test_health_monitor_captures_a_reference_per_version_then_slides():
    rng = np.random.default_rng(0)
    h = HealthMonitor(window=16)

    def batch(n, conf, shift=0.0):
        p = np.full((n, C), (1 - conf) / (C - 1))
        p[:, 0] = conf
        return p, rng.normal(size=(n, 12)) + shift

    h.add(1, *batch(16, 0.9))
    s = h.snapshot()
    assert s["ref_n"] == 16 and s["n"] == 0 and s["ref_confidence"] == pytest.approx(0.9) and s["ref_kept"] == 1.0
    assert s.get("mmd_z") is None and s["mmd_null_l0"] is not None
    h.add(1, *batch(16, 0.9))
    calm = h.snapshot()
    h.add(1, *batch(16, 0.5, shift=2.0))
    moved = h.snapshot()
    assert moved["confidence"] == pytest.approx(0.5) and moved["kept"] == 0.0
    assert calm["mmd_z"] < 4.0 < 10.0 < moved["mmd_z"] and moved["mmd_link"] == 0.0
    assert moved["mmd_l0"] > calm["mmd_l0"] + 10 * calm["mmd_null_sd_l0"]
    assert health_votes(moved, 4.0) is not None and sum(health_votes(moved, 4.0).values()) >= 3
    h.add(0, *batch(4, 0.1))  # stragglers of an older version: ignored
    assert h.snapshot()["confidence"] == pytest.approx(0.5)
    h.add(2, *batch(4, 0.9))  # a new version: a new reference
    assert h.snapshot()["version"] == 2 and h.snapshot()["ref_n"] == 4


def test_per_link_mmd_sees_a_shift_that_one_noisy_link_hides_from_a_joint_kernel():
    """Three links of 8 floats: link 1 at low SNR (noise 30x the signal power), the domain shift
    in links 0 and 2 only. Per link, the shift stands far above the split-half null; over the
    concatenation the noisy link sets the kernel's distances and the shift nearly vanishes."""
    rng = np.random.default_rng(3)
    n, a = 64, 8

    def frames(shift):
        z = rng.normal(size=(n, 3, a))
        z[:, 0] += shift
        z[:, 2] += shift
        z[:, 1] = rng.normal(scale=np.sqrt(30.0), size=(n, a))
        return z.reshape(n, -1)

    h = HealthMonitor(window=n, num_links=3)
    p = np.full((n, C), 1.0 / C)
    h.add(1, p, frames(0.0))
    h.add(1, p, frames(1.0))
    s = h.snapshot()
    assert s["mmd_z"] > 8.0 and s["mmd_link"] in (0.0, 2.0)
    zl1 = (s["mmd_l1"] - s["mmd_null_l1"]) / s["mmd_null_sd_l1"]
    assert zl1 < 4.0  # the noisy link alone shows nothing
    ref, live = frames(0.0), frames(1.0)  # the joint kernel on fresh windows of the same two domains
    bw = median_bandwidth(ref)
    halves = [mmd2_unbiased(ref[i[:n // 2]], ref[i[n // 2:]], bw) for i in (rng.permutation(n) for _ in range(16))]
    joint_z = (mmd2_unbiased(live, ref, bw) - np.mean(halves)) / np.std(halves)
    assert joint_z < 4.0  # under the detector's threshold: the shift is hidden


def test_server_reports_health_of_complete_frames_in_status():
    from edge_emulator.server.core import ServerCore

    system = make_system()
    srv = ServerCore(system.cfg, system.decoder.state_dict(), key=KEY, rejects=RejectCounter(), deadline_s=0.05,
                     health_window=8)
    rng = np.random.default_rng(0)
    now = time.time()
    for f in range(20):
        for k in range(K if f % 5 else K - 1):  # every fifth frame misses a view: not in the health
            srv.on_features(encode("features", frame=f, device=k, version=0, t_capture=now, t_send=now,
                                   z=rng.normal(size=system.cfg.a_out).astype(np.float32), label=None), k)
        srv.decode(srv.take_ready())
    srv.decode(srv.collect(timeout=0.0, now=time.time() + 1.0))
    h = srv.status()["info"]["health"]
    assert h["version"] == 0 and h["ref_n"] == 8 and h["n"] == 8  # 16 complete of 20
    json.dumps(srv.status())  # JSON-ready
    # and the snr message's schema takes it
    from edge_emulator.transport import decode
    msg = decode(encode("snr", t=now, snr_db=[1.0] * K, health=h, snr_views=[3] * K), "snr")
    assert msg["health"]["ref_n"] == 8


# --------------------------------------------------------------------------- a version with another CR
def test_a_version_with_a_larger_cr_is_carried_by_the_rollout_to_device_and_server():
    """A bundle whose signed meta names another a_out: the device builds the new compressor, the
    server decodes that version's views with the new decoder, and a view of the wrong length for
    its version is refused (``wrong_shape``); frames never mix the two sizes."""
    from edge_emulator.device.core import DeviceCore, device_state
    from edge_emulator.server.core import ServerCore
    from edge_emulator.transport import decode

    base = make_system(cr=0.25)
    big = make_system(seed=1, cr=0.5)
    assert big.cfg.a_out == 2 * base.cfg.a_out
    rej_d, rej_s = RejectCounter(), RejectCounter()
    dev = DeviceCore(base, 0, key=KEY, rejects=rej_d, backbone=False)
    srv = ServerCore(base.cfg, base.decoder.state_dict(), key=KEY, rejects=rej_s, deadline_s=0.05)
    meta = {"a_out": big.cfg.a_out}
    assert dev.vm.on_bundle(pack_bundle(device_state(big, 0), version=1, party="device/0", key=KEY, meta=meta)) == 1
    dec = {n: t.contiguous() for n, t in big.decoder.state_dict().items()}
    assert srv.vm.on_bundle(pack_bundle(dec, version=1, party="server", key=KEY, meta=meta)) == 1
    # a bundle whose meta lies about its shape is refused
    from edge_emulator.emulator.versioning import VersionManager
    from edge_emulator.transport import BundleRejected
    vm = VersionManager("server", KEY, {n: tuple(t.shape) for n, t in base.decoder.state_dict().items()},
                        RejectCounter(), shapes_for=srv.vm.shapes_for)
    with pytest.raises(BundleRejected) as e:
        vm.on_bundle(pack_bundle(dec, version=1, party="server", key=KEY, meta={"a_out": base.cfg.a_out}))
    assert e.value.reason == "wrong_shape"
    with pytest.raises(BundleRejected):
        vm.on_bundle(pack_bundle(dec, version=1, party="server", key=KEY, meta={"a_out": 10 ** 6}))
    commit = {"version": 1, "switch_frame": 5, "sha256": {}}
    dev.vm._apply_commit(commit)
    srv.vm._apply_commit(commit)
    f = torch.randn(A_IN)
    sizes = {}
    for frame in range(3, 8):
        feat, _ = dev.process_features(frame, f)
        m = decode(feat, "features")
        sizes[frame] = (m["version"], len(m["z"]))
        srv.on_features(feat, 0)
        for k in range(1, K):  # the other devices: their own version's size
            a = big.cfg.a_out if frame >= 5 else base.cfg.a_out
            srv.on_features(encode("features", frame=frame, device=k, version=int(frame >= 5), t_capture=time.time(),
                                   t_send=time.time(), z=np.ones(a, np.float32), label=None), k)
    assert sizes == {3: (0, 8), 4: (0, 8), 5: (1, 16), 6: (1, 16), 7: (1, 16)}
    out = srv.decode(srv.take_ready())
    assert [(p["frame"], p["version"], p["mismatched"], p["complete"]) for p in out] == \
        [(f, int(f >= 5), False, True) for f in range(3, 8)]
    with pytest.raises(Exception) as e:  # a version-1 view of the old size
        srv.on_features(encode("features", frame=9, device=1, version=1, t_capture=time.time(), t_send=time.time(),
                               z=np.ones(base.cfg.a_out, np.float32), label=None), 1)
    assert getattr(e.value, "reason", None) == "wrong_shape"
    assert srv.status()["info"]["a_out"] == big.cfg.a_out


# --------------------------------------------------------------------------- the adaptation service's rounds
def _offer(frame: int, k: int, f: np.ndarray, version: int = 0) -> bytes:
    return encode("offer", frame=frame, device=k, version=version, f=f.astype(np.float16), t=time.time())


def _collect(core, frames, rng, shift=0.0):
    for fr in frames:
        for k in range(K):
            core.on_offer(_offer(fr, k, rng.normal(size=A_IN) + shift), k)


def _snr(core, values):
    core.on_snr(encode("snr", t=time.time(), snr_db=[float(v) for v in values]))


def _train_and_finish(core):
    new, hist = core.train()
    v = core.make_rollout(new, hist)
    core.finish(v, time.time())  # (the acknowledgements and the commit: tests/test_emulator_attacks.py)
    return v, new


def test_the_adaptation_service_runs_channel_domain_and_larger_cr_rounds_by_itself(tmp_path):
    """Initial round; a held fade of link 2 -> a KD-only channel round at the new SNRs (health is
    not judged meanwhile); a domain drift restarts the collection (old offers refused) and runs
    full DASEIN, a channel drift during it waits and runs after it; a fade below the CR policy's
    threshold rolls out a larger a_out; all persisted."""
    from edge_emulator.adapter.core import AdapterCore
    from edge_emulator.cache import FeatureSet
    from edge_emulator.emulator.common import FrameClock
    from edge_emulator.transport import WireError, decode

    system = make_system()
    src = FeatureSet(torch.randn(20, K, A_IN), torch.arange(20) % C, "src", system.cfg.classes)
    clock = FrameClock(fps=10.0, t0=time.time() - 100.0)
    drift = DriftConfig(snr_hold_s=0.0, snr_calib=3, snr_settle=2, domain_hold_s=0.0)
    kw = dict(key=KEY, rejects=RejectCounter(), adapt_after=6, clock=clock, drift=drift,
              cr_policy=CrPolicy(boost_cr=0.5), adapt_kw={"epochs": 1, "finetune_epochs": 1, "batch_size": 4},
              teacher_ensemble=2)
    core = AdapterCore(system, src, tmp_path / "state", **kw)
    rng = np.random.default_rng(0)
    now_frame = clock.frame_at(time.time())
    try:
        _collect(core, range(now_frame - 20, now_frame - 14), rng)
        for _ in range(3):
            _snr(core, [5, 5, 5, 5])
        assert core.ready() and core.poll_rounds() is None  # nothing live yet: no drift rounds
        core.start_training()
        v1, _ = _train_and_finish(core)
        r1 = core.st["rounds"][0]
        assert (v1, r1["trigger"], r1["outcome"], r1["version"]) == (1, "initial", "committed", 1)
        assert r1["inputs"]["snr_db"] == [5.0] * 4 and r1["inputs"]["n_target"] == 6 and r1["ended_at"] >= r1["started_at"]
        # link 2 fades; the detector calibrates on the live level first
        for _ in range(3):
            _snr(core, [5, 5, 5, 5])
        assert core.poll_rounds() is None and core.state == "committed"
        for _ in range(2):
            _snr(core, [5, -15, 5, 5])
        r2 = core.poll_rounds()
        assert r2["trigger"] == "channel" and r2["inputs"]["snr_db"] == [5.0, -15.0, 5.0, 5.0]
        assert r2["inputs"]["step"] == "kd" and core.state == "training"
        # the health of a version about to be replaced is not judged while a round is open
        core.on_health(_health(conf=0.4, ent=1.5, kept=0.2, mmd_z=100.0, version=1.0))
        assert core.poll_rounds() is None and core.sched.pending is None
        new, hist = core.train()
        assert hist["implementation"].endswith("(KD only)")
        assert new.cfg.snr_db == [5.0, -15.0, 5.0, 5.0] and new.cfg.a_out == system.cfg.a_out
        v2 = core.make_rollout(new, hist)
        core.finish(v2, time.time())
        assert core.st["rounds"][1]["outcome"] == "committed" and core.st["rounds"][1]["version"] == 2
        # version 2's health against its own reference, the channel calibrated again: a domain drift
        for _ in range(3):
            _snr(core, [5, -15, 5, 5])
        core.on_health(_health(conf=0.4, ent=1.5, kept=0.2, mmd_z=100.0, version=2.0))
        r3 = core.poll_rounds()
        assert r3["trigger"] == "domain" and core.state == "collecting" and core.store.num_complete == 0
        with pytest.raises(WireError) as e:  # an offer of a frame before the drift
            core.on_offer(_offer(now_frame - 10, 0, rng.normal(size=A_IN)), 0)
        assert e.value.reason == "stale_offer"
        assert not core.ready()
        # a channel drift (link 3) during the domain round: queued behind it, never beside it
        for _ in range(2):
            _snr(core, [5, -15, -15, 5])
        assert core.poll_rounds() is None and core.sched.pending["trigger"] == "channel"
        _collect(core, range(r3_from := core.st["collect_from"], r3_from + 6), rng, shift=1.0)
        assert core.ready()
        core.start_training()
        v3, _ = _train_and_finish(core)
        r3 = core.st["rounds"][2]
        assert (r3["trigger"], r3["version"], r3["inputs"]["n_target"], r3["inputs"]["step"]) == ("domain", 3, 6, "dasein")
        r4 = core.poll_rounds()  # the queued channel round, at the SNRs it was asked for
        assert r4["trigger"] == "channel" and r4["inputs"]["snr_db"] == [5.0, -15.0, -15.0, 5.0]
        v4, _ = _train_and_finish(core)
        # a fade below -16 dB: the CR policy's larger CR, a new a_out in the signed bundles
        for _ in range(3):
            _snr(core, [5, -15, -15, 5])
        for _ in range(2):
            _snr(core, [5, -19, -15, 5])
        r5 = core.poll_rounds()
        assert r5["inputs"]["cr"] == 0.5 and r5["inputs"]["step"] == "dasein"
        assert r5["inputs"]["symbols_per_frame"] == K * 16
        v5, new5 = _train_and_finish(core)
        assert new5.cfg.a_out == 16 and core.st["rollouts"][v5]["a_out"] == 16
        header = json.loads(decode(core.bundles(v5)["server"], "weights")["header"])
        assert header["meta"]["a_out"] == 16
        assert [r["trigger"] for r in core.st["rounds"]] == ["initial", "channel", "domain", "channel", "channel"]
    finally:
        core.close()
    again = AdapterCore(system, src, tmp_path / "state", **kw)  # a restart keeps the rounds and the teacher
    try:
        assert [r["number"] for r in again.st["rounds"]] == [1, 2, 3, 4, 5] and again.live_cr() == 0.5
        # the teacher: the ensemble of 2 seeds x the grid's 3 UDA points (lambda_uda 0.1, 0.5, 1)
        assert len(again.teacher) == 6 and all(t is not system and t.cfg.a_out == 16 for t in again.teacher)
    finally:
        again.close()


def test_the_service_keeps_collecting_and_its_feature_test_sees_a_domain_the_predictions_hide(tmp_path):
    """With drift on, the devices are asked for offers in every state, the rolling store keeps the
    newest samples, and a committed version's training samples are its feature reference (kept on
    disk): a window of another distribution is a domain drift with no health report at all; a
    window of the training distribution is not."""
    from edge_emulator.adapter import core as core_mod
    from edge_emulator.adapter.core import AdapterCore
    from edge_emulator.cache import FeatureSet
    from edge_emulator.emulator.common import FrameClock

    system = make_system()
    src = FeatureSet(torch.randn(20, K, A_IN), torch.arange(20) % C, "src", system.cfg.classes)
    clock = FrameClock(fps=10.0, t0=time.time() - 100.0)
    drift = DriftConfig(domain_hold_s=0.0, keep_samples=100)
    kw = dict(key=KEY, rejects=RejectCounter(), adapt_after=40, clock=clock, drift=drift,
              adapt_kw={"epochs": 1, "finetune_epochs": 1, "batch_size": 8})
    core = AdapterCore(system, src, tmp_path / "state", **kw)
    rng = np.random.default_rng(0)
    start = clock.frame_at(time.time()) - 250
    try:
        _collect(core, range(start, start + 40), rng)
        core.start_training()
        assert core.wants_offers()  # while training too
        v1, _ = _train_and_finish(core)
        assert core.wants_offers() and core.state == "committed"
        assert core.features.ref is not None and len(core.features.ref) == 40
        _collect(core, range(start + 40, start + 150), rng)  # the same place: 150 offered, 100 kept
        assert core.store.num_complete == 100 and core.store.counters()["evicted_oldest"] == 50
        t = time.time()
        res = core.check_features(t)
        assert res is not None and res["p"] > drift.feature_alpha and core.domain.state is DriftState.STABLE
        assert core.check_features(t + 0.1) is None  # at most once a second
        _collect(core, range(start + 150, start + 214), rng, shift=1.0)  # the scene changed
        assert core.poll_rounds(t + 2.0)["trigger"] == "domain"  # no health report was needed
        assert "cameras' features" in core.st["rounds"][-1]["reason"]
        assert core.state == "collecting" and core.store.num_complete == 0
        assert core.check_features(t + 4.0) is None  # not judged while the domain round collects
    finally:
        core.close()
    again = AdapterCore(system, src, tmp_path / "state", **kw)  # the reference survives a restart
    try:
        assert again.features.ref is not None and len(again.features.ref) == 40
    finally:
        again.close()
    assert core_mod.REFERENCE_MAX >= 40


def test_a_data_round_comes_when_the_store_has_grown_and_a_fade_preempts_it(tmp_path):
    """The live version learned from 10 samples; with 40 in (growth 4) a data round trains full
    DASEIN on all of them; a channel request while it trains stops it at its next epoch (closed
    as ``preempted``, the live version stays) and the channel round runs next; KD versions keep
    their teacher's sample count, a data round's version its own."""
    from edge_emulator.adapter.core import AdapterCore, RoundPreempted
    from edge_emulator.cache import FeatureSet
    from edge_emulator.emulator.common import FrameClock

    system = make_system()
    src = FeatureSet(torch.randn(20, K, A_IN), torch.arange(20) % C, "src", system.cfg.classes)
    clock = FrameClock(fps=10.0, t0=time.time() - 100.0)
    drift = DriftConfig(snr_hold_s=0.0, snr_calib=3, snr_settle=2, refresh_growth=4.0, keep_samples=100)
    core = AdapterCore(system, src, tmp_path / "state", key=KEY, rejects=RejectCounter(), adapt_after=10, clock=clock,
                       drift=drift, adapt_kw={"epochs": 2, "finetune_epochs": 1, "batch_size": 4})
    rng = np.random.default_rng(0)
    start = clock.frame_at(time.time()) - 200
    try:
        _collect(core, range(start, start + 10), rng)
        core.start_training()
        v1, _ = _train_and_finish(core)
        assert core.live_learned() == 10 and not core.refresh_due()
        _collect(core, range(start + 10, start + 39), rng)
        assert not core.refresh_due()  # 39 < 4 x 10
        _collect(core, range(start + 39, start + 40), rng)
        for _ in range(3):
            _snr(core, [5, 5, 5, 5])
        r = core.poll_rounds()
        assert r["trigger"] == "data" and r["inputs"]["step"] == "dasein" and r["inputs"]["n_target"] == 40
        assert core.state == "training"
        for _ in range(2):  # link 2 fades while the data round trains
            _snr(core, [5, -15, 5, 5])
        assert core.poll_rounds() is None and core.sched.pending["trigger"] == "channel"
        with pytest.raises(RoundPreempted):
            core.train()
        core.preempt_training()
        assert core.st["rounds"][-1]["outcome"] == "preempted" and core.st["version"] == v1
        assert core.state == "committed" and core.sched.pending["trigger"] == "channel"
        r = core.poll_rounds()
        assert r["trigger"] == "channel" and r["inputs"]["step"] == "kd"
        v2, _ = _train_and_finish(core)
        assert core.live_learned() == 10  # a KD version: its teacher's samples
        r = core.poll_rounds()  # the data round again, at the links' level now
        assert r["trigger"] == "data" and r["inputs"]["snr_db"] == [5.0, -15.0, 5.0, 5.0]
        v3, _ = _train_and_finish(core)
        assert core.live_learned() == 40 and not core.refresh_due()
        assert [x["trigger"] for x in core.st["rounds"]] == ["initial", "data", "channel", "data"]
    finally:
        core.close()


def test_a_failed_drift_round_is_tried_again_a_bounded_number_of_times(tmp_path):
    from edge_emulator.adapter.core import ROUND_ATTEMPTS, AdapterCore
    from edge_emulator.cache import FeatureSet

    system = make_system()
    src = FeatureSet(torch.randn(8, K, A_IN), torch.arange(8) % C, "src", system.cfg.classes)
    core = AdapterCore(system, src, tmp_path / "state", key=KEY, rejects=RejectCounter(), adapt_after=3,
                       drift=DriftConfig())
    try:
        core.st["version"] = 1  # a version is live (how it got there: the test above)
        core.set_state("committed")
        assert core.sched.request(Trigger.CHANNEL, 1.0, "link 2", [5, -15, 5, 5]) == "ready"
        attempts = []
        while (r := core.poll_rounds()) is not None:
            attempts.append(r["attempt"])
            assert core.state == "training" and r["inputs"]["snr_db"] == [5.0, -15.0, 5.0, 5.0]
            core.fail_training("boom")
            assert core.state == "failed" and core.st["rounds"][-1]["outcome"] == "failed"
        assert attempts == list(range(1, ROUND_ATTEMPTS + 1)) and core.sched.pending is None
    finally:
        core.close()


def test_a_ramped_fade_through_the_servers_estimator_drifts_once_at_the_settled_snr():
    """The server's estimator (its default window) and the channel detector on a seeded stream of
    views: link 1 ramps 5 -> -15 dB over 10 s at 4 fps; the detector fires once, after the ramp,
    at the new level (what the channel round then trains at)."""
    from edge_emulator.server.core import SnrEstimator
    from edge_emulator.server.main import ServerOptions

    rng = np.random.default_rng(0)
    a_out, fps = 205, 4.0
    est = SnrEstimator(1, ServerOptions(checkpoint=None, connect=[]).snr_window)
    det = ChannelDetector(1, DriftConfig())
    fired = []
    for n in range(int(100 * fps)):
        t = n / fps
        snr = 5.0 if t < 40 else max(-15.0, 5.0 - 2.0 * (t - 40))
        z = rng.normal(size=a_out)
        z /= np.sqrt((z * z).mean())  # unit power, as the compressor sends
        y = z + rng.normal(size=a_out) * np.sqrt(10 ** (-snr / 10))
        est.add(0, float((y * y).mean()))
        if n % int(fps) == 0 and t >= 2:  # one report a second
            if det.update([est.estimate(0)], t) is DriftState.DRIFTED:
                fired.append((t, det.current()[0]))
                det.reset()
    assert len(fired) == 1, fired
    t, snr = fired[0]
    assert 50.0 <= t <= 60.0 and abs(snr + 15.0) < 0.5, fired


@pytest.mark.parametrize("args, message", [
    (["adapter", "--checkpoint", "/nonexistent", "--drift-z", "0"], "must be > 0"),
    (["adapter", "--checkpoint", "/nonexistent", "--drift-hold", "-1"], "hold times"),
    (["adapter", "--checkpoint", "/nonexistent", "--cr-boost", "1.5"], "--cr-boost must be in (0, 1]"),
    (["adapter", "--checkpoint", "/nonexistent", "--cr-boost-below", "-5"], "hysteresis"),
    (["server", "--checkpoint", "/nonexistent", "--snr-window", "2"], "--snr-window must be >= 4"),
])
def test_the_drift_options_are_checked_before_any_work(args, message):
    from typer.testing import CliRunner

    from edge_emulator.cli import app

    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], r.output

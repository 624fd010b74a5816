"""Transport layer tests: real Zenoh sessions on loopback (router session + clients), no mocks.

Multicast scouting is off and everything listens on 127.0.0.1 with a fresh port per network.
"""

from __future__ import annotations

import hashlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
import zenoh

from edge_emulator.transport import (
    ENVELOPE_VERSION,
    SCHEMAS,
    Array,
    BundleRejected,
    KeySpace,
    ListOf,
    Opt,
    RejectCounter,
    TransportError,
    WireError,
    ZenohConfig,
    build_config,
    decode,
    decode_array,
    device_index,
    encode,
    encode_array,
    free_port,
    is_finite,
    load_key,
    open_session,
    pack_bundle,
    parse_endpoint,
    parse_key,
    publish_bundle,
    register_schema,
    role_id,
    run_router,
    safe_callback,
    unpack_bundle,
)
from edge_emulator.transport import weights as wmod
from _wait import wait_for

KEY = bytes(range(32))
KS = KeySpace("test")


def features_msg(frame: int = 7, device: int = 1, a_out: int = 16) -> bytes:
    return encode("features", frame=frame, device=device, version=0, t_capture=time.time(),
                  t_send=time.time(), z=np.arange(a_out, dtype=np.float32), label=3)


# --------------------------------------------------------------------------- live network
@pytest.fixture(scope="module")
def net():
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohConfig(mode="router", listen=[ep])) as router, \
            open_session(ZenohConfig(connect=[ep])) as a, \
            open_session(ZenohConfig(connect=[ep])) as b:
        yield ep, router, a, b


def test_envelope_put_arrives_and_decodes(net):
    _, _, a, b = net
    got, rejects = [], RejectCounter()

    def on_features(sample):
        msg = decode(sample.payload, "features")
        got.append((device_index(sample.key_expr), msg))

    sub = b.declare_subscriber(KS.features_all(), safe_callback(on_features, rejects))
    try:
        time.sleep(0.2)  # subscription reaches the router
        a.put(KS.features(1), features_msg(frame=7, device=1))
        a.put(KS.features(2), b"\x00garbage")  # refused and counted, not raised into zenoh
        assert wait_for(lambda: got and rejects.total == 1, 5)
    finally:
        sub.undeclare()
    k, msg = got[0]
    assert k == 1 and msg["frame"] == 7 and msg["label"] == 3
    np.testing.assert_array_equal(msg["z"], np.arange(16, dtype=np.float32))
    assert rejects.snapshot() == {"not_msgpack": 1}


def test_weights_bundle_50mb_block_arrives_and_verifies(net):
    _, _, a, b = net
    gen = torch.Generator().manual_seed(0)
    state = {"compressor.weight": torch.randn(50 * 2**20 // 4 // 512, 512, generator=gen),
             "compressor.bias": torch.zeros(512)}
    payload = pack_bundle(state, version=4, party="device/0", key=KEY, meta={"method": "dasein"})
    assert len(payload) > 50 * 2**20
    box, done = {}, threading.Event()

    def on_bundle(sample):
        box["key"], box["payload"] = str(sample.key_expr), sample.payload.to_bytes()
        done.set()

    sub = b.declare_subscriber(KS.rollout_device_all(0), on_bundle)
    try:
        time.sleep(0.2)
        publish_bundle(a, KS.rollout_device(4, 0), payload)
        assert done.wait(30), "50 MB bundle never arrived"
    finally:
        sub.undeclare()
    assert parse_key(box["key"]).version == 4
    assert hashlib.sha256(box["payload"]).digest() == hashlib.sha256(payload).digest()
    version, got, meta = unpack_bundle(box["payload"], key=KEY, party="device/0",
                                       expected_shapes={k: tuple(v.shape) for k, v in state.items()})
    assert version == 4 and meta == {"method": "dasein"}
    assert all(torch.equal(got[k], state[k]) for k in state)


def test_liveliness_token_seen_and_its_end_seen(net):
    ep, _, _, b = net
    events = []
    sub = b.liveliness().declare_subscriber(
        KS.alive_all(), lambda s: events.append((str(s.key_expr), s.kind)), history=True)
    try:
        c = open_session(ZenohConfig(connect=[ep]))
        try:
            token = c.liveliness().declare_token(KS.alive("device", 5))
            assert wait_for(lambda: (KS.alive("device", 5), zenoh.SampleKind.PUT) in events, 5)
            assert role_id(events[0][0]) == ("device", "5")
        finally:
            c.close()  # closing the session ends the token
        assert wait_for(lambda: (KS.alive("device", 5), zenoh.SampleKind.DELETE) in events, 5)
        del token
    finally:
        sub.undeclare()


def test_clients_reconnect_after_router_restart():
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(ZenohConfig(mode="router", listen=[ep]))
    got, alive = [], []
    with open_session(ZenohConfig(connect=[ep])) as a, open_session(ZenohConfig(connect=[ep])) as b:
        b.declare_subscriber(KS.predictions(), lambda s: got.append(s.payload.to_bytes()))
        b.liveliness().declare_subscriber(KS.alive_all(), lambda s: alive.append(s.kind), history=True)
        token = a.liveliness().declare_token(KS.alive("server", "s0"))  # keep it: dropped = undeclared
        time.sleep(0.2)
        a.put(KS.predictions(), b"before")
        assert wait_for(lambda: b"before" in got, 5)
        assert wait_for(lambda: zenoh.SampleKind.PUT in alive, 5)

        router.close()
        time.sleep(0.5)
        router = open_session(ZenohConfig(mode="router", listen=[ep]))  # same port
        t0 = time.monotonic()
        try:
            # bounded wait: keep putting until one gets through the new router
            def delivered() -> bool:
                a.put(KS.predictions(), b"after")
                return b"after" in got
            assert wait_for(delivered, 15, step=0.1), "clients did not reconnect within 15 s"
            # declarations are replayed too: the liveliness token comes back
            assert wait_for(lambda: alive.count(zenoh.SampleKind.PUT) >= 2, 5)
            assert zenoh.SampleKind.DELETE in alive  # ...after the outage was seen
        finally:
            token.undeclare()
            router.close()
        assert time.monotonic() - t0 < 15


def _router_process(ep: str) -> subprocess.Popen:
    code = "import sys; from edge_emulator.transport import run_router; run_router(sys.argv[1])"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.Popen([sys.executable, "-c", code, ep], env=env)
    port = parse_endpoint(ep).port

    def listening() -> bool:
        with socket.socket() as so:
            return so.connect_ex(("127.0.0.1", port)) == 0

    assert wait_for(listening, 20, step=0.05), "router process did not come up"
    return proc


def test_clients_reconnect_after_router_process_sigkill():
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = _router_process(ep)
    got = []
    try:
        with open_session(ZenohConfig(connect=[ep])) as a, open_session(ZenohConfig(connect=[ep])) as b:
            b.declare_subscriber(KS.features(0), lambda s: got.append(decode(s.payload, "features")["frame"]))
            time.sleep(0.2)
            a.put(KS.features(0), features_msg(frame=1, device=0))
            assert wait_for(lambda: 1 in got, 5)
            proc.send_signal(signal.SIGKILL)  # no goodbye: the clients see the TCP links drop
            proc.wait(10)
            proc = _router_process(ep)

            def delivered() -> bool:
                a.put(KS.features(0), features_msg(frame=2, device=0))
                return 2 in got
            assert wait_for(delivered, 15, step=0.1), "clients did not reconnect within 15 s"
    finally:
        proc.kill()
        proc.wait(10)


def test_client_open_waits_for_router_or_fails_fast():
    ep = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(TransportError, match="cannot open zenoh client session"):
        open_session(ZenohConfig(connect=[ep], connect_timeout_ms=0))
    box = {}
    t = threading.Thread(target=lambda: box.setdefault("s", open_session(ZenohConfig(connect=[ep], connect_timeout_ms=-1))))
    t.start()
    time.sleep(0.4)
    assert "s" not in box  # still waiting
    with open_session(ZenohConfig(mode="router", listen=[ep])):
        t.join(10)
        assert "s" in box
        box["s"].close()


def test_run_router_until_stop_event():
    ep = f"tcp/127.0.0.1:{free_port()}"
    stop, ready = threading.Event(), threading.Event()
    th = threading.Thread(target=run_router, args=(ep, stop), kwargs={"on_ready": lambda s: ready.set(), "poll_s": 0.05})
    th.start()
    try:
        assert ready.wait(10)
        got = []
        with open_session(ZenohConfig(connect=[ep])) as a, open_session(ZenohConfig(connect=[ep])) as b:
            b.declare_subscriber(KS.snr(), lambda s: got.append(decode(s.payload, "snr")))
            time.sleep(0.2)
            a.put(KS.snr(), encode("snr", t=time.time(), snr_db=[10.0, 3]))
            assert wait_for(lambda: got, 5)
        assert got[0]["snr_db"] == [10.0, 3.0]
    finally:
        stop.set()
        th.join(10)
    assert not th.is_alive()


# --------------------------------------------------------------------------- session config
def test_parse_endpoint():
    assert parse_endpoint("tcp/127.0.0.1:7447") == ("tcp", "127.0.0.1", 7447, "")
    assert str(parse_endpoint("tcp/[::1]:0")) == "tcp/[::1]:0"
    for bad, msg in [("127.0.0.1:7447", "did you mean 'tcp/127.0.0.1:7447'"), ("tcp/host", "PROTO/HOST:PORT"),
                     ("tcp/h:70000", "out of range"), ("http/h:80", "protocol 'http'"), ("", "PROTO/HOST:PORT")]:
        with pytest.raises(ValueError, match=msg) as ei:
            parse_endpoint(bad)
        assert "\n" not in str(ei.value)


def test_zenoh_config_build():
    with pytest.raises(ValueError, match="mode"):
        ZenohConfig(mode="server")
    with pytest.raises(ValueError, match="bad endpoint"):
        ZenohConfig(connect=["localhost"])
    r = build_config(ZenohConfig(mode="router"))
    assert r.get_json("listen/endpoints") == '["tcp/127.0.0.1:7447"]'
    assert r.get_json("scouting/multicast/enabled") == "false"
    c = build_config(ZenohConfig(extra_json5="{transport: {link: {tx: {lease: 3000}}}, connect: {timeout_ms: 500}}"))
    assert c.get_json("transport/link/tx/lease") == "3000"
    assert c.get_json("connect/timeout_ms") == "500"  # extra wins
    assert c.get_json("connect/exit_on_failure") == "false"
    assert c.get_json("scouting/multicast/enabled") == "false"
    with pytest.raises(ValueError, match="extra_json5"):
        build_config(ZenohConfig(extra_json5="{not json"))


# --------------------------------------------------------------------------- keys
def test_key_space_round_trip():
    cases = {
        KS.features(3): ("features", "device", "3", None),
        KS.offer(0): ("offer", "device", "0", None),
        KS.predictions(): ("predictions", "server", None, None),
        KS.snr(): ("snr", "server", None, None),
        KS.rollout_device(2, 1): ("rollout", "device", "1", 2),
        KS.rollout_server(5): ("rollout", "server", None, 5),
        KS.rollout_commit(): ("commit", "adapter", None, None),
        KS.alive("adapter", "a-1"): ("alive", "adapter", "a-1", None),
        KS.adapter_status(): ("adapter_status", "adapter", None, None),
    }
    for key, (topic, role, pid, version) in cases.items():
        assert key.startswith("edge/test/")
        p = parse_key(zenoh.KeyExpr(key))
        assert (p.system, p.topic, p.role, p.id, p.version) == ("test", topic, role, pid, version)
    assert device_index(KS.rollout_device(9, 4)) == 4
    assert zenoh.KeyExpr(KS.features_all()).intersects(zenoh.KeyExpr(KS.features(11)))
    assert not zenoh.KeyExpr(KS.rollout_server_all()).intersects(zenoh.KeyExpr(KS.rollout_commit()))
    assert KeySpace().features(0) == "edge/default/device/0/features"
    for bad in ["other/test/server/snr", "edge/test/device/x/features", "edge/test/alive/boss/1", "edge/test"]:
        with pytest.raises(ValueError, match="not an edge-emulator key"):
            parse_key(bad)
    with pytest.raises(ValueError):
        KeySpace("a/b")
    with pytest.raises(ValueError):
        KS.alive("device", "*")
    with pytest.raises(ValueError):
        KS.features(-1)


# --------------------------------------------------------------------------- envelope
def test_array_round_trip_all_dtypes():
    for dt in ["float16", "float32", "float64", "int8", "uint8", "int32", "int64", "bool"]:
        a = (np.arange(24).reshape(2, 3, 4) % 2).astype(dt)
        d = encode_array(a)
        assert d["dtype"] == dt and d["shape"] == [2, 3, 4] and len(d["data"]) == a.nbytes
        b = decode_array(d)
        assert b.dtype == a.dtype and b.flags.writeable
        np.testing.assert_array_equal(a, b)
    big_endian = np.arange(3, dtype=">f4")
    assert encode_array(big_endian)["data"] == np.arange(3, dtype="<f4").tobytes()
    np.testing.assert_array_equal(decode_array(encode_array(np.zeros((0, 5), np.float32))), np.zeros((0, 5)))
    with pytest.raises(TypeError, match="not sendable"):
        encode_array(np.zeros(2, np.complex64))


def test_envelope_round_trip_with_torch_and_nested():
    payload = encode("prediction", frame=1, version=2, pred=4, probs=torch.softmax(torch.randn(7), 0),
                     complete=False, missing=[2], latency_ms=12, extra={"per_device": [np.ones(2, np.int8)]})
    raw = msgpack.unpackb(payload)
    assert raw["v"] == ENVELOPE_VERSION and raw["kind"] == "prediction"
    assert isinstance(raw["probs"]["data"], bytes)  # raw bytes, not a msgpack list
    msg = decode(payload, "prediction")
    assert msg["probs"].dtype == np.float32 and msg["probs"].shape == (7,)
    assert msg["latency_ms"] == 12.0 and isinstance(msg["latency_ms"], float)
    assert msg["missing"] == [2] and msg["t_decision"] is None
    assert msg["extra"]["per_device"][0]["dtype"] == "int8"  # unknown fields pass through
    commit = decode(encode("commit", version=3, switch_frame=100, sha256={"server": "ab", "device/0": "cd"}))
    assert commit["sha256"]["device/0"] == "cd"
    with pytest.raises(ValueError, match="reserved"):
        encode("x", v=2)
    p = decode(encode("x", w=torch.nn.Parameter(torch.ones(2, 3))), schema={"w": Array(dtypes=("float32",), shape=(2, 3))})
    np.testing.assert_array_equal(p["w"], np.ones((2, 3), np.float32))
    with pytest.raises(TypeError, match="bfloat16 not sendable"):
        encode("x", w=torch.ones(2, dtype=torch.bfloat16))


@pytest.mark.parametrize("payload, expect, reason", [
    (b"\xc1\xc1\xc1", None, "not_msgpack"),
    (features_msg()[:-5], None, "not_msgpack"),  # truncated
    (features_msg() + b"\x00", None, "not_msgpack"),  # trailing bytes
    (msgpack.packb([1, 2, 3]), None, "not_a_map"),
    (msgpack.packb({"kind": "features"}), None, "wrong_version"),
    (msgpack.packb({"v": 99, "kind": "features"}), None, "wrong_version"),
    (features_msg(), "offer", "wrong_kind"),
    (msgpack.packb({"v": 1}), None, "wrong_kind"),
    (encode("features", frame=1, device=0, version=0, t_capture=0.0, z=np.zeros(4, np.float32)), None, "missing_field"),
    (encode("features", frame="1", device=0, version=0, t_capture=0.0, t_send=0.0, z=np.zeros(4, np.float32)), None, "wrong_type"),
    (encode("features", frame=True, device=0, version=0, t_capture=0.0, t_send=0.0, z=np.zeros(4, np.float32)), None, "wrong_type"),
    (encode("features", frame=1, device=0, version=0, t_capture=0.0, t_send=0.0, z=np.zeros(4, np.float64)), None, "bad_array"),
    (encode("features", frame=1, device=0, version=0, t_capture=0.0, t_send=0.0, z=np.zeros((2, 2), np.float32)), None, "bad_array"),
    (encode("features", frame=1, device=0, version=0, t_capture=0.0, t_send=0.0,
            z={"dtype": "float32", "shape": [4], "data": b"\x00" * 15}), None, "bad_array"),  # wrong byte length
    (encode("features", frame=1, device=0, version=0, t_capture=0.0, t_send=0.0, z=[0.0, 1.0]), None, "bad_array"),
])
def test_decode_error_paths(payload, expect, reason):
    with pytest.raises(WireError) as ei:
        decode(payload, expect)
    assert ei.value.reason == reason
    assert isinstance(ei.value, ValueError) and "\n" not in str(ei.value) and str(ei.value)


@pytest.mark.parametrize("d, msg", [
    ({"dtype": "object", "shape": [1], "data": b"x"}, "not allowed"),
    ({"dtype": "float32", "shape": [-1], "data": b""}, "non-negative"),
    ({"dtype": "float32", "shape": [1.5], "data": b""}, "non-negative"),
    ({"dtype": "float32", "shape": [3], "data": b"\x00" * 11}, "need 12"),
    ({"dtype": "float32", "shape": [2**40], "data": b""}, "exceeds the cap"),
    ({"dtype": "bool", "shape": [2], "data": b"\x00\x07"}, "0/1"),
    ({"dtype": "uint8", "shape": [1]}, "missing data"),
    ({"dtype": "uint8", "shape": [1], "data": "x"}, "must be bytes"),
    ([1, 2], "expected a map"),
])
def test_decode_array_validation(d, msg):
    with pytest.raises(WireError, match=msg):
        decode_array(d)


def test_schema_is_data_driven_and_nan_is_callers_business():
    register_schema("features", {"snr_hint": Opt(float, default=-1.0)})
    try:
        msg = decode(features_msg())
        assert msg["snr_hint"] == -1.0
        z = np.array([1.0, np.nan], np.float32)
        out = decode(encode("features", frame=1, device=0, version=0, t_capture=0.0, t_send=0.0, z=z))
        assert not is_finite(out["z"])  # decoded: NaN handling is up to the caller
    finally:
        SCHEMAS["features"].pop("snr_hint")
    assert is_finite(np.ones(3)) and is_finite(np.arange(3)) and not is_finite(torch.tensor([float("inf")]))
    custom = {"xs": ListOf(int), "m": Array(dtypes=("uint8",), shape=(None, 2))}
    assert decode(encode("custom", xs=[1], m=np.zeros((3, 2), np.uint8)), schema=custom)["m"].shape == (3, 2)
    with pytest.raises(WireError, match=r"xs\[1\]"):
        decode(encode("custom", xs=[1, "a"], m=np.zeros((3, 2), np.uint8)), schema=custom)
    assert decode(encode("custom", xs="anything"), schema=None)["xs"] == "anything"


def test_reject_counter_threads_and_safe_callback():
    c = RejectCounter()

    def work():
        for _ in range(1000):
            c.inc("x")

    ts = [threading.Thread(target=work) for _ in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert c["x"] == 4000 and c.total == 4000

    def cb(x):
        if x == 1:
            raise KeyError("boom")
        decode(b"\xc1", "features")  # 0xc1: the one byte msgpack never uses

    wrapped = safe_callback(cb, c, name="test")
    wrapped(1)
    wrapped(2)
    assert c.reset() == {"x": 4000, "callback_error:KeyError": 1, "not_msgpack": 1}
    assert c.total == 0


# --------------------------------------------------------------------------- weight bundles
def small_state():
    gen = torch.Generator().manual_seed(1)
    return {"dec.0.weight": torch.randn(8, 4, generator=gen), "dec.0.bias": torch.randn(8, generator=gen),
            "steps": torch.tensor([3], dtype=torch.int64)}


def shapes(state):
    return {k: tuple(v.shape) for k, v in state.items()}


def repack(payload: bytes, **changes) -> bytes:
    raw = msgpack.unpackb(payload)
    raw.update(changes)
    return msgpack.packb(raw, use_bin_type=True)


def test_bundle_valid_accepted():
    st = small_state()
    v, got, meta = unpack_bundle(pack_bundle(st, version=2, party="server", key=KEY, meta={"k": [1, 2]}),
                                 key=KEY, expected_shapes=shapes(st), party="server", min_version=2)
    assert v == 2 and meta == {"k": [1, 2]} and set(got) == set(st)
    assert all(torch.equal(got[k], st[k]) for k in st)
    tied = torch.randn(4, 4)
    v, got, _ = unpack_bundle(pack_bundle({"a": tied, "b": tied}, version=0, party="device/0", key=KEY), key=KEY)
    assert torch.equal(got["a"], got["b"])


def test_bundle_tampering_rejected():
    st = small_state()
    payload = pack_bundle(st, version=2, party="device/1", key=KEY, meta={})
    raw = msgpack.unpackb(payload)
    blob = bytearray(raw["tensors"])
    blob[-3] ^= 0x01  # a flipped byte in the tensor data

    def reason(p, **kw):
        kw.setdefault("key", KEY)
        with pytest.raises(BundleRejected) as ei:
            unpack_bundle(p, **kw)
        assert isinstance(ei.value, WireError) and "\n" not in str(ei.value)
        return ei.value.reason

    assert reason(repack(payload, tensors=bytes(blob))) == "sha256_mismatch"
    # attacker also fixes the digest in the header: HMAC still catches it
    header = raw["header"].replace(hashlib.sha256(raw["tensors"]).hexdigest(), hashlib.sha256(blob).hexdigest())
    assert reason(repack(payload, tensors=bytes(blob), header=header)) == "bad_signature"
    assert reason(payload, key=b"another key of 32 bytes........") == "bad_signature"
    assert reason(repack(payload, header=raw["header"].replace('"version":2', '"version":9'))) == "bad_signature"
    assert reason(repack(payload, version=9)) == "bad_header"  # unsigned hint disagrees
    assert reason(repack(payload, sig=None)) == "no_signature"
    stripped = msgpack.unpackb(payload)
    del stripped["sig"], stripped["header"], stripped["alg"]
    assert reason(msgpack.packb(stripped)) == "no_signature"
    assert reason(repack(payload, alg="md5")) == "unknown_signature"
    assert reason(payload, party="device/0") == "wrong_party"
    assert reason(payload, min_version=3) == "stale_version"
    assert reason(b"not a bundle") == "envelope"
    assert reason(features_msg()) == "envelope"

    assert reason(payload, expected_shapes={**shapes(st), "dec.0.bias": (9,)}) == "wrong_shape"
    assert reason(payload, expected_shapes={**shapes(st), "dec.1.weight": (2, 8)}) == "missing_tensors"
    assert reason(payload, expected_shapes={k: s for k, s in shapes(st).items() if k != "steps"}) == "extra_tensors"

    bad = dict(st, **{"dec.0.bias": torch.tensor([0.0, float("nan"), 1, 2, 3, 4, 5, 6])})
    assert reason(pack_bundle(bad, version=2, party="device/1", key=KEY)) == "non_finite"
    inf = dict(st, **{"dec.0.weight": torch.full((8, 4), float("inf"), dtype=torch.float16)})
    assert reason(pack_bundle(inf, version=2, party="device/1", key=KEY)) == "non_finite"

    # correctly signed, but not a safetensors file
    junk = b"\xff" * 64
    hdr = wmod._canonical_header(version=2, party="device/1", sha256=hashlib.sha256(junk).hexdigest(), n_bytes=64, meta={})
    forged = repack(payload, header=hdr, tensors=junk, sig=wmod._mac(KEY, hdr, junk))
    assert reason(forged) == "unparseable"


def test_pack_bundle_argument_errors():
    with pytest.raises(ValueError, match="signing key"):
        pack_bundle(small_state(), version=1, party="server", key=b"short")
    with pytest.raises(ValueError, match="JSON"):
        pack_bundle(small_state(), version=1, party="server", key=KEY, meta={"x": float("nan")})
    with pytest.raises(ValueError, match="party"):
        pack_bundle(small_state(), version=1, party="a b", key=KEY)
    with pytest.raises(TypeError):
        pack_bundle({"w": np.zeros(2)}, version=1, party="server", key=KEY)


def test_load_key(monkeypatch):
    monkeypatch.delenv("EDGE_EMU_KEY", raising=False)
    with pytest.raises(ValueError, match=r"set \$EDGE_EMU_KEY"):
        load_key(None)
    with pytest.warns(UserWarning, match="INSECURE"):
        assert load_key(None, allow_insecure_default=True) == wmod.INSECURE_DEV_KEY
    assert load_key("00" * 16) == bytes(16)
    assert load_key("hex:" + "ab" * 20) == b"\xab" * 20
    assert load_key("correct horse battery staple") == b"correct horse battery staple"
    assert load_key("text:" + "00" * 16) == b"00" * 16
    monkeypatch.setenv("EDGE_EMU_KEY", "from the environment!")
    assert load_key(None) == b"from the environment!"
    assert load_key("config value wins here") == b"config value wins here"
    with pytest.raises(ValueError, match="need >= 16"):
        load_key("short")
    with pytest.raises(ValueError, match="not valid hex"):
        load_key("hex:zz")


def test_fast_features_decoder_matches_the_generic_one():
    """The server's typed fast path accepts exactly what decode() accepts, with its reasons."""
    from edge_emulator.transport.fastwire import FeaturesDecoder, PredictionEncoder

    z = np.arange(4, dtype=np.float32)
    good = encode("features", frame=7, device=2, version=1, t_capture=1.5, t_send=2, z=z, label=3, extra="ignored")
    fast = FeaturesDecoder(4)
    m, ref = fast.decode(good), decode(good, "features")
    assert (m.frame, m.device, m.version, m.t_capture, m.t_send, m.label) == (7, 2, 1, 1.5, 2.0, 3)
    np.testing.assert_array_equal(m.z, ref["z"])
    assert not m.z.flags.writeable  # a view on the payload, copied only into the server's slot
    bad = [
        b"\xc1\xc1\xc1", good[:-5], good + b"\x00", msgpack.packb([1, 2, 3]), msgpack.packb({"kind": "features"}),
        msgpack.packb({"v": 99, "kind": "features"}), msgpack.packb({"v": 1}), encode("offer", frame=1),
        encode("features", frame=1, device=0, version=0, t_capture=0.0, z=z),
        encode("features", frame="1", device=0, version=0, t_capture=0.0, t_send=0.0, z=z),
        encode("features", frame=True, device=0, version=0, t_capture=0.0, t_send=0.0, z=z),
        encode("features", frame=1, device=0, version=0, t_capture="0", t_send=0.0, z=z),
        encode("features", frame=1, device=0, version=0, t_capture=0.0, t_send=0.0, z=z, label="cat"),
        encode("features", frame=1, device=0, version=0, t_capture=0.0, t_send=0.0, z=z.astype(np.float64)),
        encode("features", frame=1, device=0, version=0, t_capture=0.0, t_send=0.0, z=np.zeros((2, 2), np.float32)),
        encode("features", frame=1, device=0, version=0, t_capture=0.0, t_send=0.0,
               z={"dtype": "float32", "shape": [4], "data": b"\x00" * 15}),
        encode("features", frame=1, device=0, version=0, t_capture=0.0, t_send=0.0, z=[0.0, 1.0]),
        msgpack.packb({"v": True, "kind": "features", "frame": 1, "device": 0, "version": 0, "t_capture": 0.0,
                       "t_send": 0.0, "z": {"dtype": "float32", "shape": [4], "data": bytes(16)}}),
    ]
    for payload in bad:
        with pytest.raises(WireError) as generic:
            decode(payload, "features")
        with pytest.raises(WireError) as e:
            fast.decode(payload)
        assert e.value.reason == generic.value.reason, (payload[:40], e.value, generic.value)
    with pytest.raises(WireError) as e:  # well-formed, but not this receiver's a_out
        fast.decode(encode("features", frame=1, device=0, version=0, t_capture=0.0, t_send=0.0, z=np.zeros(5, np.float32)))
    assert e.value.reason == "wrong_shape"
    with pytest.raises(WireError) as e:
        FeaturesDecoder(4, max_bytes=64).decode(good)
    assert e.value.reason == "too_large"
    pred = {"frame": 3, "version": 1, "pred": 2, "probs": np.array([0.1, 0.2, 0.7], np.float32), "complete": False,
            "missing": [1], "latency_ms": 4.5, "t_decision": 9.0, "label": None, "transport_ms": 0.5, "mismatched": False}
    out = decode(PredictionEncoder().encode(pred), "prediction")
    np.testing.assert_array_equal(out["probs"], pred["probs"])
    assert {k: out[k] for k in pred if k != "probs"} == {k: v for k, v in pred.items() if k != "probs"}

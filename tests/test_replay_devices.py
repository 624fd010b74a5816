"""Replayed devices (``edge-emu device --replay --ids``): many emulated cameras in one process,
indistinguishable from real devices on the wire.

* unit: a replayed device's envelopes equal a camera device's for the same frame (same
  compressor, same link, same noise draws), only without the backbone at run time;
* end to end (real router, real server, real Zenoh on 127.0.0.1): two replay processes hosting
  devices 0-1 and 2-3 feed one server, which decodes complete frames with every view, counts
  nothing as refused, and sees four devices' status and liveliness on their own keys.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from edge_emulator.config import ConfigError
from edge_emulator.device.main import parse_ids, per_id_path
from edge_emulator.emulator.procs import Child, child_env, wait_port
from edge_emulator.transport import KeySpace, RejectCounter, ZenohConfig, decode, free_port, open_session

KEY = b"k" * 32


@pytest.fixture(scope="module")
def replay_ckpt(builtin_small, tmp_path_factory) -> Path:
    """A K = 4 checkpoint on the built-in classes (untrained heads: the wire does not care)."""
    from edge_emulator.checkpoint import save_checkpoint
    from edge_emulator.config import SystemConfig
    from edge_emulator.data import MultiDomainImageFolder
    from edge_emulator.models import EdgeInferenceSystem
    from edge_emulator.models.extractor import build_extractor

    torch.manual_seed(0)
    classes = list(MultiDomainImageFolder(builtin_small).classes)
    cfg = SystemConfig(num_classes=len(classes), classes=classes, num_devices=4, backbone="resnet18",
                       weights="none", snr_db=[10.0] * 4)
    ex, resolved = build_extractor("resnet18", "none", seed=0)
    out = tmp_path_factory.mktemp("replay") / "ckpt"
    return save_checkpoint(out, EdgeInferenceSystem(cfg, ex), extra={"source": "render", "data": str(builtin_small)},
                           weights_identity=resolved.identity, seed=0)


def test_parse_ids():
    assert parse_ids(None, 3, False) == [3]
    assert parse_ids("0-3,7,2", None, True) == [0, 1, 2, 3, 7]
    for bad in [("0-3", None, False), (None, None, True), ("x", None, True), ("5-2", None, True), ("0-1", 1, True)]:
        with pytest.raises(ConfigError):
            parse_ids(*bad)
    assert per_id_path(Path("s/dev.json"), 5, False) == Path("s/dev.json")
    assert per_id_path(Path("s/dev-{k}.json"), 5, False) == Path("s/dev-5.json")
    assert per_id_path(Path("s/dev.json"), 5, True) == Path("s/dev-5.json")
    assert per_id_path(Path("s/dev-{k}.json"), 5, True) == Path("s/dev-5.json")


def test_replayed_device_sends_what_the_camera_sends(replay_ckpt, builtin_small):
    from edge_emulator.checkpoint import load_checkpoint
    from edge_emulator.device.core import DeviceCore
    from edge_emulator.device.main import DeviceOptions, ViewSource, feature_source
    from edge_emulator.emulator.stream import TargetStream
    from edge_emulator.pipeline import open_dataset

    system, meta = load_checkpoint(replay_ckpt)
    folder = open_dataset(str(builtin_small))
    o = DeviceOptions(checkpoint=replay_ckpt, index=0, connect=[], max_per_class=3, seed=1)
    replay = feature_source(system, meta, folder, "clutter", o)
    camera = ViewSource(TargetStream(folder, "clutter", max_per_class=3, seed=1, num_views=4))
    for k in (0, 3):
        a = DeviceCore(system, k, key=KEY, rejects=RejectCounter(), seed=1, offer_every=2)
        b = DeviceCore(system, k, key=KEY, rejects=RejectCounter(), seed=1, offer_every=2, backbone=False)
        assert b.extractor is None
        for frame in range(5):
            fa, oa = camera.envelopes(a, frame, 1.0)
            fb, ob = replay.envelopes(b, frame, 1.0)
            ma, mb = decode(fa, "features"), decode(fb, "features")
            assert (ma["frame"], ma["device"], ma["label"]) == (mb["frame"], mb["device"], mb["label"]) == (frame, k, ma["label"])
            np.testing.assert_allclose(ma["z"], mb["z"], atol=2e-3)  # same noise draws; batched vs single backbone pass
            assert (oa is None) == (ob is None) == (frame % 2 != 0)


@pytest.mark.slow
def test_two_replay_processes_feed_one_server(replay_ckpt, builtin_small, tmp_path):
    from edge_emulator.emulator.monitor import Monitor

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    ks = KeySpace("replay")
    env = child_env(os.urandom(32).hex())
    common = ["--connect", ep, "--system", ks.system]
    t0 = str(float(int(time.time())))
    procs: list[Child] = []

    def start(name: str, *args: str) -> Child:
        c = Child(name, list(args), tmp_path / f"{name}.log", env).start()
        procs.append(c)
        return c

    try:
        router = start("router", "router", "--listen", ep, "--system", ks.system)
        assert wait_port("127.0.0.1", port, 30, router.alive), router.tail()
        with open_session(ZenohConfig(connect=[ep])) as session:
            mon = Monitor(session, ks, 4)
            try:
                start("server", "server", "--checkpoint", str(replay_ckpt), "--deadline-ms", "3000", *common)
                for ids in ("0-1", "2-3"):
                    start(f"replay-{ids}", "device", "--checkpoint", str(replay_ckpt), "--replay", "--ids", ids,
                          "--fps", "5", "--t0", t0, "--data", str(builtin_small), "--domain", "clutter",
                          "--max-per-class", "3", "--stats", str(tmp_path / "stats" / "dev-{k}.json"), *common)
                end = time.monotonic() + 180
                while time.monotonic() < end and mon.n_predictions() < 15:
                    assert all(c.alive() for c in procs), "\n".join(c.tail(10) for c in procs)
                    time.sleep(0.2)
                snap = mon.snapshot()
                assert mon.n_predictions() >= 15, "\n".join(c.tail(10) for c in procs)
                assert sorted(snap["devices_up"]) == [0, 1, 2, 3]
                srv = mon.status_of("server", "0") or {}
                counters = srv.get("counters", {})
                assert srv.get("rejected") == {}, srv.get("rejected")
                assert counters["views"] >= 4 * (counters["decoded"] - 1)  # every decoded frame had all 4 views
                for k in range(4):  # each emulated device speaks for itself, on its own key
                    st = mon.status_of("device", str(k)) or {}
                    assert st.get("state") == "streaming" and st["counters"]["frames_sent"] > 0, (k, st)
            finally:
                mon.close()
        for c in procs[::-1]:
            c.stop(15)
        for k in range(4):  # and its own stats file
            assert (tmp_path / "stats" / f"dev-{k}.json").is_file()
    finally:
        for c in procs:
            c.stop(5)

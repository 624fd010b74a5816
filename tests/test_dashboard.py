"""The live dashboard (issue 12): its state aggregation fed with real encoded messages, the page and
its stream served over real Zenoh sessions on 127.0.0.1, and a short ``edge-emu up --dashboard``
watched in headless Chromium (Debian's ``chromium`` + ``chromium-driver``; skipped, with the reason,
where they are not installed).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

import edge_emulator.emulator.common  # noqa: F401  (registers the status schema)
from edge_emulator.dashboard import AdapterState, DashboardServer, DashboardState, Outcome, RoundTracker
from edge_emulator.transport import KeySpace, WireError, ZenohConfig, decode, encode, free_port, open_session
from _wait import wait_for

ROOT = Path(__file__).resolve().parents[1]


class Clock:
    """A settable clock (the state's notion of now)."""

    def __init__(self, t: float = 1_000_000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def wire(kind: str, **fields) -> dict:
    """A message as the monitor hands it over: encoded for the wire, then decoded."""
    return decode(encode(kind, **fields), kind)


def prediction(frame: int, *, version: int = 0, pred: int = 1, label: int | None = 1, complete: bool = True,
               latency_ms: float = 50.0, transport_ms: float | None = 5.0) -> dict:
    extra = {} if transport_ms is None else {"transport_ms": transport_ms}
    return wire("prediction", frame=frame, version=version, pred=pred, probs=np.full(7, 1 / 7, np.float32),
                complete=complete, missing=[] if complete else [2], latency_ms=latency_ms, label=label, **extra)


def status(role: str, pid: str, **body) -> dict:
    body.setdefault("state", "running")
    body.setdefault("version", 0)
    return wire("status", role=role, id=pid, t=time.time(), pid=123, **body)


def adapter_status(state: str, version: int = 0, progress: float = 0.0) -> dict:
    return wire("adapter_status", state=state, version=version, t=time.time(), progress=progress, detail="x")


# --------------------------------------------------------------------------- state, unit
def test_dashboard_state_frames_fps_incomplete_latency_and_accuracy():
    clock = Clock()
    s = DashboardState(window=4, clock=clock)
    for f in range(10):
        clock.t += 0.25
        s.feed("prediction", prediction(f, pred=1, label=1 if f < 6 else 0, complete=f != 3,
                                        latency_ms=40.0 + f, transport_ms=4.0))
    snap = s.snapshot()
    sv = snap["server"]
    assert sv["frames"] == 10 and sv["incomplete"] == 1 and sv["last_frame"] == 9
    assert sv["fps"] == pytest.approx(10 / 5.0)  # 10 frames in the last 5 s
    lat = sv["latency_ms"]
    assert lat["end_to_end"]["p50"] == pytest.approx(44.5)
    assert lat["transport"]["p50"] == pytest.approx(4.0)
    assert lat["device_and_server"]["p50"] == pytest.approx(40.5)
    acc = snap["accuracy"]
    assert acc["current"] == 0.0  # the last 4 labeled frames are wrong
    assert acc["by_version"] == [{"version": 0, "frames": 10, "labeled": 10, "accuracy": 0.6}]
    assert len(acc["series"]["t"]) == 3 and acc["series"]["frames"] == [3, 4, 3]  # one point a second
    clock.t += 10
    assert s.snapshot()["server"]["fps"] == 0.0


def test_dashboard_state_marks_version_switches_and_accuracy_per_version():
    clock = Clock()
    s = DashboardState(clock=clock)
    for f in range(5):
        s.feed("prediction", prediction(f, version=0, pred=0, label=1))
    clock.t += 1
    for f in range(5, 9):
        s.feed("prediction", prediction(f, version=1, pred=1, label=1))
    s.feed("prediction", prediction(4, version=0, pred=1, label=1))  # a late frame of v0: no switch
    acc = s.snapshot()["accuracy"]
    assert acc["switches"] == [{"version": 1, "frame": 5, "t": clock.t}]
    assert [(v["version"], v["accuracy"]) for v in acc["by_version"]] == [(0, 1 / 6), (1, 1.0)]
    assert acc["series"]["version"][-1] == 1


def test_dashboard_state_devices_alive_frames_set_and_estimated_snr_restarts():
    s = DashboardState()
    for k, snr in enumerate((2.0, 0.0, -2.0, 0.0)):
        s.feed("alive", {"role": "device", "id": str(k), "up": True}, ("device", str(k)))
        s.feed("status", status("device", str(k), state="streaming", counters={"frames_sent": 10 + k},
                                info={"snr_db": snr, "channel": "analog"}), ("device", str(k)))
    s.feed("snr", wire("snr", t=time.time(), snr_db=[1.9, float("nan"), -2.1, 0.2]))
    s.feed("alive", {"role": "device", "id": "2", "up": False}, ("device", "2"))
    devs = {d["id"]: d for d in s.snapshot()["devices"]}
    assert sorted(devs) == [0, 1, 2, 3]
    assert [devs[k]["frames_sent"] for k in range(4)] == [10, 11, 12, 13]
    assert [devs[k]["snr_set"] for k in range(4)] == [2.0, 0.0, -2.0, 0.0]
    assert devs[0]["snr_est"] == pytest.approx(1.9) and devs[1]["snr_est"] is None  # not finite: null
    assert devs[2]["alive"] is False and devs[2]["restarts"] == 0
    s.feed("alive", {"role": "device", "id": "2", "up": True}, ("device", "2"))  # restarted
    s.feed("status", status("device", "2", counters={"frames_sent": 1}, info={"snr_db": -2.0}), ("device", "2"))
    d2 = s.snapshot()["devices"][2]
    assert d2["alive"] is True and d2["restarts"] == 1 and d2["frames_sent"] == 1


def test_dashboard_state_rejected_by_reason_and_process():
    s = DashboardState()
    s.feed("status", status("server", "0", rejected={"bad_signature": 2, "too_large": 1}), ("server", "0"))
    s.feed("status", status("device", "1", rejected={"bad_signature": 3}), ("device", "1"))
    s.feed("status", status("device", "0"), ("device", "0"))
    s.own_rejects.inc("not_msgpack")
    rj = s.snapshot()["rejected"]
    assert rj["total"] == 7
    assert rj["by_reason"] == {"bad_signature": 5, "not_msgpack": 1, "too_large": 1}
    assert set(rj["by_process"]) == {"server/0", "device/1", "dashboard"}


def test_dashboard_snapshot_is_strict_json():
    s = DashboardState()
    s.feed("snr", wire("snr", t=time.time(), snr_db=[float("inf"), float("nan")]))
    s.feed("prediction", prediction(0, latency_ms=float("nan"), transport_ms=None))
    json.dumps(s.snapshot(), allow_nan=False)  # raises on NaN / inf


def test_dashboard_state_refuses_unknown_kinds_and_adapter_states():
    s = DashboardState()
    with pytest.raises(WireError, match="does not read"):
        s.feed("features", {})
    with pytest.raises(WireError) as e:
        s.feed("adapter_status", adapter_status("dancing"))
    assert e.value.reason == "unknown_state"


# --------------------------------------------------------------------------- adaptation rounds
def test_dashboard_adapter_round_collect_train_roll_out_commit():
    s = DashboardState()
    s.feed("adapter_status", adapter_status("collecting"))
    s.feed("status", status("adapter", "0", state="collecting", counters={"samples": 23, "adapt_after": 80},
                            info={"published": 0}), ("adapter", "0"))
    assert s.snapshot()["adapter"]["label"] == "collecting 23 of 80"
    s.feed("adapter_status", adapter_status("training", progress=0.4))
    assert s.snapshot()["adapter"]["label"] == "training 40%"
    s.feed("status", status("adapter", "0", counters={"samples": 80, "adapt_after": 80},
                            info={"published": 1, "switch_frame": 120}), ("adapter", "0"))
    s.feed("adapter_status", adapter_status("rolling_out"))
    assert s.snapshot()["adapter"]["label"] == "rolling out v1"
    s.feed("adapter_status", adapter_status("committing"))
    s.feed("adapter_status", adapter_status("committed", version=1))
    s.feed("status", status("adapter", "0", version=1, info={"published": 1, "switch_frame": 120,
                                                              "redeploy_seconds": 1.5}), ("adapter", "0"))
    a = s.snapshot()["adapter"]
    assert a["label"] == "committed v1" and a["version"] == 1
    (r,) = a["rounds"]
    assert (r["number"], r["version"], r["outcome"]) == (1, 1, "committed")
    assert [x["state"] for x in r["states"]] == ["training", "rolling_out", "committing", "committed"]
    assert (r["switch_frame"], r["redeploy_seconds"]) == (120, 1.5)
    # the adapter restarts and announces what it committed again: no new round
    s.feed("alive", {"role": "adapter", "id": "0", "up": False}, ("adapter", "0"))
    s.feed("alive", {"role": "adapter", "id": "0", "up": True}, ("adapter", "0"))
    for _ in range(3):
        s.feed("adapter_status", adapter_status("committed", version=1))
    assert len(s.snapshot()["adapter"]["rounds"]) == 1


def test_dashboard_round_tracker_failure_interruption_and_late_join():
    t = RoundTracker()
    t.observe("committed", 1, 10.0)  # joined late: the round before is known only by its result
    assert [(r.number, r.version, r.outcome, r.started_at) for r in t.rounds] == [(1, 1, Outcome.COMMITTED, None)]
    t.observe("training", 1, 11.0)
    t.observe("collecting", 1, 12.0)  # restarted mid-round
    assert t.rounds[-1].outcome is Outcome.INTERRUPTED
    t.observe("training", 1, 13.0)
    t.observe("failed", 1, 14.0)
    t.observe_info({"published": None, "error": "boom"})
    t.observe("failed", 1, 14.5)  # repeated: same round
    assert [r.outcome for r in t.rounds] == [Outcome.COMMITTED, Outcome.INTERRUPTED, Outcome.FAILED]
    assert t.rounds[-1].states == [("training", 13.0), ("failed", 14.0)] and t.state is AdapterState.FAILED
    assert t.rounds[-1].error == "boom"


# --------------------------------------------------------------------------- served over real Zenoh
@pytest.fixture()
def zenoh_net():
    """A router on a free 127.0.0.1 port and a publishing client."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohConfig(mode="router", listen=[ep])) as router, \
            open_session(ZenohConfig(connect=[ep])) as pub:
        yield ep, router, pub


def _get(url: str) -> tuple[int, dict, bytes]:
    with urllib.request.urlopen(url, timeout=5) as r:
        return r.status, dict(r.headers), r.read()


def test_dashboard_served_over_zenoh_page_stream_restarts_and_garbage(zenoh_net):
    from edge_emulator.emulator.monitor import Monitor

    ep, _router, pub = zenoh_net
    ks = KeySpace("lab")
    state = DashboardState("lab")
    with open_session(ZenohConfig(connect=[ep])) as sub, DashboardServer(state, "127.0.0.1", 0) as server:
        monitor = Monitor(sub, ks, 0, listener=state.feed, rejects=state.own_rejects)
        try:
            snap = lambda: json.loads(_get(server.url + "api/snapshot")[2])  # noqa: E731
            token = pub.liveliness().declare_token(ks.alive("device", "0"))
            time.sleep(0.3)  # the subscribers reach the router
            pub.put(f"{ks.prefix}/status/device/0", encode(
                "status", role="device", id="0", t=time.time(), pid=1, state="streaming", version=0,
                counters={"frames_sent": 7}, info={"snr_db": -6.0}))
            for f in range(3):
                pub.put(ks.predictions(), encode("prediction", frame=f, version=0, pred=1,
                                                 probs=np.ones(7, np.float32) / 7, complete=True, missing=[],
                                                 latency_ms=30.0, label=1, transport_ms=2.0))
            pub.put(ks.predictions(), b"\x00garbage")
            assert wait_for(lambda: snap()["server"]["frames"] == 3 and snap()["devices"], 5), snap()
            d = snap()["devices"][0]
            assert d["alive"] and d["frames_sent"] == 7 and d["snr_set"] == -6.0
            assert wait_for(lambda: snap()["rejected"]["by_process"].get("dashboard"), 5)
            # the device restarts: its token goes and comes back
            token.undeclare()
            assert wait_for(lambda: not snap()["devices"][0]["alive"], 5)
            token = pub.liveliness().declare_token(ks.alive("device", "0"))
            assert wait_for(lambda: snap()["devices"][0]["alive"] and snap()["devices"][0]["restarts"] == 1, 5)
            token.undeclare()
            # the page and its files, nothing but this origin named
            code, headers, body = _get(server.url)
            assert code == 200 and b"/static/uplot/uPlot.iife.min.js" in body and b"http" not in body
            assert "default-src 'self'" in headers["content-security-policy"]
            for path in ("static/app.js", "static/style.css", "static/uplot/uPlot.iife.min.js",
                         "static/uplot/uPlot.min.css"):
                assert _get(server.url + path)[0] == 200, path
            # the stream: a snapshot at least once a second
            with urllib.request.urlopen(server.url + "events", timeout=5) as r:
                assert r.headers["content-type"].startswith("text/event-stream")
                t0, events = time.monotonic(), []
                while len(events) < 3:
                    line = r.readline().decode()
                    if line.startswith("data: "):
                        events.append(json.loads(line[6:]))
                assert (time.monotonic() - t0) / 2 < 1.0
                assert events[-1]["server"]["frames"] == 3
        finally:
            monitor.close()


def test_dashboard_command_connects_serves_and_stops_on_sigterm(zenoh_net):
    ep, _router, pub = zenoh_net
    port = free_port()
    url = f"http://127.0.0.1:{port}/"
    p = subprocess.Popen([sys.executable, "-m", "edge_emulator", "dashboard", "--connect", ep, "--system", "lab",
                          "--dashboard-port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    try:
        token = pub.liveliness().declare_token(KeySpace("lab").alive("device", "3"))

        def devices():
            assert p.poll() is None, p.stdout.read()
            try:
                return json.loads(_get(url + "api/snapshot")[2])["devices"]
            except OSError:
                return None

        assert wait_for(devices, 60, step=0.2) == [{**devices()[0], "id": 3, "alive": True}]
        token.undeclare()
        p.send_signal(signal.SIGTERM)
        assert p.wait(20) == 0
        assert f"dashboard: {url}" in p.stdout.read()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)


def test_dashboard_port_taken_is_one_line_error():
    state = DashboardState()
    with DashboardServer(state, "127.0.0.1", 0) as server:
        with pytest.raises(ValueError, match=f"cannot serve the dashboard on 127.0.0.1:{server.port}"):
            DashboardServer(state, "127.0.0.1", server.port)


def test_dashboard_cli_refuses_bad_options_before_any_work():
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    for args, msg in ((["--dashboard-port", "70000"], "--dashboard-port must be within 0..65535"),
                      (["--connect", "127.0.0.1:7447"], "bad endpoint"),
                      (["--system", "a/b"], "bad system id")):
        p = subprocess.run([sys.executable, "-m", "edge_emulator", "dashboard", *args], capture_output=True,
                           text=True, timeout=60, env=env)
        assert p.returncode == 2, (args, p.stdout, p.stderr)
        assert msg in p.stderr and "Traceback" not in p.stderr, p.stderr


# --------------------------------------------------------------------------- up --dashboard in Chromium
CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")


@pytest.fixture(scope="module")
def small_ckpt(builtin_small, tmp_path_factory) -> Path:
    """A source model trained briefly (the page is under test, not the model)."""
    from edge_emulator.config import TrainConfig
    from edge_emulator.training.run import run_train

    out = tmp_path_factory.mktemp("dash") / "source"
    run_train(data=str(builtin_small), source="render", out=out, backbone="resnet18", weights="none",
              snr_db=[20.0] * 4, train_cfg=TrainConfig(epochs=2, seed=0), show_progress=False)
    return out


def _browser():
    """Headless Chromium with its performance (network) log."""
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium not installed (pip install -e '.[dev]')")
    from selenium.webdriver.chrome.service import Service

    if not (CHROMIUM and CHROMEDRIVER):
        pytest.skip("chromium / chromedriver not installed (Debian: apt-get install chromium chromium-driver; "
                    "`make test` installs them when apt is available)")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--window-size=1400,1500"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"performance": "ALL"})
    return webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)


def _requested_urls(driver) -> list[str]:
    """Every URL the page asked for: the DevTools network log and the resource timing entries."""
    urls = []
    for entry in driver.get_log("performance"):
        msg = json.loads(entry["message"])["message"]
        if msg.get("method") == "Network.requestWillBeSent":
            urls.append(msg["params"]["request"]["url"])
    urls += driver.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
    return urls


@pytest.mark.slow
def test_up_dashboard_in_headless_chromium(small_ckpt, builtin_small, tmp_path):
    driver = _browser()
    port = free_port()
    url = f"http://127.0.0.1:{port}/"
    cmd = [sys.executable, "-m", "edge_emulator", "up", "--checkpoint", str(small_ckpt), "--data", str(builtin_small),
           "--target", "render", "--fps", "4", "--duration", "120", "--adapt-after", "100000", "--no-live",
           "--out", str(tmp_path / "up"), "--dashboard", "--dashboard-port", str(port)]
    log = open(tmp_path / "up.log", "w")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))

    def snapshot() -> dict | None:
        assert proc.poll() is None, (tmp_path / "up.log").read_text()[-3000:]
        try:
            return json.loads(_get(url + "api/snapshot")[2])
        except OSError:
            return None

    try:
        s = wait_for(lambda: (lambda x: x if x and sum(d["alive"] for d in x["devices"]) == 4
                              and x["server"]["frames"] > 0 else None)(snapshot()), 300, step=0.5)
        assert s, (tmp_path / "up.log").read_text()[-3000:]
        driver.get(url)
        rows = lambda: driver.execute_script("return document.querySelectorAll('#devices tbody tr').length")  # noqa: E731
        frames = lambda: int(driver.find_element("id", "frames").text)  # noqa: E731
        assert wait_for(lambda: rows() == 4 and frames() > 0, 30), driver.page_source[:2000]
        cells = driver.execute_script(
            "return [...document.querySelectorAll('#devices tbody tr')].map(r => r.cells[1].textContent)")
        assert cells == ["yes"] * 4
        first = frames()
        assert wait_for(lambda: frames() > first, 10), (first, frames())  # it updates while frames stream
        assert driver.find_element("id", "conn").text == "live"
        urls = _requested_urls(driver)
        assert any(u.endswith("/static/uplot/uPlot.iife.min.js") for u in urls), urls
        assert any(u.endswith("/events") for u in urls), urls
        foreign = [u for u in urls if not (u.startswith(url) or u.startswith("data:"))]
        assert not foreign, f"the page fetched from elsewhere than 127.0.0.1: {foreign}"
        driver.save_screenshot(str(tmp_path / "dashboard.png"))
    finally:
        driver.quit()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)  # up stops its children
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)
        log.close()

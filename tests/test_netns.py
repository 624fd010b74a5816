"""The emulator's processes on separate (network-namespace) hosts.

A private lab this test builds itself and always deletes: one namespace per host, a bridge in
the router's namespace, one veth pair per other host created *directly between namespaces* (no
interface ever appears in the root namespace), addresses from 10.77.0.0/24 that exist only
there, no default route anywhere.  Traffic cannot leave the machine.

Skipped, with the reason, when not root, when ``ip`` (iproute2) is missing, or when this kernel
/ container refuses ``ip netns add`` or veth pairs.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
IP = shutil.which("ip")
SUBNET = "10.77.0"
ROUTER_ADDR = f"{SUBNET}.1"
PORT = 7447


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run([IP, *args], capture_output=True, text=True, timeout=20, check=check)


class Lab:
    """Namespaces ``<tag>r`` (router, bridge, 10.77.0.1) and ``<tag>h<i>`` (10.77.0.<10+i>)."""

    def __init__(self, n_hosts: int):
        self.tag = f"ee{os.getpid() % 100000}"
        self.router_ns = f"{self.tag}r"
        self.hosts = [f"{self.tag}h{i}" for i in range(n_hosts)]
        self.addr = {h: f"{SUBNET}.{10 + i}" for i, h in enumerate(self.hosts)}
        self.created: list[str] = []
        self.procs: list[subprocess.Popen] = []

    def build(self) -> None:
        r = self.router_ns
        for ns in [r, *self.hosts]:
            _ip("netns", "add", ns)
            self.created.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        _ip("-n", r, "link", "add", "br0", "type", "bridge")
        _ip("-n", r, "addr", "add", f"{ROUTER_ADDR}/24", "dev", "br0")
        _ip("-n", r, "link", "set", "br0", "up")
        for i, h in enumerate(self.hosts):
            # both ends are born inside namespaces: the root namespace never sees them
            _ip("-n", r, "link", "add", f"v{i}", "type", "veth", "peer", "name", "eth0", "netns", h)
            _ip("-n", r, "link", "set", f"v{i}", "master", "br0", "up")
            _ip("-n", h, "addr", "add", f"{self.addr[h]}/24", "dev", "eth0")
            _ip("-n", h, "link", "set", "eth0", "up")

    def spawn(self, ns: str, args: list[str], *, env: dict[str, str] | None = None, log: Path | None = None,
              **kw) -> subprocess.Popen:
        """Run ``args`` in namespace ``ns``; output to pipes, or (long runs) to the file ``log``."""
        env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", **(env or {}))
        out = open(log, "w") if log else subprocess.PIPE
        try:
            p = subprocess.Popen([IP, "netns", "exec", ns, *args], stdout=out,
                                 stderr=subprocess.STDOUT if log else subprocess.PIPE,
                                 text=True, env=env, cwd=ROOT, **kw)
        finally:
            if log:
                out.close()
        self.procs.append(p)
        return p

    def destroy(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        for ns in reversed(self.created):  # deleting a namespace deletes its veth ends
            _ip("netns", "del", ns, check=False)
        self.created.clear()


@pytest.fixture()
def lab(request):
    n = getattr(request, "param", 5)
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    if IP is None:
        pytest.skip("no `ip` command (apt-get install iproute2)")
    lab = Lab(n)
    try:
        lab.build()
    except subprocess.CalledProcessError as e:
        lab.destroy()
        pytest.skip(f"cannot build the namespace lab here: `{' '.join(e.cmd[1:])}` failed: {e.stderr.strip()}")
    try:
        yield lab
    finally:
        lab.destroy()
        left = _ip("netns", "list", check=False).stdout
        assert lab.tag not in left, f"namespaces left behind: {left}"


def wait_line(p: subprocess.Popen, word: str, timeout: float) -> str:
    """Read ``p``'s stdout until a line containing ``word`` (bounded by ``timeout``)."""
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(p.stdout, selectors.EVENT_READ)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if not sel.select(timeout=max(0.0, end - time.monotonic())):
            break
        line = p.stdout.readline()
        if not line:
            break
        if word in line:
            return line
    err = p.stderr.read() if p.poll() is not None else "(still running)"
    raise AssertionError(f"no {word!r} from {p.args[3:]} within {timeout}s; stderr: {err[-2000:]}")


# child programs (run inside the namespaces with `ip netns exec`)
ROUTER = """
import sys, threading
from edge_emulator.transport import run_router
stop = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
run_router(sys.argv[1], stop, on_ready=lambda s: print("ready", flush=True), poll_s=0.05)
"""

DEVICE = """
import sys, time
import numpy as np
from edge_emulator.transport import KeySpace, ZenohConfig, encode, open_session
ep, k, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
ks = KeySpace("netns")
with open_session(ZenohConfig(connect=[ep])) as s:
    token = s.liveliness().declare_token(ks.alive("device", k))
    pub = s.declare_publisher(ks.features(k))
    deadline = time.monotonic() + 20
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.02)
    z = np.full(64, k, np.float32)
    for f in range(n):
        pub.put(encode("features", frame=f, device=k, version=0, t_capture=time.time(), t_send=time.time(), z=z))
        time.sleep(0.005)
    print("sent", n, flush=True)
    time.sleep(1.0)
"""

SERVER = """
import json, sys, threading, time
from edge_emulator.transport import KeySpace, ZenohConfig, decode, device_index, open_session
ep, K, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
ks = KeySpace("netns")
counts, frames, alive, bad = [0] * K, [set() for _ in range(K)], set(), [0]
done = threading.Event()
def on_features(sample):
    try:
        m = decode(sample.payload, "features")
        k = device_index(sample.key_expr)
        assert m["device"] == k and float(m["z"][0]) == k
        counts[k] += 1; frames[k].add(m["frame"])
    except Exception:
        bad[0] += 1
    if all(c >= n for c in counts):
        done.set()
with open_session(ZenohConfig(connect=[ep])) as s:
    s.liveliness().declare_subscriber(ks.alive_all("device"), lambda smp: alive.add(str(smp.key_expr)), history=True)
    s.declare_subscriber(ks.features_all(), on_features)
    print("ready", flush=True)
    done.wait(60)
    time.sleep(0.2)
    print("result", json.dumps({"counts": counts, "distinct": [len(f) for f in frames], "bad": bad[0],
                                "alive": sorted(alive)}), flush=True)
"""

PROBE = """
import socket, sys
s = socket.socket(); s.settimeout(2)
try:
    s.connect((sys.argv[1], int(sys.argv[2]))); print("reachable")
except OSError as e:
    print("unreachable", e)
"""


def test_router_devices_and_server_in_separate_namespaces(lab):
    """Router in its namespace, 4 devices and the server each in their own, over TCP on the
    private bridge: every device's frames reach the server intact, liveliness crosses too."""
    K, N = 4, 100
    ep = f"tcp/{ROUTER_ADDR}:{PORT}"
    py = sys.executable
    router = lab.spawn(lab.router_ns, [py, "-c", ROUTER, ep], stdin=subprocess.PIPE)
    wait_line(router, "ready", 30)
    server_ns, device_ns = lab.hosts[K], lab.hosts[:K]
    # the hosts see the router only through the lab; the lab has no way out
    routes = _ip("-n", server_ns, "route", "show").stdout
    assert "default" not in routes and f"{SUBNET}.0/24" in routes
    probe = lab.spawn(server_ns, [py, "-c", PROBE, ROUTER_ADDR, str(PORT)])
    assert probe.communicate(timeout=20)[0].startswith("reachable")
    server = lab.spawn(server_ns, [py, "-c", SERVER, ep, str(K), str(N)])
    wait_line(server, "ready", 30)
    devices = [lab.spawn(ns, [py, "-c", DEVICE, ep, str(k), str(N)]) for k, ns in enumerate(device_ns)]
    for d in devices:
        wait_line(d, "sent", 60)
    res = json.loads(wait_line(server, "result", 70).split(" ", 1)[1])
    assert res["bad"] == 0
    assert res["counts"] == [N] * K and res["distinct"] == [N] * K, res
    assert res["alive"] == [f"edge/netns/alive/device/{k}" for k in range(K)]
    router.stdin.close()
    assert router.wait(20) == 0


def _cli_has(*commands: str) -> str | None:
    """None when `edge-emu` has every command, else why not."""
    try:
        import typer

        from edge_emulator.cli import app
    except Exception as e:  # noqa: BLE001
        return f"edge_emulator.cli not importable: {e}"
    group = typer.main.get_command(app)
    with group.make_context("edge-emu", ["--help"], resilient_parsing=True) as ctx:
        missing = [c for c in commands if group.get_command(ctx, c) is None]
    return f"edge-emu lacks commands {missing}" if missing else None


def _make_checkpoint(out: Path, data: Path, K: int) -> Path:
    from edge_emulator.checkpoint import save_checkpoint
    from edge_emulator.config import SystemConfig
    from edge_emulator.data import MultiDomainImageFolder
    from edge_emulator.models import EdgeInferenceSystem

    classes = list(MultiDomainImageFolder(data).classes)
    cfg = SystemConfig(num_classes=len(classes), classes=classes, num_devices=K, backbone="resnet18",
                       weights="none", snr_db=[10.0] * K)
    return save_checkpoint(out, EdgeInferenceSystem(cfg), extra={"data": str(data), "source": "render"})


@pytest.mark.slow
def test_emulator_processes_in_separate_namespaces(lab, builtin_small, tmp_path):
    """`edge-emu router` in one namespace, `edge-emu server` and 4 `edge-emu device` in four
    others, all over the private bridge: the server decodes complete frames from every device."""
    why = _cli_has("router", "device", "server")
    if why:
        pytest.skip(why)
    K, DURATION = 4, 8.0
    ckpt = _make_checkpoint(tmp_path / "ckpt", builtin_small, K)
    ep = f"tcp/{ROUTER_ADDR}:{PORT}"
    py = [sys.executable, "-m", "edge_emulator.cli"]
    # (the children inherit the test session's isolated EDGE_EMU_CACHE)
    env = {"EDGE_EMU_KEY": "hex:" + "5a" * 32, "EDGE_EMU_THREADS": "1", "OMP_NUM_THREADS": "1"}
    t0 = str(int(time.time()))
    logs = tmp_path / "logs"
    logs.mkdir()

    def spawn(name, ns, args):
        return lab.spawn(ns, py + args, env=env, log=logs / f"{name}.log")

    def log_of(name: str) -> str:
        return (logs / f"{name}.log").read_text(errors="replace")[-3000:]

    router = spawn("router", lab.router_ns, ["router", "--listen", ep, "--insecure"])
    end = time.monotonic() + 60
    while "listening" not in log_of("router"):
        assert router.poll() is None and time.monotonic() < end, f"router did not start: {log_of('router')}"
        time.sleep(0.1)
    server_stats = tmp_path / "server.json"
    server = spawn("server", lab.hosts[K], ["server", "--checkpoint", str(ckpt), "--connect", ep, "--insecure",
                                            "--stats", str(server_stats)])
    devices = [spawn(f"device-{k}", lab.hosts[k], ["device", "--checkpoint", str(ckpt), "--index", str(k), "--connect", ep, "--insecure",
                                    "--data", str(builtin_small), "--domain", "clutter", "--fps", "4", "--t0", t0,
                                    "--duration", str(DURATION), "--wait-peers", "60", "--offer-every", "0",
                                    "--stats", str(tmp_path / f"device-{k}.json")])
               for k in range(K)]
    for k, d in enumerate(devices):
        try:
            rc = d.wait(150)
        except subprocess.TimeoutExpired:
            pytest.fail(f"device {k} did not finish")
        assert rc == 0, f"device {k} exited {rc}: {log_of(f'device-{k}')}"
    time.sleep(1.5)  # the last frames' deadline
    server.terminate()
    assert server.wait(30) == 0, log_of("server")
    sent = [json.loads((tmp_path / f"device-{k}.json").read_text())["frames_sent"] for k in range(K)]
    st = json.loads(server_stats.read_text())
    c = st["counters"]
    assert min(sent) >= 0.5 * DURATION * 4, sent
    # every view crossed the lab (a view later than its frame's deadline counts as late, on this
    # oversubscribed 2-core machine that happens)
    assert c["views"] + c["late_views"] == sum(sent), (c, sent)
    assert c["decoded"] >= min(sent) and c["decoded"] - c["incomplete"] >= 0.5 * min(sent), c
    assert c["mismatched"] == 0 and not st["rejected"], st

"""Added transport latency per frame at a paced load (target (b)), measured.

    python bench/bench_latency.py [--devices 4] [--fps 25] [--seconds 20] [--repeat 3]
                                  [--out runs/bench/latency.json]

The real ``edge-emu router`` and ``edge-emu server`` processes; one publisher process per
device (as in a deployment, each device its own process and session) puts pre-encoded
``features`` envelopes of K devices at ``--fps`` frames per second each, stamping ``t_send``
(``time.time()``) immediately before each ``put``. The server stamps its receive time first
thing in its subscriber callback and reports, per decoded frame, ``transport_ms`` = the largest
``t_recv - t_send`` over the frame's K views (``server/predictions``). Both stamps are the same
machine clock, so this is exactly the device-publish -> router -> server-receive latency added
by the transport (serialisation, loopback TCP twice, zenoh routing, the callback hand-off).

Prints p50 / p90 / p99 / max over all frames of each run, and the spread over ``--repeat``
runs. Loopback only, multicast scouting off, bounded by ``--seconds``.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import Proc, busy_fraction, child_env, cli, machine, make_checkpoint, pct, spread, start_router, write_result  # noqa: E402


def device_publisher(ep, K, a_out, k, fps, seconds, ready, go, out, express=False):
    """Device k alone: its own session, its own key, ``fps`` frames/s, frame ids shared by all."""
    import struct

    import zenoh

    from bench_server import FRAME_BASE, template
    from edge_emulator.transport import KeySpace, ZenohConfig, open_session

    ks = KeySpace("default")
    buf, f_at, marks = template(k, a_out)
    pack_q, pack_d = struct.Struct(">Q").pack_into, struct.Struct(">d").pack_into
    with open_session(ZenohConfig(connect=[ep])) as s:
        pub = s.declare_publisher(ks.features(k), congestion_control=zenoh.CongestionControl.BLOCK, express=express)
        end = time.monotonic() + 20
        while not pub.matching_status.matching and time.monotonic() < end:
            time.sleep(0.02)
        ready.put(k)
        t_start = go.get(timeout=60)  # a shared unix time for frame 0
        n = int(seconds * fps)
        for f in range(n):
            due = t_start + f / fps
            while True:
                d = due - time.time()
                if d <= 0:
                    break
                time.sleep(min(d, 0.01))
            pack_q(buf, f_at, FRAME_BASE + f)
            t = time.time()
            pack_d(buf, marks[0], t)
            pack_d(buf, marks[1], time.time())
            pub.put(bytes(buf))
        out.put((k, n))
        time.sleep(0.5)


BARE = """
import json, sys, threading, time
from edge_emulator.transport import KeySpace, ZenohConfig, decode, open_session
ep, K, n, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
ks = KeySpace("default")
per_frame, lock, done = {}, threading.Lock(), threading.Event()
def on(sample):
    t = time.time()
    m = decode(sample.payload, "features")
    with lock:
        d = per_frame.setdefault(m["frame"], [])
        d.append((t - m["t_send"]) * 1e3)
        if len(per_frame) >= n and all(len(v) >= K for v in per_frame.values()):
            done.set()
with open_session(ZenohConfig(connect=[ep])) as s:
    s.declare_subscriber(ks.features_all(), on)
    s.liveliness().declare_token(ks.alive("server", "bare"))
    print("ready", flush=True)
    done.wait(n + 120)
    with lock:
        json.dump({str(f): v for f, v in per_frame.items()}, open(out, "w"))
"""


def one_run(K: int, fps: float, seconds: float, work: Path, log_dir: Path, receiver: str = "server",
            express: bool = False) -> dict:
    from edge_emulator.checkpoint import read_config
    from edge_emulator.config import SystemConfig
    from edge_emulator.emulator.common import status_all
    from edge_emulator.transport import KeySpace, ZenohConfig, decode, free_port, open_session

    ck = make_checkpoint(work / f"ckpt-{K}", num_devices=K)
    a_out = SystemConfig.from_dict(read_config(ck)["system"]).a_out
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = start_router(port, log_dir)
    server = None
    procs = []
    try:
        bare_out = work / "bare.json"
        n_expected = int(seconds * fps)
        if receiver == "server":
            server = Proc("server", cli("server", "--checkpoint", str(ck), "--connect", ep, "--deadline-ms", "1000"),
                          log_dir, child_env())
        else:  # a bare subscriber process: the transport alone, no emulator code on the receive side
            server = Proc("bare", [sys.executable, "-c", BARE, ep, str(K), str(n_expected), str(bare_out)],
                          log_dir, child_env())
        ks = KeySpace("default")
        lat: list[float] = []
        incomplete = [0]
        up = threading.Event()
        with open_session(ZenohConfig(connect=[ep])) as s:
            def on_pred(sample):
                m = decode(sample.payload, "prediction")
                if m.get("transport_ms") is not None:
                    lat.append(float(m["transport_ms"]))
                incomplete[0] += int(not m["complete"])

            s.declare_subscriber(ks.predictions(), on_pred)
            s.declare_subscriber(status_all(ks), lambda smp: up.set())
            if receiver != "server":
                s.liveliness().declare_subscriber(ks.alive("server", "bare"), lambda smp: up.set(), history=True)
            if not up.wait(90):
                raise RuntimeError(f"server did not come up:\n{server.tail()}")
            ctx = mp.get_context("spawn")
            ready, out = ctx.Queue(), ctx.Queue()
            gos = [ctx.Queue() for _ in range(K)]
            procs = [ctx.Process(target=device_publisher, args=(ep, K, a_out, k, fps, seconds, ready, gos[k], out, express),
                                 daemon=True) for k in range(K)]
            for p in procs:
                p.start()
            for _ in procs:
                ready.get(timeout=60)
            t_start = time.time() + 0.5
            for q in gos:
                q.put(t_start)
            sent = [out.get(timeout=seconds + 60) for _ in procs]
            n_frames = min(n for _, n in sent)
            end = time.monotonic() + 10
            if receiver == "server":
                while len(lat) < n_frames and time.monotonic() < end:
                    time.sleep(0.1)
            else:
                server.p.wait(30)
                import json

                per = json.loads(bare_out.read_text())
                frames = sorted(per, key=int)
                lat = [max(per[f]) for f in frames]
                views = [x for f in frames[int(fps):] for x in per[f]]
        warm = lat[int(fps):]  # the first second is warm-up (connections, first allocations)
        extra = {}
        if receiver != "server":
            extra = {"per_view_p50_ms": round(pct(views, 50), 3), "per_view_p99_ms": round(pct(views, 99), 3)}
        return {"receiver": receiver, "express": express, **extra, "devices": K, "fps": fps, "frames": len(lat), "frames_sent": n_frames, "incomplete": incomplete[0],
                "p50_ms": round(pct(warm, 50), 3), "p90_ms": round(pct(warm, 90), 3),
                "p99_ms": round(pct(warm, 99), 3), "max_ms": round(max(warm), 3),
                "mean_ms": round(sum(warm) / len(warm), 3)}
    finally:
        for p in procs:
            p.join(10)
            if p.is_alive():
                p.terminate()
        if server is not None:
            server.stop()
        router.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", type=int, default=4)
    ap.add_argument("--fps", type=float, default=25.0, help="frames per second of every device")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--receiver", choices=("server", "bare"), default="server",
                    help="server: the real `edge-emu server`; bare: a plain subscriber process (the transport alone)")
    ap.add_argument("--express", action="store_true", help="publish with express=True (no batching), as an option")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    if not (1 <= a.devices <= 64 and 0 < a.fps <= 1000 and 0 < a.seconds <= 300 and 1 <= a.repeat <= 10):
        raise SystemExit("bounds: 1..64 devices, fps <= 1000, <= 300 s, <= 10 repeats")
    info = machine()
    info["busy_before"] = round(busy_fraction(1.0), 2)
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench-latency-") as tmp:
        for rep in range(a.repeat):
            r = one_run(a.devices, a.fps, a.seconds, Path(tmp), Path(tmp) / "logs", a.receiver, a.express)
            r["repeat"] = rep
            print(f"rep {rep}: p50 {r['p50_ms']} ms  p99 {r['p99_ms']} ms  max {r['max_ms']} ms  "
                  f"({r['frames']} frames, {r['incomplete']} incomplete)", file=sys.stderr, flush=True)
            runs.append(r)
    info["busy_after"] = round(busy_fraction(1.0), 2)
    summary = {q: spread([r[q] for r in runs]) for q in ("p50_ms", "p99_ms", "max_ms")}
    write_result(a.out, {"bench": "latency", "args": vars(a) | {"out": str(a.out)}, "machine": info,
                         "summary": summary, "runs": runs})


if __name__ == "__main__":
    main()

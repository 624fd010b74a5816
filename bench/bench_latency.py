"""Latency per frame at a paced load: the edge server beside a bare subscriber, in the same run.

    python bench/bench_latency.py [--devices 4] [--fps 25] [--seconds 20] [--repeat 3]
                                  [--receivers server,bare] [--out FILE.json]

The real ``edge-emu router`` and ``edge-emu server`` processes; one publisher process per
device (as in a deployment, each device its own process and session) puts pre-encoded
``features`` envelopes of K devices at ``--fps`` frames per second each, stamping ``t_send``
(``time.time()``) immediately before each ``put``. The server stamps its receive time first
thing in its subscriber callback and reports, per decoded frame, ``transport_ms`` = the largest
``t_recv - t_send`` over the frame's K views (``server/predictions``). Both stamps are the same
machine clock, so this is exactly the device-publish -> router -> server-receive latency added
by the transport (serialisation, loopback TCP twice, zenoh routing, the callback hand-off).

Per frame, besides ``transport_ms``, the *done* latency: from the last ``t_send`` of the frame's
K views (the publishers report what they stamped) to the moment the receiver is done with the
frame: the server's ``t_decision`` (its prediction decoded, in the prediction message), the bare
subscriber's receipt of the frame's last view. ``added_*_ms`` in the summary = server minus bare,
repeat by repeat: what the emulator's server adds to the transport.

Prints p50 / p90 / p99 / max over all frames of each run, and the spread over ``--repeat``
runs. Loopback only, multicast scouting off, bounded by ``--seconds``.
"""

from __future__ import annotations

import multiprocessing as mp
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import (  # noqa: E402
    Proc, bench_parser, child_env, cli, machine_after, machine_before, make_checkpoint, pct, spread,
    start_router, write_result,
)
from bench_server import CLOCK_FPS, FRAME_BASE  # noqa: E402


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
        stamps: list[float] = []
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
            t_send = time.time()
            pack_d(buf, marks[1], t_send)
            pub.put(bytes(buf))
            stamps.append(t_send)
        out.put((k, n, stamps))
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
        d.append(((t - m["t_send"]) * 1e3, t))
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
        if receiver == "server":  # its frame clock puts the publishers' frame ids at the present
            t0 = time.time() - FRAME_BASE / CLOCK_FPS
            server = Proc("server", cli("server", "--checkpoint", str(ck), "--connect", ep, "--deadline-ms", "1000",
                                        "--fps", str(CLOCK_FPS), "--t0", repr(t0), "--frame-window", "3600"),
                          log_dir, child_env())
        else:  # a bare subscriber process: the transport alone, no emulator code on the receive side
            server = Proc("bare", [sys.executable, "-c", BARE, ep, str(K), str(n_expected), str(bare_out)],
                          log_dir, child_env())
        ks = KeySpace("default")
        lat: list[float] = []
        decided: dict[int, float] = {}  # frame -> t_decision
        incomplete = [0]
        up = threading.Event()
        with open_session(ZenohConfig(connect=[ep])) as s:
            def on_pred(sample):
                m = decode(sample.payload, "prediction")
                if m.get("transport_ms") is not None:
                    lat.append(float(m["transport_ms"]))
                if m.get("t_decision") is not None:
                    decided[int(m["frame"]) - FRAME_BASE] = float(m["t_decision"])
                incomplete[0] += int(not m["complete"])

            s.declare_subscriber(ks.predictions(), on_pred)
            s.declare_subscriber(ks.status_all(), lambda smp: up.set())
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
            n_frames = min(n for _, n, _ in sent)
            last_send = [max(st[f] for _, _, st in sent) for f in range(n_frames)]
            end = time.monotonic() + 10
            if receiver == "server":
                while len(lat) < n_frames and time.monotonic() < end:
                    time.sleep(0.1)
            else:
                server.p.wait(30)
                import json

                per = json.loads(bare_out.read_text())
                frames = sorted(per, key=int)
                lat = [max(x[0] for x in per[f]) for f in frames]
                views = [x[0] for f in frames[int(fps):] for x in per[f]]
                decided = {int(f) - FRAME_BASE: max(x[1] for x in per[f]) for f in frames if len(per[f]) >= K}
        warm = lat[int(fps):]  # the first second is warm-up (connections, first allocations)
        done = [(decided[f] - last_send[f]) * 1e3 for f in range(int(fps), n_frames) if f in decided]
        extra = {}
        if receiver != "server":
            extra = {"per_view_p50_ms": round(pct(views, 50), 3), "per_view_p99_ms": round(pct(views, 99), 3)}
        return {"receiver": receiver, "express": express, **extra, "devices": K, "fps": fps, "frames": len(lat), "frames_sent": n_frames, "incomplete": incomplete[0],
                "p50_ms": round(pct(warm, 50), 3), "p90_ms": round(pct(warm, 90), 3),
                "p99_ms": round(pct(warm, 99), 3), "max_ms": round(max(warm), 3),
                "mean_ms": round(sum(warm) / len(warm), 3),
                "done_frames": len(done), "done_p50_ms": round(pct(done, 50), 3), "done_p99_ms": round(pct(done, 99), 3),
                "done_max_ms": round(max(done), 3)}
    finally:
        for p in procs:
            p.join(10)
            if p.is_alive():
                p.terminate()
        if server is not None:
            server.stop()
        router.stop()


def main() -> None:
    ap = bench_parser(__doc__, repeat=3)
    ap.add_argument("--devices", type=int, default=4)
    ap.add_argument("--fps", type=float, default=25.0, help="frames per second of every device")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--receivers", default="server,bare",
                    help="server: the real `edge-emu server`; bare: a plain subscriber process (the transport alone)")
    ap.add_argument("--express", action="store_true", help="publish with express=True (no batching), as an option")
    a = ap.parse_args()
    receivers = a.receivers.split(",")
    if not (1 <= a.devices <= 64 and 0 < a.fps <= 1000 and 0 < a.seconds <= 300 and 1 <= a.repeat <= 10
            and set(receivers) <= {"server", "bare"}):
        raise SystemExit("bounds: 1..64 devices, fps <= 1000, <= 300 s, <= 10 repeats, receivers server,bare")
    info = machine_before()
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench-latency-") as tmp:
        for rep in range(a.repeat):
            for receiver in receivers:
                r = one_run(a.devices, a.fps, a.seconds, Path(tmp), Path(tmp) / "logs", receiver, a.express)
                r["repeat"] = rep
                print(f"rep {rep} {receiver:6s}: done p50 {r['done_p50_ms']} ms  p99 {r['done_p99_ms']} ms  "
                      f"max {r['done_max_ms']} ms  (transport p50 {r['p50_ms']} ms; {r['done_frames']} frames, "
                      f"{r['incomplete']} incomplete)", file=sys.stderr, flush=True)
                runs.append(r)
    machine_after(info)
    summary = {rc: {q: spread([r[q] for r in runs if r["receiver"] == rc])
                    for q in ("p50_ms", "p99_ms", "max_ms", "done_p50_ms", "done_p99_ms", "done_max_ms")}
               for rc in receivers}
    if {"server", "bare"} <= set(receivers):
        for q in ("p50", "p99"):
            pairs = [(r, b) for r in runs if r["receiver"] == "server" for b in runs
                     if b["receiver"] == "bare" and b["repeat"] == r["repeat"]]
            summary[f"added_{q}_ms"] = spread([round(r[f"done_{q}_ms"] - b[f"done_{q}_ms"], 3) for r, b in pairs])
    write_result(a.out, {"bench": "latency", "args": vars(a) | {"out": str(a.out)}, "machine": info,
                         "summary": summary, "runs": runs})


if __name__ == "__main__":
    main()

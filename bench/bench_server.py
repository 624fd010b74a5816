"""Edge-server throughput and CPU per frame from pre-made features (target (c)), measured.

    python bench/bench_server.py [--devices 4,16,64] [--publishers 2] [--seconds 8]
                                 [--rate 0] [--repeat 3] [--out runs/bench/server.json]

The real ``edge-emu server`` process (its own OS process, a fresh checkpoint with K devices and
untrained heads) behind the real ``edge-emu router``; ``--publishers`` publisher processes put
pre-encoded ``features`` envelopes for K emulated devices (every key ``device/<k>/features``),
each publisher a disjoint set of frame ids with all K views of each of its frames, so the
server can complete every frame.  Publishers use congestion control BLOCK, as the devices do:
when the server falls behind, publishers wait instead of dropping, so "as fast as possible"
(``--rate 0``) measures what the server drains.  ``--rate R`` paces the publishers at R
feature messages/s in total instead.

Measured over the steady part of each run (the first second and the tail excluded), from the
server's own status messages (counters ``views`` = feature messages accepted, ``decoded`` =
frames decoded) and /proc/<server pid>/stat (user+system CPU of all its threads):

* ``views_per_s``: feature messages (one device's features of one frame) per second;
* ``frames_per_s``: K-view frames decoded per second (= views_per_s / K);
* ``cpu_us_per_view`` / ``cpu_us_per_frame``: server CPU time per message / per frame;
* ``server_cpu_util``: server CPU seconds per wall second (1.0 = one core).

Loopback only, multicast scouting off; every run bounded by ``--seconds`` (+ start-up).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import (  # noqa: E402
    Proc, busy_fraction, child_env, cli, machine, make_checkpoint, proc_cpu_seconds, spread, start_router, write_result,
)

FRAME_BASE = 1 << 33  # frame ids >= 2**32 are msgpack uint64: a fixed 8-byte field to patch
CLOCK_FPS = 1000.0  # the server's frame clock in this bench (window 3600 s: every frame a publisher sends is plausible)


def template(k: int, a_out: int, seed: int = 0):
    """One features envelope of device k and the byte offsets of its frame id and timestamps."""
    import numpy as np

    from edge_emulator.transport import encode

    rng = np.random.default_rng([seed, k])
    z = rng.standard_normal(a_out).astype(np.float32)  # ~unit power, like a real link output
    t_mark = 1234.5678
    buf = bytearray(encode("features", frame=FRAME_BASE, device=k, version=0, t_capture=t_mark, t_send=t_mark, z=z))
    f_at = buf.index(b"\xcf" + struct.pack(">Q", FRAME_BASE)) + 1
    marks = [i + 1 for i in range(len(buf)) if buf[i:i + 9] == b"\xcb" + struct.pack(">d", t_mark)]
    assert len(marks) == 2, "expected t_capture and t_send float64 fields"
    return buf, f_at, marks


def publisher(ep: str, K: int, a_out: int, p: int, P: int, rate: float, seconds: float, system: str,
              ready, go, out, close_ok=None) -> None:
    """Put frames p, p+P, p+2P, ... (all K views each) until ``seconds`` pass."""
    import zenoh

    from edge_emulator.transport import KeySpace, ZenohConfig, open_session

    ks = KeySpace(system)
    tpl = [template(k, a_out) for k in range(K)]
    pack_q, pack_d = struct.Struct(">Q").pack_into, struct.Struct(">d").pack_into
    with open_session(ZenohConfig(connect=[ep])) as s:
        pubs = [s.declare_publisher(ks.features(k), congestion_control=zenoh.CongestionControl.BLOCK) for k in range(K)]
        end = time.monotonic() + 20
        while not all(pb.matching_status.matching for pb in pubs) and time.monotonic() < end:
            time.sleep(0.02)
        ready.put(p)
        go.wait(60)
        t0 = time.monotonic()
        deadline = t0 + seconds
        sent = 0
        f = p
        per_s = rate / P if rate > 0 else 0.0
        while True:
            now = time.monotonic()
            if now >= deadline:
                break
            if per_s:
                due = int((now - t0) * per_s)
                if sent >= due:
                    time.sleep(0.0005)
                    continue
            t_now = time.time()
            for k in range(K):
                buf, f_at, marks = tpl[k]
                pack_q(buf, f_at, FRAME_BASE + f)
                pack_d(buf, marks[0], t_now)
                pack_d(buf, marks[1], time.time())
                pubs[k].put(bytes(buf))
            sent += K
            f += P
        out.put((p, sent, time.monotonic() - t0))
        # a put returns once queued: closing now would discard the backlog the server has not
        # taken yet, so wait until the bench has seen the server drain it
        if close_ok is not None:
            close_ok.wait(60)
        time.sleep(0.5)
        for pb in pubs:
            pb.undeclare()


def one_run(K: int, P: int, rate: float, seconds: float, work: Path, log_dir: Path) -> dict:
    import zenoh  # noqa: F401

    from edge_emulator.emulator.common import status_all
    from edge_emulator.transport import KeySpace, ZenohConfig, decode, free_port, open_session

    ck = make_checkpoint(work / f"ckpt-{K}", num_devices=K)
    a_out = __import__("edge_emulator.checkpoint", fromlist=["read_config"]).read_config(ck)["system"]
    from edge_emulator.config import SystemConfig

    a_out = SystemConfig.from_dict(a_out).a_out
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = start_router(port, log_dir)
    server = pubs = None
    try:
        # the shared frame clock puts frame FRAME_BASE at the present (frame ids are checked against it)
        t0 = time.time() - FRAME_BASE / CLOCK_FPS
        server = Proc(f"server-K{K}", cli("server", "--checkpoint", str(ck), "--connect", ep,
                                            "--deadline-ms", "5000", "--fps", str(CLOCK_FPS), "--t0", repr(t0),
                                            "--frame-window", "3600"), log_dir, child_env())
        samples: list[tuple[float, float, int, int]] = []  # (t_status, server_cpu, views, decoded)
        last_status: dict = {}
        lock = threading.Lock()

        def on_status(sample) -> None:
            try:
                m = decode(sample.payload, "status")
            except Exception:  # noqa: BLE001
                return
            if m["role"] != "server":
                return
            try:
                cpu = proc_cpu_seconds(server.pid)
            except OSError:
                return
            c = m.get("counters") or {}
            with lock:
                samples.append((time.monotonic(), cpu, int(c.get("views", 0)), int(c.get("decoded", 0))))
                last_status.clear()
                last_status.update(counters=c, rejected=m.get("rejected") or {})

        with open_session(ZenohConfig(connect=[ep])) as s:
            s.declare_subscriber(status_all(KeySpace("default")), on_status)
            end = time.monotonic() + 90
            while not samples and time.monotonic() < end and server.alive():
                time.sleep(0.1)
            if not samples:
                raise RuntimeError(f"server did not come up:\n{server.tail()}")
            ctx = mp.get_context("spawn")
            ready, out, go, close_ok = ctx.Queue(), ctx.Queue(), ctx.Event(), ctx.Event()
            pubs = [ctx.Process(target=publisher, args=(ep, K, a_out, p, P, rate, seconds, "default", ready, go, out,
                                                        close_ok), daemon=True) for p in range(P)]
            for pr in pubs:
                pr.start()
            for _ in pubs:
                ready.get(timeout=60)
            go.set()
            t_go = time.monotonic()
            results = [out.get(timeout=seconds + 60) for _ in pubs]
            t_stop = time.monotonic()
            sent = sum(r[1] for r in results)
            # drain: wait until the server has taken every view (bounded)
            end = time.monotonic() + 30
            while time.monotonic() < end:
                with lock:
                    last = samples[-1]
                c = last_status.get("counters", {})
                if last[2] + c.get("late_views", 0) + sum(last_status.get("rejected", {}).values()) >= sent:
                    break
                time.sleep(0.25)
            close_ok.set()
            with lock:
                ss = list(samples)
        win = [x for x in ss if t_go + 1.0 <= x[0] <= t_stop - 0.25]
        if len(win) < 2:
            raise RuntimeError("too few status samples in the measurement window")
        (t1, c1, v1, d1), (t2, c2, v2, d2) = win[0], win[-1]
        dt, dv, dd, dc = t2 - t1, v2 - v1, d2 - d1, c2 - c1
        final = ss[-1]
        return {"devices": K, "publishers": P, "rate_target": rate or "max", "seconds": round(dt, 2),
                "views_per_s": round(dv / dt), "frames_per_s": round(dd / dt),
                "cpu_us_per_view": round(dc / dv * 1e6, 1) if dv else None,
                "cpu_us_per_frame": round(dc / dd * 1e6, 1) if dd else None,
                "server_cpu_util": round(dc / dt, 2), "sent": sent, "received": final[2],
                "lost": sent - final[2] - last_status["counters"].get("late_views", 0)
                - sum(last_status["rejected"].values()),
                "decoded_total": final[3], "server_counters": last_status["counters"],
                "server_rejected": last_status["rejected"]}
    finally:
        if pubs:
            for pr in pubs:
                pr.join(10)
                if pr.is_alive():
                    pr.terminate()
        if server is not None:
            server.stop()
        router.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", default="4,16,64", help="emulated device counts K")
    ap.add_argument("--publishers", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--rate", type=float, default=0.0, help="total feature messages/s (0: as fast as possible)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    if not (1 <= a.publishers <= 16 and 0 < a.seconds <= 120 and 1 <= a.repeat <= 10):
        raise SystemExit("bounds: 1..16 publishers, 0..120 s, 1..10 repeats")
    info = machine()
    info["busy_before"] = round(busy_fraction(1.0), 2)
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench-server-") as tmp:
        work = Path(tmp)
        for rep in range(a.repeat):
            for K in [int(x) for x in a.devices.split(",")]:
                r = one_run(K, a.publishers, a.rate, a.seconds, work, work / "logs")
                r["repeat"] = rep
                print(f"K={K:3d} rep {rep}: {r['views_per_s']:7d} views/s {r['frames_per_s']:6d} frames/s  "
                      f"{r['cpu_us_per_view']} us CPU/view  util {r['server_cpu_util']}  lost {r['lost']}",
                      file=sys.stderr, flush=True)
                runs.append(r)
    summary = {}
    for K in sorted({r["devices"] for r in runs}):
        rs = [r for r in runs if r["devices"] == K]
        summary[K] = {"views_per_s": spread([r["views_per_s"] for r in rs]),
                      "frames_per_s": spread([r["frames_per_s"] for r in rs]),
                      "cpu_us_per_view": spread([r["cpu_us_per_view"] for r in rs if r["cpu_us_per_view"]]),
                      "lost": [r["lost"] for r in rs]}
    info["busy_after"] = round(busy_fraction(1.0), 2)
    write_result(a.out, {"bench": "server", "args": vars(a) | {"out": str(a.out)}, "machine": info,
                         "summary": summary, "runs": runs})


if __name__ == "__main__":
    main()

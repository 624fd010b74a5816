"""Round-trip latency through a Zenoh router on loopback (measured, not asserted).

    python bench/bench_transport.py [--count 2000] [--size 8192] [--warmup 200]

A router session (this process), a pinger client (this process) and an echo client (a child
process, so the two ends do not share a GIL).  The pinger puts an envelope of ``--size`` bytes
of float32 payload on ``.../ping``; the echo puts the same bytes back on ``.../pong``.  One
message in flight at a time; prints p50 / p90 / p99 / max of the round trip, default QoS and
``express=True`` (no batching).  Loopback only, multicast scouting off.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from edge_emulator.transport import KeySpace, ZenohConfig, decode, encode, free_port, open_session  # noqa: E402

KS = KeySpace("bench")
PING, PONG = f"{KS.prefix}/bench/ping", f"{KS.prefix}/bench/pong"


def echo(ep: str, ready, stop) -> None:
    with open_session(ZenohConfig(connect=[ep])) as s:
        pub = s.declare_publisher(PONG, express=True)
        s.declare_subscriber(PING, lambda sample: pub.put(sample.payload))
        ready.set()
        stop.wait(300)


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))]


def run(sess, count: int, warmup: int, size: int, express: bool) -> list[float]:
    arrived = threading.Event()
    box: dict[str, bytes] = {}

    def on_pong(sample) -> None:
        box["p"] = sample.payload.to_bytes()
        arrived.set()

    sub = sess.declare_subscriber(PONG, on_pong)
    pub = sess.declare_publisher(PING, express=express)
    z = np.random.default_rng(0).standard_normal(size // 4).astype(np.float32)
    rtts: list[float] = []
    lost = 0
    try:
        for i in range(warmup + count):
            payload = encode("features", frame=i, device=0, version=0, t_capture=time.time(), t_send=time.time(), z=z)
            arrived.clear()
            t0 = time.perf_counter()
            pub.put(payload)
            if not arrived.wait(2.0):
                lost += 1
                continue
            dt = time.perf_counter() - t0
            assert decode(box["p"], "features")["frame"] == i
            if i >= warmup:
                rtts.append(dt * 1e3)
    finally:
        pub.undeclare()
        sub.undeclare()
    if lost:
        print(f"  ({lost} pings timed out)")
    return rtts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=2000)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--size", type=int, default=8192, help="float32 payload bytes per message")
    args = ap.parse_args()
    ep = f"tcp/127.0.0.1:{free_port()}"
    ctx = mp.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    with open_session(ZenohConfig(mode="router", listen=[ep])):
        child = ctx.Process(target=echo, args=(ep, ready, stop), daemon=True)
        child.start()
        try:
            if not ready.wait(30):
                raise SystemExit("echo process did not start")
            with open_session(ZenohConfig(connect=[ep])) as s:
                time.sleep(0.3)
                size = len(encode("features", frame=0, device=0, version=0, t_capture=0.0, t_send=0.0,
                                  z=np.zeros(args.size // 4, np.float32)))
                print(f"round trip client -> router -> echo client -> router -> client, "
                      f"{size} B envelopes, {args.count} pings (+{args.warmup} warm-up), loopback")
                for express in (False, True):
                    r = run(s, args.count, args.warmup, args.size, express)
                    if not r:
                        print(f"  express={express!s:5}: no round trips")
                        continue
                    print(f"  express={express!s:5}: p50 {pct(r, 50):.3f} ms  p90 {pct(r, 90):.3f} ms  "
                          f"p99 {pct(r, 99):.3f} ms  max {max(r):.3f} ms  mean {statistics.fmean(r):.3f} ms  (n={len(r)})")
        finally:
            stop.set()
            child.join(10)
            if child.is_alive():
                child.terminate()


if __name__ == "__main__":
    main()

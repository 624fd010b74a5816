"""Edge-server throughput and CPU per feature message, beside a bare subscriber's in the same run.

    python bench/bench_server.py [--devices 4,16,64,256] [--publishers 2] [--seconds 5]
                                 [--rate 0] [--repeat 1] [--out FILE.json] [--plot FILE.png]

For each K, two sinks in turn behind the real ``edge-emu router``, fed by the same
``--publishers`` publisher processes (pre-encoded ``features`` envelopes of K emulated devices on
every key ``device/<k>/features``, each publisher a disjoint set of frame ids with all K views of
each of its frames, congestion control BLOCK as the devices use, so "as fast as possible"
(``--rate 0``) measures what the sink drains; ``--rate R`` paces them at R messages/s in total):

* ``server``: the real ``edge-emu server`` process (a fresh checkpoint with K devices and
  untrained heads; its frame clock puts the publishers' frames inside its window), which
  decodes every frame and publishes one prediction per frame;
* ``bare``: a process with one Zenoh subscriber on the same keys whose Python callback only
  takes the payload's bytes and counts: the ceiling of a Python Zenoh receiver on this machine.

Measured over the steady part of each run (the first second and the tail excluded): messages
taken (the server's ``views`` counter from its status messages; the bare sink's count), and
/proc/<pid>/stat (user+system CPU of all the sink's threads). Per run: ``messages_per_s``,
``cpu_us_per_message``, ``cpu_util`` (CPU seconds per wall second), ``sent``, ``received``,
``lost``. Per K in ``summary``: the server's ``messages_per_s`` and ``cpu_us_per_message``,
``bare_messages_per_s``, ``bare_cpu_us_per_message`` and ``throughput_vs_bare`` (the ratio).

Loopback only, multicast scouting off; every run bounded by ``--seconds`` (+ start-up).
"""

from __future__ import annotations

import multiprocessing as mp
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import (  # noqa: E402
    Proc, bench_parser, child_env, cli, machine_after, machine_before, make_checkpoint,
    proc_cpu_seconds, spread, start_router, write_result,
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


def bare_sink(ep: str, system: str, count, stop) -> None:
    """The ceiling: one subscriber on every device's features that takes the bytes and counts."""
    from edge_emulator.transport import KeySpace, ZenohConfig, open_session

    def on(sample) -> None:
        sample.payload.to_bytes()
        count.value += 1  # one writer: zenoh runs one subscriber's callbacks one at a time

    with open_session(ZenohConfig(connect=[ep])) as s:
        sub = s.declare_subscriber(KeySpace(system).features_all(), on)
        stop.wait(600)
        sub.undeclare()


class Sink:
    """The process under test and how to read how many messages it has taken so far."""

    def __init__(self, kind: str, K: int, ep: str, ck: Path, log_dir: Path, ctx) -> None:
        self.kind, self.samples, self.lock = kind, [], threading.Lock()
        self.extra: dict = {}
        if kind == "server":
            # the shared frame clock puts frame FRAME_BASE at the present (frame ids are checked against it)
            t0 = time.time() - FRAME_BASE / CLOCK_FPS
            self.proc = Proc(f"server-K{K}", cli("server", "--checkpoint", str(ck), "--connect", ep,
                                                 "--deadline-ms", "5000", "--fps", str(CLOCK_FPS), "--t0", repr(t0),
                                                 "--frame-window", "3600"), log_dir, child_env())
            self.pid = self.proc.pid
        else:
            self.count, self.stop = ctx.Value("q", 0, lock=False), ctx.Event()
            self.proc = ctx.Process(target=bare_sink, args=(ep, "default", self.count, self.stop), daemon=True)
            self.proc.start()
            self.pid = self.proc.pid

    def on_status(self, sample) -> None:
        """The server's status messages: its ``views`` counter, with its CPU at that moment."""
        from edge_emulator.transport import decode

        try:
            m = decode(sample.payload, "status")
        except Exception:  # noqa: BLE001
            return
        if m["role"] != "server":
            return
        try:
            cpu = proc_cpu_seconds(self.pid)
        except OSError:
            return
        c = m.get("counters") or {}
        with self.lock:
            self.samples.append((time.monotonic(), cpu, int(c.get("views", 0))))
            self.extra = {"counters": c, "rejected": m.get("rejected") or {}}

    def poll(self) -> None:
        """The bare sink: its count and CPU, read from here."""
        with self.lock:
            self.samples.append((time.monotonic(), proc_cpu_seconds(self.pid), int(self.count.value)))

    def taken(self) -> int:
        """Messages taken, refused or late so far (everything the sink is done with)."""
        with self.lock:
            n = self.samples[-1][2] if self.samples else 0
            c = self.extra.get("counters", {})
            return n + c.get("late_views", 0) + sum(self.extra.get("rejected", {}).values())

    def close(self) -> None:
        if self.kind == "server":
            self.proc.stop()
        else:
            self.stop.set()
            self.proc.join(10)
            if self.proc.is_alive():
                self.proc.terminate()


def one_run(kind: str, K: int, P: int, rate: float, seconds: float, work: Path, log_dir: Path) -> dict:
    from edge_emulator.config import SystemConfig
    from edge_emulator.transport import KeySpace, ZenohConfig, free_port, open_session

    from edge_emulator.checkpoint import read_config

    ck = make_checkpoint(work / f"ckpt-{K}", num_devices=K)
    a_out = SystemConfig.from_dict(read_config(ck)["system"]).a_out
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = start_router(port, log_dir)
    ctx = mp.get_context("spawn")
    sink = pubs = None
    try:
        sink = Sink(kind, K, ep, ck, log_dir, ctx)
        with open_session(ZenohConfig(connect=[ep])) as s:
            if kind == "server":
                s.declare_subscriber(KeySpace("default").status_all(), sink.on_status)
                end = time.monotonic() + 90
                while not sink.samples and time.monotonic() < end and sink.proc.alive():
                    time.sleep(0.1)
                if not sink.samples:
                    raise RuntimeError(f"server did not come up:\n{sink.proc.tail()}")
            ready, out, go, close_ok = ctx.Queue(), ctx.Queue(), ctx.Event(), ctx.Event()
            pubs = [ctx.Process(target=publisher, args=(ep, K, a_out, p, P, rate, seconds, "default", ready, go, out,
                                                        close_ok), daemon=True) for p in range(P)]
            for pr in pubs:
                pr.start()
            for _ in pubs:
                ready.get(timeout=60)
            go.set()
            t_go = time.monotonic()
            done: list = []
            while len(done) < P:
                if kind == "bare":
                    sink.poll()
                try:
                    done.append(out.get(timeout=0.25))
                except Exception:  # noqa: BLE001 - queue.Empty: keep sampling
                    if time.monotonic() > t_go + seconds + 60:
                        raise RuntimeError("publishers did not finish") from None
            t_stop = time.monotonic()
            sent = sum(r[1] for r in done)
            end = time.monotonic() + 30  # drain: until the sink has taken every message (bounded)
            while time.monotonic() < end and sink.taken() < sent:
                if kind == "bare":
                    sink.poll()
                time.sleep(0.25)
            close_ok.set()
            with sink.lock:
                ss = list(sink.samples)
        win = [x for x in ss if t_go + 1.0 <= x[0] <= t_stop - 0.25]
        if len(win) < 2:
            raise RuntimeError("too few samples in the measurement window")
        (t1, c1, v1), (t2, c2, v2) = win[0], win[-1]
        dt, dv, dc = t2 - t1, v2 - v1, c2 - c1
        received = ss[-1][2]
        counters, rejected = sink.extra.get("counters", {}), sink.extra.get("rejected", {})
        r = {"sink": kind, "devices": K, "publishers": P, "rate_target": rate or "max", "seconds": round(dt, 2),
             "messages_per_s": round(dv / dt), "cpu_us_per_message": round(dc / dv * 1e6, 2) if dv else None,
             "cpu_util": round(dc / dt, 2), "sent": sent, "received": received,
             "lost": sent - received - counters.get("late_views", 0) - sum(rejected.values())}
        if kind == "server":
            r.update(frames_per_s=round(dv / dt / K), server_counters=counters, server_rejected=rejected)
        return r
    finally:
        if pubs:
            for pr in pubs:
                pr.join(10)
                if pr.is_alive():
                    pr.terminate()
        if sink is not None:
            sink.close()
        router.stop()


def summarise(runs: list[dict]) -> dict:
    out = {}
    for K in sorted({r["devices"] for r in runs}):
        srv = [r for r in runs if r["devices"] == K and r["sink"] == "server"]
        bare = [r for r in runs if r["devices"] == K and r["sink"] == "bare"]
        m, b = spread([r["messages_per_s"] for r in srv]), spread([r["messages_per_s"] for r in bare])
        cpu = spread([r["cpu_us_per_message"] for r in srv if r["cpu_us_per_message"] is not None])
        bare_cpu = spread([r["cpu_us_per_message"] for r in bare if r["cpu_us_per_message"] is not None])
        out[K] = {"messages_per_s": m, "cpu_us_per_message": cpu,
                  "bare_messages_per_s": b, "bare_cpu_us_per_message": bare_cpu,
                  "throughput_vs_bare": round(m["median"] / b["median"], 3) if m["median"] and b["median"] else None,
                  "lost": [r["lost"] for r in srv]}
    return out


def plot(summary: dict, path: Path, info: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    Ks = sorted(summary)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.4))
    a1.plot(Ks, [summary[K]["messages_per_s"]["median"] for K in Ks], "o-", label="edge-emu server")
    a1.plot(Ks, [summary[K]["bare_messages_per_s"]["median"] for K in Ks], "s--", label="bare subscriber")
    a1.set(xscale="log", xlabel="devices K", ylabel="feature messages / s", title="throughput")
    a2.plot(Ks, [summary[K]["cpu_us_per_message"]["median"] for K in Ks], "o-", label="edge-emu server")
    a2.plot(Ks, [summary[K]["bare_cpu_us_per_message"]["median"] for K in Ks], "s--", label="bare subscriber")
    a2.axhline(15, color="grey", lw=0.8, ls=":", label="target 15 us")
    a2.set(xscale="log", xlabel="devices K", ylabel="CPU us / message", title="CPU per message", ylim=(0, None))
    for a in (a1, a2):
        a.set_xticks(Ks, [str(K) for K in Ks])
        a.legend(fontsize=8)
    fig.suptitle(f"{info['cores']} cores, load {info['loadavg_before'][0]:.2f} before", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = bench_parser(__doc__, repeat=1)
    ap.add_argument("--devices", default="4,16,64,256", help="emulated device counts K")
    ap.add_argument("--publishers", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rate", type=float, default=0.0, help="total feature messages/s (0: as fast as possible)")
    ap.add_argument("--sinks", default="server,bare", help="which sinks to measure")
    ap.add_argument("--plot", type=Path, help="PNG of messages/s and CPU per message against K")
    a = ap.parse_args()
    if not (1 <= a.publishers <= 16 and 0 < a.seconds <= 120 and 1 <= a.repeat <= 10):
        raise SystemExit("bounds: 1..16 publishers, 0..120 s, 1..10 repeats")
    info = machine_before()
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench-server-") as tmp:
        work = Path(tmp)
        for rep in range(a.repeat):
            for K in [int(x) for x in a.devices.split(",")]:
                for kind in a.sinks.split(","):
                    r = one_run(kind, K, a.publishers, a.rate, a.seconds, work, work / "logs")
                    r["repeat"] = rep
                    print(f"K={K:3d} {kind:6s} rep {rep}: {r['messages_per_s']:7d} msg/s  {r['cpu_us_per_message']} us "
                          f"CPU/msg  util {r['cpu_util']}  lost {r['lost']}", file=sys.stderr, flush=True)
                    runs.append(r)
    summary = summarise(runs)
    machine_after(info)
    if a.plot:
        plot(summary, a.plot, info)
    write_result(a.out, {"bench": "server", "args": vars(a) | {"out": str(a.out), "plot": str(a.plot)},
                         "machine": info, "summary": summary, "runs": runs})


if __name__ == "__main__":
    main()

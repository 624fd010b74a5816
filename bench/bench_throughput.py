"""Emulator throughput with K devices vs the same pipeline in one process (target (a)), measured.

    python bench/bench_throughput.py [--devices 4] [--backbone resnet18] [--seconds 10]
                                     [--repeat 3] [--out runs/bench/throughput.json]

Same checkpoint (``--backbone``, weights ``none``, untrained heads: speed does not depend on
the values), same replayed target stream (the built-in data, domain ``clutter``), same batch
(one view per device per frame, batch 1, as the devices run it), same code
(``DeviceCore.process`` and ``ServerCore``):

* **one process**: for each frame, load the scene once, then for k = 0..K-1 run device k's
  ``DeviceCore.process`` (E_SRE + E_CCE + its link + the envelope) and hand the envelopes to a
  ``ServerCore`` (align, decode).  Run with torch threads = 1 and = the number of cores; the
  faster of the two is the baseline ``T1`` (frames/s);
* **emulator**: ``edge-emu router``, ``edge-emu server`` and K ``edge-emu device`` processes
  (one torch thread each, as ``up`` starts them) over Zenoh on 127.0.0.1, the devices at
  ``--fps`` = 1.5 x T1 for ``--seconds`` s, so they run flat out; the result is the rate of
  *complete* frames the server decodes over the steady window (from its predictions).

``ratio`` = emulator / T1 (target >= 0.9).  Loopback only, bounded in time and frames.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import (  # noqa: E402
    Proc, bench_parser, child_env, cli, machine_after, machine_before, make_checkpoint, spread,
    start_router, write_result,
)



def one_process(ck: Path, data: Path, domain: str, threads: int, seconds: float, max_frames: int = 10_000) -> dict:
    import torch

    import edge_emulator.emulator.common  # noqa: F401  (registers the extra schemas)
    from edge_emulator.checkpoint import load_checkpoint
    from edge_emulator.data import MultiDomainImageFolder
    from edge_emulator.device.core import DeviceCore
    from edge_emulator.emulator.stream import TargetStream
    from edge_emulator.server.core import ServerCore
    from edge_emulator.transport import RejectCounter, encode

    torch.set_num_threads(threads)
    key = b"k" * 32
    system, meta = load_checkpoint(ck, with_extractor=True)
    K = system.cfg.num_devices
    stream = TargetStream(MultiDomainImageFolder(data), domain, num_views=K, image_size=system.cfg.image_size,
                          view_size=system.cfg.view_size)
    rejects = RejectCounter()
    devices = [DeviceCore(system, k, key=key, rejects=rejects, offer_every=0) for k in range(K)]
    server = ServerCore(system.cfg, system.decoder.state_dict(), key=key, rejects=rejects, deadline_s=5.0)
    n = complete = 0
    t0 = time.perf_counter()
    warm_end = None
    n_warm = c_warm = 0
    while n < max_frames:
        views, label = stream.views(n)
        t_cap = time.time()
        for k in range(K):
            feat, _ = devices[k].process(n, views[k], label, t_cap)
            server.on_features(feat, k)
        for p in server.decode(server.collect(timeout=0)):
            encode("prediction", **p)
            complete += int(p["complete"])
        n += 1
        el = time.perf_counter() - t0
        if warm_end is None and (el >= 1.0 or n >= 2):  # the first frames warm up (allocations, caches)
            warm_end, n_warm, c_warm = time.perf_counter(), n, complete
        if el >= seconds + 1.0:
            break
    dt = time.perf_counter() - warm_end
    return {"threads": threads, "frames": n - n_warm, "seconds": round(dt, 2),
            "fps": round((complete - c_warm) / dt, 2), "rejected": rejects.total}


def emulator(ck: Path, data: Path, domain: str, K: int, fps: float, seconds: float, work: Path) -> dict:
    from edge_emulator.transport import KeySpace, ZenohConfig, decode, free_port, open_session

    log_dir = work / "logs"
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = start_router(port, log_dir)
    procs: list[Proc] = []
    preds: list[tuple[float, bool]] = []
    lock = threading.Lock()
    try:
        with open_session(ZenohConfig(connect=[ep])) as s:
            def on_pred(sample):
                m = decode(sample.payload, "prediction")
                with lock:
                    preds.append((time.monotonic(), bool(m["complete"])))

            s.declare_subscriber(KeySpace("default").predictions(), on_pred)
            env = child_env()
            procs.append(Proc("server", cli("server", "--checkpoint", str(ck), "--connect", ep, "--deadline-ms", "2000",
                                            "--stats", str(work / "server.json")), log_dir, env))
            t0 = str(int(time.time()))
            for k in range(K):
                procs.append(Proc(f"device-{k}", cli(
                    "device", "--checkpoint", str(ck), "--index", str(k), "--connect", ep, "--data", str(data),
                    "--domain", domain, "--fps", f"{fps:g}", "--t0", t0, "--offer-every", "0",
                    "--duration", f"{seconds:g}", "--wait-peers", "120", "--stats", str(work / f"device-{k}.json")),
                    log_dir, env))
            devs = procs[1:]
            end = time.monotonic() + seconds + 240
            while any(p.alive() for p in devs) and time.monotonic() < end:
                for p in devs:
                    if p.p.poll() not in (None, 0):
                        raise RuntimeError(f"{p.name} failed:\n{p.tail()}")
                time.sleep(0.2)
            time.sleep(2.5)  # the deadline of the last frames
        with lock:
            ps = list(preds)
        sent = [json.loads((work / f"device-{k}.json").read_text()) for k in range(K)]
        if len(ps) < 10:
            raise RuntimeError(f"the emulator decoded {len(ps)} frames:\n" + "\n".join(p.tail(5) for p in procs))
        t_first, t_last = ps[0][0], ps[-1][0]
        win = [c for t, c in ps if t_first + 1.0 <= t <= t_last]
        dt = t_last - (t_first + 1.0)
        return {"devices": K, "fps_requested": round(fps, 2), "seconds": round(dt, 2), "frames_decoded": len(ps),
                "incomplete": sum(1 for _, c in ps if not c), "fps": round(sum(win) / dt, 2),
                "frames_sent": [d["frames_sent"] for d in sent], "skipped": [d["skipped"] for d in sent]}
    finally:
        for p in procs:
            p.stop()
        router.stop()


def main() -> None:
    ap = bench_parser(__doc__, repeat=3)
    ap.add_argument("--devices", type=int, default=4)
    ap.add_argument("--backbone", default="resnet18")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--load", type=float, default=1.5,
                    help="devices run at LOAD x the one-process rate (above 1: flat out, if the emulator can)")
    ap.add_argument("--threads", default="1,cores", help="torch threads of the one-process baseline runs")
    a = ap.parse_args()
    if not (1 <= a.devices <= 16 and 0 < a.seconds <= 120 and 1 <= a.repeat <= 10):
        raise SystemExit("bounds: 1..16 devices, <= 120 s, <= 10 repeats")
    from edge_emulator.data import generate_builtin

    info = machine_before()
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench-throughput-") as tmp:
        work = Path(tmp)
        os.environ["EDGE_EMU_CACHE"] = str(work / "cache")
        data = generate_builtin(work / "data", per_class=8, seed=0)
        ck = make_checkpoint(work / "ckpt", num_devices=a.devices, backbone=a.backbone, data=data)
        for rep in range(a.repeat):
            threads = sorted({(os.cpu_count() or 1) if t == "cores" else int(t) for t in a.threads.split(",")})
            base = [one_process(ck, data, "clutter", t, a.seconds) for t in threads]
            t1 = max(b["fps"] for b in base)
            (work / f"emu{rep}").mkdir()
            emu = emulator(ck, data, "clutter", a.devices, a.load * t1, a.seconds, work / f"emu{rep}")
            # the devices kept up with the requested rate: the emulator was not saturated, the
            # ratio is a lower bound
            emu["saturated"] = emu["fps"] < 0.97 * emu["fps_requested"]
            r = {"repeat": rep, "one_process": base, "T1": t1, "emulator": emu, "ratio": round(emu["fps"] / t1, 3),
                 "ratio_is_lower_bound": not emu["saturated"]}
            desc = ", ".join(f"{b['threads']} thr {b['fps']}" for b in base)
            print(f"rep {rep}: one process {desc} fps; "
                  f"emulator {emu['fps']} fps ({emu['incomplete']} incomplete, skipped {emu['skipped']}); "
                  f"ratio {r['ratio']}", file=sys.stderr, flush=True)
            runs.append(r)
    machine_after(info)
    summary = {"ratio": spread([r["ratio"] for r in runs]), "T1_fps": spread([r["T1"] for r in runs]),
               "emulator_fps": spread([r["emulator"]["fps"] for r in runs])}
    write_result(a.out, {"bench": "throughput", "args": vars(a) | {"out": str(a.out)}, "machine": info,
                         "summary": summary, "runs": runs})


if __name__ == "__main__":
    main()

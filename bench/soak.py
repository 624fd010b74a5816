"""Soak: ``edge-emu up`` at full rate for N minutes; resident memory and queue sizes over time
(target (e): RSS growth <= 5 %, every queue bounded), measured.

    python bench/soak.py --minutes 10 [--fps 5] [--devices 4] [--sample-s 5] [--out runs/bench/soak.json]

Starts ``edge-emu up`` (router, server, adaptation service, K devices: separate processes on
127.0.0.1) with a fresh untrained-heads checkpoint (resnet18, weights ``none``) on a small
built-in dataset, ``--fps`` frames/s per device for ``--minutes`` (``--fps 5`` is about the
most this 2-core machine sustains with 4 resnet18 devices, see docs/benchmarks.md), one short
adaptation early on (``--adapt-after 30``) so the run also covers a redeploy and then the
steady state. Every ``--sample-s`` seconds it records, from /proc, the RSS of ``up`` and of
every process it started, and from the processes' status messages (a read-only Zenoh
session on the same router) the server's open-frame count and the counters.

RSS growth of each process = (last sample - reference) / reference, the reference being the
first sample after the warm-up (``--warmup-s``, default 60 s, and at least 30 s after the
redeploy): start-up allocations (imports, models, first batches) are not growth. The slope
(MiB per 10 min) is reported too. Bounded: ``up`` is killed after minutes*60 + 300 s.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import (  # noqa: E402
    StatusWatch, bench_parser, child_env, cli, machine_after, machine_before, make_checkpoint,
    proc_cmdline, proc_cpu_seconds, proc_descendants, proc_rss_bytes, write_result,
)


def role_of(pid: int) -> str | None:
    argv = proc_cmdline(pid)
    if "edge_emulator.cli" not in argv:
        return None
    i = argv.index("edge_emulator.cli")
    role = argv[i + 1] if len(argv) > i + 1 else "?"
    if role == "device" and "--index" in argv:
        role = f"device-{argv[argv.index('--index') + 1]}"
    return role


def slope_mib_per_10min(samples: list[tuple[float, int]]) -> float | None:
    if len(samples) < 3:
        return None
    ts = [t for t, _ in samples]
    ys = [r / 2**20 for _, r in samples]
    mt, my = sum(ts) / len(ts), sum(ys) / len(ys)
    den = sum((t - mt) ** 2 for t in ts)
    return round(sum((t - mt) * (y - my) for t, y in zip(ts, ys)) / den * 600, 2) if den else None


def main() -> None:
    ap = bench_parser(__doc__)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--fps", type=float, default=5.0)
    ap.add_argument("--devices", type=int, default=4)
    ap.add_argument("--sample-s", type=float, default=5.0)
    ap.add_argument("--warmup-s", type=float, default=60.0)
    a = ap.parse_args()
    if not (0 < a.minutes <= 120 and 0 < a.fps <= 100 and 1 <= a.devices <= 16 and 0.5 <= a.sample_s <= 60):
        raise SystemExit("bounds: <= 120 minutes, fps <= 100, 1..16 devices, sample 0.5..60 s")
    from edge_emulator.data import generate_builtin
    from edge_emulator.transport import ZenohConfig, free_port, open_session

    info = machine_before()
    duration = a.minutes * 60
    with tempfile.TemporaryDirectory(prefix="soak-") as tmp:
        work = Path(tmp)
        env = child_env(EDGE_EMU_CACHE=str(work / "cache"))
        os.environ["EDGE_EMU_CACHE"] = env["EDGE_EMU_CACHE"]
        data = generate_builtin(work / "data", per_class=8, seed=0)
        ck = make_checkpoint(work / "ckpt", num_devices=a.devices, backbone="resnet18", data=data)
        port = free_port()
        cmd = cli("up", "--devices", str(a.devices), "--checkpoint", str(ck), "--data", str(data), "--fps", f"{a.fps:g}",
                  "--duration", f"{duration:g}", "--adapt-after", "30", "--adapt-epochs", "2", "--finetune-epochs", "1",
                  "--port", str(port), "--out", str(work / "run"), "--no-live")
        log = open(work / "up.log", "w")
        up = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
                              cwd=Path(__file__).resolve().parents[1])
        log.close()
        rss: dict[str, list[tuple[float, int]]] = {}
        cpu: dict[str, float] = {}
        server_open: list[tuple[float, int]] = []
        redeploy_t = None
        t_stream = None
        hard_end = time.monotonic() + duration + 300
        session = None
        rc = None
        try:
            while up.poll() is None and time.monotonic() < hard_end:
                now = time.monotonic()
                if session is None:
                    try:
                        session = open_session(ZenohConfig(connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_ms=500))
                        watch = StatusWatch(session)
                    except Exception:  # noqa: BLE001 - router not up yet
                        session = None
                procs = {"up": up.pid}
                for pid in proc_descendants(up.pid):
                    r = role_of(pid)
                    if r:
                        procs[r] = pid
                for role, pid in procs.items():
                    try:
                        rss.setdefault(role, []).append((now, proc_rss_bytes(pid)))
                        cpu[role] = proc_cpu_seconds(pid)
                    except OSError:
                        pass
                if session is not None:
                    st = watch.get("server")
                    if st:
                        server_open.append((now, int((st.get("counters") or {}).get("open", 0))))
                        if t_stream is None and (st.get("counters") or {}).get("decoded", 0) > 0:
                            t_stream = now
                    ad = watch.get("adapter")
                    if redeploy_t is None and ad and ad.get("state") == "committed":
                        redeploy_t = now
                time.sleep(a.sample_s)
            if up.poll() is None:
                up.send_signal(signal.SIGTERM)
            rc = up.wait(120)
        finally:
            if up.poll() is None:
                os.killpg(up.pid, signal.SIGKILL)
                up.wait(10)
            if session is not None:
                session.close()
        report_path = work / "run" / "report.json"
        report = json.loads(report_path.read_text()) if report_path.is_file() else None
        up_tail = (work / "up.log").read_text(errors="replace")[-3000:]
    t_ref = max((t_stream or 0) + a.warmup_s, (redeploy_t or 0) + 30.0)
    per = {}
    for role, xs in sorted(rss.items()):
        after = [(t, r) for t, r in xs if t >= t_ref]
        if len(after) < 2:
            per[role] = {"samples": len(xs), "note": "too few samples after warm-up"}
            continue
        ref, last, peak = after[0][1], after[-1][1], max(r for _, r in after)
        per[role] = {"rss_ref_mib": round(ref / 2**20, 1), "rss_last_mib": round(last / 2**20, 1),
                     "rss_peak_mib": round(peak / 2**20, 1), "growth_pct": round((last - ref) / ref * 100, 2),
                     "peak_growth_pct": round((peak - ref) / ref * 100, 2),
                     "slope_mib_per_10min": slope_mib_per_10min(after), "cpu_s": round(cpu.get(role, 0.0), 1)}
    opens = [o for _, o in server_open]
    result = {"bench": "soak", "args": vars(a) | {"out": str(a.out)}, "machine": info, "up_exit": rc,
              "rss": per, "max_growth_pct": max((p.get("growth_pct", 0) for p in per.values()), default=None),
              "server_open_frames": {"max": max(opens) if opens else None,
                                     "last": opens[-1] if opens else None, "samples": len(opens)},
              "report": {k: report.get(k) for k in ("frames_sent", "frames_decoded", "frames_incomplete", "frames_lost",
                                                     "mismatched_version_frames", "frames_skipped", "redeploy_seconds",
                                                     "throughput_fps", "latency_ms_p50", "latency_ms_p99",
                                                     "transport_ms_p50", "transport_ms_p99", "rejected_messages",
                                                     "crashed", "stream_seconds")} if report else None}
    if report is None:
        result["up_log_tail"] = up_tail
    machine_after(info)
    write_result(a.out, result)


if __name__ == "__main__":
    main()

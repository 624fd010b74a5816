"""Live redeploy latency, lost and mismatched frames (target (d)), measured.

    python bench/bench_redeploy.py [--repeat 3] [--fps 4] [--devices 4] [--replay] [--checkpoint DIR]
                                   [--out FILE.json]

Runs ``edge-emu up --devices K`` (router, server, adaptation service, K devices, all separate
processes on 127.0.0.1; with ``--replay`` the K devices are replayed, 32 per process)
``--repeat`` times, each until 8 s after its redeploy, with a short
adaptation (``--adapt-after 30``, 2 + 1 epochs: the redeploy, not DASEIN, is measured here).
Without ``--checkpoint`` it uses a fresh checkpoint with untrained heads (resnet18, weights
``none``) on a small built-in dataset, which exercises exactly the same rollout.

From each run's report and the adaptation service's rollout record:

* ``redeploy_seconds``: end of adaptation (``trained_at``) -> the last party switched to the new
  version (``switched_at``, the max over the server and every device), the target's quantity;
* its phases: ``publish`` (trained -> bundles published), ``ack`` (published -> every party has
  verified and staged its bundle, i.e. the commit is sent), ``switch`` (commit -> last party
  switched at the committed frame);
* ``frames_lost`` and ``mismatched_version_frames`` (both must be 0).

Bounded: each ``up`` has ``--duration 150`` and is killed after 400 s.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import (  # noqa: E402
    bench_parser, child_env, cli, machine_after, machine_before, make_checkpoint, spread,
    write_result,
)



def one_run(ck: Path, data: Path, fps: float, out: Path, K: int = 4, replay: bool = False) -> dict:
    cmd = cli("up", "--devices", str(K), "--checkpoint", str(ck), "--data", str(data), "--fps", f"{fps:g}",
              "--duration", "150", "--adapt-after", "30", "--after-redeploy", "8", "--adapt-epochs", "2",
              "--finetune-epochs", "1", "--out", str(out), "--no-live", *(["--replay"] if replay else []))
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=400, env=child_env(), cwd=Path(__file__).resolve().parents[1])
    if r.returncode != 0:
        raise RuntimeError(f"up failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    rep = json.loads((out / "report.json").read_text())
    rollouts = json.loads((out / "stats" / "adapter.json").read_text())["rollouts"]
    ro = rollouts[max(rollouts, key=int)] if rollouts else {}
    phases = {}
    if ro:
        phases = {"publish_s": round(ro["published_at"] - ro["trained_at"], 3),
                  "ack_s": round(ro["committed_at"] - ro["published_at"], 3),
                  "switch_s": round(ro["switched_at"] - ro["committed_at"], 3)}
    return {"redeploy_seconds": rep["redeploy_seconds"], **phases, "frames_lost": rep["frames_lost"],
            "mismatched_version_frames": rep["mismatched_version_frames"], "frames_decoded": rep["frames_decoded"],
            "frames_incomplete": rep["frames_incomplete"], "versions": [v["version"] for v in rep["versions"]],
            "switch_frame": ro.get("switch_frame"), "rejected": rep["rejected_messages"]["total"]}


def main() -> None:
    ap = bench_parser(__doc__, repeat=3)
    ap.add_argument("--fps", type=float, default=4.0)
    ap.add_argument("--devices", type=int, default=4)
    ap.add_argument("--replay", action="store_true", help="replayed devices (edge-emu device --replay)")
    ap.add_argument("--checkpoint", type=Path, help="a trained checkpoint (default: untrained heads)")
    ap.add_argument("--data", type=Path, help="its dataset (default: a small built-in one)")
    ap.add_argument("--keep", type=Path, help="copy each run's report, stats and logs here")
    a = ap.parse_args()
    if not (1 <= a.repeat <= 30 and 0 < a.fps <= 50 and 1 <= a.devices <= 256):
        raise SystemExit("bounds: 1..30 repeats, fps <= 50, 1..256 devices")
    from edge_emulator.data import generate_builtin

    info = machine_before()
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench-redeploy-") as tmp:
        work = Path(tmp)
        os.environ["EDGE_EMU_CACHE"] = str(work / "cache")
        data = a.data or generate_builtin(work / "data", per_class=8, seed=0)
        ck = a.checkpoint or make_checkpoint(work / "ckpt", num_devices=a.devices, backbone="resnet18", data=data)
        for rep in range(a.repeat):
            r = one_run(ck, data, a.fps, work / f"run{rep}", a.devices, a.replay)
            r["repeat"] = rep
            if a.keep:
                import shutil

                dst = a.keep / f"run{rep}"
                shutil.rmtree(dst, ignore_errors=True)
                shutil.copytree(work / f"run{rep}", dst, ignore=shutil.ignore_patterns("adapter-state", "source"))
            print(f"rep {rep}: redeploy {r['redeploy_seconds']:.3f} s (publish {r.get('publish_s')} ack "
                  f"{r.get('ack_s')} switch {r.get('switch_s')}), lost {r['frames_lost']}, "
                  f"mismatched {r['mismatched_version_frames']}", file=sys.stderr, flush=True)
            runs.append(r)
    machine_after(info)
    summary = {k: spread([r[k] for r in runs if r.get(k) is not None])
               for k in ("redeploy_seconds", "publish_s", "ack_s", "switch_s")}
    summary["frames_lost"] = [r["frames_lost"] for r in runs]
    summary["mismatched_version_frames"] = [r["mismatched_version_frames"] for r in runs]
    summary["within_1s"] = sum(1 for r in runs if r["redeploy_seconds"] is not None and r["redeploy_seconds"] <= 1.0)
    write_result(a.out, {"bench": "redeploy", "args": vars(a) | {"out": str(a.out)}, "machine": info,
                         "summary": summary, "runs": runs})


if __name__ == "__main__":
    main()

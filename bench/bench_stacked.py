"""Stacked training vs one model at a time: wall time per SGD step of the adaptation engine.

Trains M models of PACS shape (K = 4, a_in = 1280, CR 0.1, 7 classes; synthetic features, so no
dataset is needed) with the DASEIN step-1 loss for a fixed number of steps, once stacked (M models
in one pass) and once as M separate runs, and prints JSON: ms per step, ms per model-step, the
speed-up, the machine and its load before and after.

    python bench/bench_stacked.py --models 1,3,12 --steps 60 --batch-size 32 --out FILE.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import loadavg, machine, write_result  # noqa: E402


def _job(m: int, steps: int, batch: int, n: int = 2000):
    from edge_emulator.adapt import AdaptConfig, AdaptJob
    from edge_emulator.cache import FeatureSet
    from edge_emulator.config import SystemConfig

    g = torch.Generator().manual_seed(0)
    y = torch.arange(n) % 7
    x = (torch.randn(7, 4, 1280, generator=g)[y] + torch.randn(n, 4, 1280, generator=g)).relu()
    src = FeatureSet(x, y, "s", [str(i) for i in range(7)])
    tgt = FeatureSet(x.flip(0) * 0.8 + 0.1, y, "t", src.classes)
    sys_cfg = SystemConfig(num_classes=7, classes=src.classes, backbone="mobilenet_v2", weights="imagenet",
                           feature_dim=1280, cr=0.1, snr_db=5.0)
    epochs = max(1, steps // (n // batch))
    cfg = AdaptConfig(epochs=epochs, batch_size=batch, val_fraction=0.0, lambda_uda=0.5, steps_per_epoch="source")
    return AdaptJob("dasein-s1", sys_cfg, cfg, seeds=m), src, tgt, epochs * (n // batch)


def run(models: list[int], steps: int, batch: int, threads: int) -> dict:
    from edge_emulator.adapt import run_job

    torch.set_num_threads(threads)
    rows = []
    for m in models:
        job, src, tgt, n_steps = _job(m, steps, batch)
        t0 = time.perf_counter()
        run_job(job, src, tgt)
        stacked = time.perf_counter() - t0
        job1, *_ = _job(1, steps, batch)
        t0 = time.perf_counter()
        for i in range(m):
            job1.cfg.seed = i
            run_job(job1, src, tgt)
        single = time.perf_counter() - t0
        rows.append({"models": m, "steps": n_steps, "batch_size": batch,
                     "stacked_ms_per_step": 1e3 * stacked / n_steps,
                     "stacked_ms_per_model_step": 1e3 * stacked / n_steps / m,
                     "one_by_one_ms_per_model_step": 1e3 * single / n_steps / m,
                     "speedup": single / stacked})
        print(rows[-1], flush=True)
    return {"rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="1,3,12")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    before = loadavg()
    res = run([int(v) for v in a.models.split(",")], a.steps, a.batch_size, a.threads)
    res.update({"benchmark": "stacked", "machine": machine(), "load_before": before, "load_after": loadavg(),
                "threads": a.threads})
    write_result(a.out, res)


if __name__ == "__main__":
    main()

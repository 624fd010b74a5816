"""The adaptation service's round with one teacher and with an ensemble (issue 11), offline.

    python bench/teacher_ensemble.py --data PACS --checkpoint runs/scenario-drift/source \\
        --source photo --target art_painting --samples 80,320 --subsets 0,1 --ensembles 1,3 \\
        --fade 5,-15,5,5 --out runs/bench/teacher-ensemble.json

For each number of collected samples (a seeded random subset of the target domain's cached
backbone features: what the devices would have offered) and each ``--teacher-ensemble`` size, it
runs what the service runs: a round (``adapter.dasein.adapt_system``: step 1 + step 2 at the source
SNR), then a channel round (``kd_system`` from that round's teacher at ``--fade``), one thread,
service settings (batch 16, seed 0). Training reads no label; the accuracies on the whole target
domain (3 noise draws) are for this report only. Prints a table and writes JSON.

``--candidates`` instead lists every step-1 candidate the service's job trains (the default grid
lambda_uda 0, 0.1, 0.5, 1; 3 seeds; ``--batch-size``): its IM score, whether IM picked it, and its
accuracy at the source SNR (why the ensemble exists: docs/adapter.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import cached_domains  # noqa: E402
from edge_emulator.adapt.job import accuracy_draws  # noqa: E402
from edge_emulator.adapter.dasein import adapt_system, kd_system  # noqa: E402
from edge_emulator.config import DEFAULT_VIEW_DROPOUT, SERVICE_BATCH_SIZE, parse_snr  # noqa: E402


def ints(text: str) -> list[int]:
    return [int(t) for t in text.split(",") if t.strip()]


def one(system, src, tgt, n: int, subset: int, ens: int, fade: list[float]) -> dict:
    order = np.random.default_rng([subset, 7411]).permutation(len(tgt))
    x = tgt.x[torch.from_numpy(order[:n])]
    src_snr = list(system.cfg.snr_db)
    t0 = time.perf_counter()
    s1, h1 = adapt_system(system, src, x, snr_target=src_snr, keep_teacher=True, batch_size=SERVICE_BATCH_SIZE,
                          seed=0, ensemble=ens)
    t_round = time.perf_counter() - t0
    s2, h2 = kd_system(h1["teacher"], src, x, snr_target=fade, batch_size=SERVICE_BATCH_SIZE, seed=0)
    return {"samples": n, "subset": subset, "ensemble": ens, "teachers": len(h1["teacher"]),
            "round_accuracy": 100 * accuracy_draws(s1, tgt, src_snr, 0, 3)[0],
            "kd_accuracy": 100 * accuracy_draws(s2, tgt, fade, 0, 3)[0],
            "round_s": t_round, "kd_s": h2["seconds"]}


def candidates(system, src, tgt, n: int, subset: int, batch: int, seeds: int = 3) -> list[dict]:
    """The service's step-1 job on ``n`` samples (the default grid, IM, ``seeds`` seeds): per
    candidate its IM score, whether IM chose it, and its accuracy at the source SNR."""
    from edge_emulator.adapt import AdaptJob, run_job
    from edge_emulator.adapt.config import DEFAULT_PRESET, AdaptConfig
    from edge_emulator.adapt.job import DEFAULT_GRID
    from edge_emulator.adapt.select import parse_grid
    from edge_emulator.adapter.dasein import _target_set

    order = np.random.default_rng([subset, 7411]).permutation(len(tgt))
    x = tgt.x[torch.from_numpy(order[:n])]
    cfg = AdaptConfig.from_preset(DEFAULT_PRESET, batch_size=batch, seed=0)
    cfg.val_fraction = 0.0
    job = AdaptJob("dasein-s1", system.cfg, cfg, seeds=seeds, snr_target=list(system.cfg.snr_db), select="im",
                   grid=parse_grid(DEFAULT_GRID))
    res = run_job(job, src, _target_set(x, list(system.cfg.classes)))
    return [{"samples": n, "subset": subset, "batch": batch, "seed": c.seed, "lambda_uda": c.cfg.lambda_uda,
             "im": c.scores.get("im"), "chosen": c.chosen,
             "accuracy": 100 * accuracy_draws(c.system, tgt, list(system.cfg.snr_db), 0, 3)[0]}
            for c in res.candidates]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--checkpoint", required=True, type=Path)
    ap.add_argument("--source", default="photo")
    ap.add_argument("--target", default="art_painting")
    ap.add_argument("--samples", default="80,320", type=ints)
    ap.add_argument("--subsets", default="0,1", type=ints)
    ap.add_argument("--ensembles", default="1,3", type=ints)
    ap.add_argument("--fade", default="5,-15,5,5")
    ap.add_argument("--batch-size", type=int, default=SERVICE_BATCH_SIZE, help="(--candidates) n_b of step 1")
    ap.add_argument("--candidates", action="store_true",
                    help="Instead: every step-1 candidate of 3 seeds, its IM score, IM's pick, its accuracy")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(1)
    system, fs = cached_domains(a.checkpoint, a.data, [a.source, a.target])
    system.set_view_dropout(DEFAULT_VIEW_DROPOUT)  # the service trains every round with it
    fade = parse_snr(a.fade, system.cfg.num_devices)
    rows = []
    if a.candidates:
        print(f"{'samples':>7} {'subset':>6} {'batch':>5} {'seed':>4} {'lambda':>6} {'IM':>7} {'chosen':>6} {'acc %':>6}")
        for n in a.samples:
            for subset in a.subsets:
                for r in candidates(system, fs[a.source], fs[a.target], n, subset, a.batch_size):
                    rows.append(r)
                    print(f"{n:>7} {subset:>6} {a.batch_size:>5} {r['seed']:>4} {r['lambda_uda']:>6g} {r['im']:>7.4f} "
                          f"{'yes' if r['chosen'] else '':>6} {r['accuracy']:>6.2f}", flush=True)
    else:
        print(f"{'samples':>7} {'subset':>6} {'N':>2} {'round %':>8} {'KD %':>6} {'round s':>8} {'KD s':>5}")
        for n in a.samples:
            for subset in a.subsets:
                for ens in a.ensembles:
                    r = one(system, fs[a.source], fs[a.target], n, subset, ens, fade)
                    rows.append(r)
                    print(f"{n:>7} {subset:>6} {ens:>2} {r['round_accuracy']:>8.2f} {r['kd_accuracy']:>6.2f} "
                          f"{r['round_s']:>8.1f} {r['kd_s']:>5.1f}", flush=True)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(a).items()}, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()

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
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(1)
    system, fs = cached_domains(a.checkpoint, a.data, [a.source, a.target])
    system.set_view_dropout(DEFAULT_VIEW_DROPOUT)  # the service trains every round with it
    fade = parse_snr(a.fade, system.cfg.num_devices)
    rows = []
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

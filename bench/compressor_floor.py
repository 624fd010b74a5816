"""The analog table's CPU floor: the compressors' products and SGD update per model-step, and over the table.

Times, on one thread, the two operations every training step of every method does on the
compressors of M stacked models (K = 4, a_in = 1280, a_out = 128, PACS shapes): the forward
product ``baddbmm`` and the weight-gradient product ``bmm``, plus the fused SGD update (momentum
0.9, weight decay 5e-4) of those weights. Then multiplies by the analog table's model-steps
(12 tasks x 3 seeds; docs/benchmarks.md counts them) and prints JSON: the lower bound on the
table's time that these two operations alone set, before the decoder, losses, noise and gathers.

    python bench/compressor_floor.py --out FILE.json
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import bench_parser, machine_after, machine_before, write_result  # noqa: E402

K, A_IN, A_OUT = 4, 1280, 128
# the analog table's model-steps (docs/benchmarks.md "Where the table's time goes"), by batch per domain
MODEL_STEPS = {16: 1.01e6 + 0.51e6, 32: 0.42e6 + 0.07e6}  # paper unit + DANN; auto unit + step 2
SHAPES = ((6, 16), (3, 16), (12, 32))  # (models M, batch per domain): paper unit, DANN, auto unit


def _ms(fn, repeat: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return 1e3 * (time.perf_counter() - t0) / repeat


def measure(m: int, batch: int, repeat: int) -> dict:
    g, n = m * K, 2 * batch  # one product per model and device; source + target rows
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(g, n, A_IN, generator=gen)
    w = torch.nn.Parameter(torch.randn(g, A_IN, A_OUT, generator=gen) * 0.01)
    bias = torch.zeros(g, 1, A_OUT)
    dy = torch.randn(g, n, A_OUT, generator=gen)
    w.grad = torch.randn_like(w)
    opt = torch.optim.SGD([w], lr=0.01, momentum=0.9, weight_decay=5e-4, fused=True)
    with torch.no_grad():
        fwd = _ms(lambda: torch.baddbmm(bias, x, w), repeat)
        wgrad = _ms(lambda: torch.bmm(x.transpose(1, 2), dy), repeat)
    sgd = _ms(opt.step, repeat)
    gflop = 2 * g * n * A_IN * A_OUT / 1e9
    return {"models": m, "batch_size": batch, "forward_ms": fwd, "weight_grad_ms": wgrad, "sgd_ms": sgd,
            "forward_gflops": gflop / fwd * 1e3, "weight_grad_gflops": gflop / wgrad * 1e3,
            "products_ms_per_model_step": (fwd + wgrad) / m, "sgd_ms_per_model_step": sgd / m}


def main() -> None:
    ap = bench_parser(__doc__, repeat=30)
    args = ap.parse_args()
    torch.set_num_threads(1)
    info = machine_before()
    rows = [measure(m, b, args.repeat) for m, b in SHAPES]
    one_core_s = 0.0
    for batch, steps in MODEL_STEPS.items():
        mine = [r for r in rows if r["batch_size"] == batch]
        per_step = sum(r["products_ms_per_model_step"] + r["sgd_ms_per_model_step"] for r in mine) / len(mine)
        one_core_s += steps * per_step / 1e3
    write_result(args.out, {"benchmark": "compressor_floor", "threads": 1, "rows": rows,
                            "table_model_steps": MODEL_STEPS, "floor_one_core_s": one_core_s,
                            "floor_two_cores_min": one_core_s / 2 / 60, "machine": machine_after(info)})


if __name__ == "__main__":
    main()

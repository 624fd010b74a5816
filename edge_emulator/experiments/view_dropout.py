"""`edge-emu experiment view-dropout`: accuracy with views missing, trained with and without view dropout.

For each view-dropout rate ``p`` (``models/view_dropout.py``) source-only models (Test-d, the
``paper`` preset unless told: Table II, 10 % of the source held out) are trained for ``seeds``
seeds, stacked in one pass of the adaptation engine. Each is then evaluated at the source SNR
with ``n = 0, 1, ..., max_missing`` of its K views missing, the way the edge server decodes a
frame whose devices are dead: the received features of the missing devices are zeros
(``server/core.py``). The accuracy with ``n`` missing is the mean over **every** set of ``n``
devices (C(K, n) sets) and over ``eval_draws`` channel-noise draws; all sets of one draw share
its noise, so the comparison between sets is paired.

Reported on the held-out source split (its labels are source labels) and on the whole target
domain. Target labels are read only to score: no setting here is chosen from them. The loss
with ``n`` missing is ``acc(0) - acc(n)``; "halved" compares a rate's loss with that of
``p = 0`` (today's decoder).

Resumable: each rate is one unit of the result store (``OUT/results/``).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from ..config import ConfigError, write_json
from ..models.view_dropout import check_rate, drop_views, mask_of, missing_sets
from .common import ResultStore, command_line, load_domains, log_line, machine_info, mean_std, system_config
from .table import parse_tasks

SPLITS = ("source", "target")


@torch.no_grad()
def missing_view_accuracy(system, data, snr_db: Sequence[float], seed: int, draws: int,
                          max_missing: int) -> dict[int, float]:
    """``{n: accuracy}`` with ``n`` of K views zeroed, mean over every set of n devices and ``draws`` draws."""
    from ..adapt.job import logits_of

    k, a = system.cfg.num_devices, system.cfg.a_out
    if not 0 <= max_missing < k:
        raise ConfigError(f"--max-missing must be in [0, {k - 1}] for K = {k} devices, got {max_missing}")
    was = system.training
    system.eval()
    acc: dict[int, list[float]] = {n: [] for n in range(max_missing + 1)}
    for d in range(draws):
        _, z = logits_of(system, data.x, list(snr_db), seed + 7 * d, return_received=True)
        z = z.view(-1, k, a)
        for n in acc:
            for missing in missing_sets(k, n):
                pred = system.server_decode(drop_views(z, mask_of(missing, z.shape[0], k))).argmax(1)
                acc[n].append(float((pred == data.y).float().mean()))
    system.train(was)
    return {n: float(np.mean(v)) for n, v in acc.items()}


def _unit(rate: float, seeds: int, src, tgt, sys_cfg, cfg, max_missing: int) -> dict[str, Any]:
    """Train the seeds' Test-d models at view-dropout ``rate``; their missing-view accuracies."""
    from ..adapt import AdaptJob, run_job
    from ..adapt.job import EVAL_SEED

    sys_cfg.view_dropout = rate
    t0 = time.perf_counter()
    res = run_job(AdaptJob("test-d", sys_cfg, cfg, seeds=seeds), src, tgt)
    secs = time.perf_counter() - t0
    rows = []
    for c in res.candidates:
        held = src.subset(c.val)
        snr = list(sys_cfg.snr_db)
        acc_s = missing_view_accuracy(c.system, held, snr, c.seed + 515151, cfg.eval_draws, max_missing)
        acc_t = missing_view_accuracy(c.system, tgt, snr, c.seed + EVAL_SEED, cfg.eval_draws, max_missing)
        rows.append({"seed": c.seed, "rate": rate, "source": {str(n): v for n, v in acc_s.items()},
                     "target": {str(n): v for n, v in acc_t.items()}, "n_source_heldout": len(held),
                     "n_target": len(tgt)})
    return {"rate": rate, "rows": rows, "train_seconds": secs}


def summarise(units: list[dict], max_missing: int) -> dict[str, Any]:
    """Mean ± std over seeds of each rate's accuracy and loss per number of missing views; the loss ratios."""
    out: dict[str, Any] = {}
    for u in units:
        r = {}
        for split in SPLITS:
            acc = {n: [row[split][str(n)] for row in u["rows"]] for n in range(max_missing + 1)}
            r[split] = {str(n): dict(zip(("mean", "std"), mean_std(v))) for n, v in acc.items()}
            r[split + "_loss"] = {str(n): dict(zip(("mean", "std"), mean_std([a0 - an for a0, an in zip(acc[0], v)])))
                                  for n, v in acc.items() if n > 0}
        out[f"{u['rate']:g}"] = r
    base = out.get("0")
    if base is not None:
        for key, r in out.items():
            if key == "0":
                continue
            r["loss_ratio"] = {split: {n: _ratio(r[split + "_loss"][n]["mean"], base[split + "_loss"][n]["mean"])
                                       for n in base[split + "_loss"]} for split in SPLITS}
    return out


def _ratio(loss: float, base: float) -> float | None:
    return loss / base if base > 0 and math.isfinite(loss) else None


def markdown(summary: dict[str, Any], max_missing: int) -> str:
    head = "| view dropout p | split | " + " | ".join(f"{n} of K missing" for n in range(max_missing + 1))
    head += " | " + " | ".join(f"loss, {n} missing" for n in range(1, max_missing + 1)) + " |"
    lines = [head, "|" + "---|" * (2 + 2 * max_missing + 1)]
    for key, r in summary.items():
        for split in SPLITS:
            cells = [f"{100 * r[split][str(n)]['mean']:.2f} ± {100 * r[split][str(n)]['std']:.2f}"
                     for n in range(max_missing + 1)]
            for n in range(1, max_missing + 1):
                loss = r[split + "_loss"][str(n)]["mean"]
                ratio = (r.get("loss_ratio") or {}).get(split, {}).get(str(n))
                cells.append(f"{100 * loss:.2f}" + (f" (×{ratio:.2f})" if ratio is not None else ""))
            lines.append(f"| {key} | {split} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run_view_dropout(*, data, out: Path, task: str = "photo->art_painting", rates: Sequence[float] = (0.0, 0.25),
                     seeds: int = 3, cr: float = 0.1, snr: float = 5.0, max_missing: int = 2, preset: str = "paper",
                     overrides: dict | None = None, backbone: str = "mobilenet_v2", weights: str = "imagenet",
                     cache_dir=None, max_per_class=None, device: str = "cpu", num_devices: int = 4) -> dict:
    """The experiment of the module doc; writes ``OUT/view-dropout.json`` and ``.md``; returns the JSON."""
    from ..adapt.config import AdaptConfig

    rates = [check_rate(p) for p in rates]
    if not rates:
        raise ConfigError("--rates is empty")
    if not 0 <= max_missing < num_devices:
        raise ConfigError(f"--max-missing must be in [0, {num_devices - 1}], got {max_missing}")
    cfg = AdaptConfig.from_preset(preset, device=device, **(overrides or {}))
    if cfg.val_fraction <= 0:
        raise ConfigError("the view-dropout experiment reports a held-out source split: set --val-fraction > 0")
    out = Path(out)
    store = ResultStore(out)
    from ..pipeline import configure_torch, open_dataset

    configure_torch()  # EDGE_EMU_THREADS, as every experiment
    (src_d, tgt_d), = parse_tasks([task], open_dataset(data).domains)
    folder, sets, weights_id = load_domains(data, [src_d, tgt_d], backbone=backbone, weights=weights,
                                            cache_dir=cache_dir, max_per_class=max_per_class,
                                            num_devices=num_devices, device=device)
    src, tgt = sets[src_d], sets[tgt_d]
    units = []
    for p in rates:
        key = f"view-dropout/{src_d}->{tgt_d}/cr{cr:g}/snr{snr:g}/{preset}/e{cfg.epochs}/p{p:g}/seeds{seeds}"
        got = store.get(key)
        if got is None:
            log_line(out, f"training {seeds} Test-d model(s) with view dropout {p:g} on {src_d}")
            sys_cfg = system_config(list(folder.classes), backbone=backbone, weights=weights, cr=cr, channel="analog",
                                    bits=2, snr_db=snr, num_devices=num_devices)
            got = store.put(key, _unit(p, seeds, src, tgt, sys_cfg, cfg, max_missing))
            log_line(out, f"view dropout {p:g}: {got['train_seconds']:.0f} s")
        units.append(got)
    summary = summarise(units, max_missing)
    result = {"experiment": "view-dropout", "command": command_line(), "task": f"{src_d}->{tgt_d}",
              "rates": rates, "seeds": seeds, "cr": cr, "snr_db": snr, "num_devices": num_devices,
              "max_missing": max_missing, "preset": preset, "settings": cfg.to_dict(), "backbone": backbone,
              "weights": weights_id, "method": "test-d (source only)",
              "missing_value": "zeros, as the edge server decodes a frame without a view (server/core.py)",
              "averaged_over": "every set of n missing devices x eval_draws noise draws; mean ± std over seeds",
              "splits": {"source": f"held-out {src_d} split (val_fraction {cfg.val_fraction:g})",
                         "target": f"all of {tgt_d} (labels read only to score)"},
              "summary": summary, "units": units, "machine": machine_info()}
    write_json(out / "view-dropout.json", result)
    (out / "view-dropout.md").write_text(markdown(summary, max_missing))
    return result

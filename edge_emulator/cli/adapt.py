"""`edge-emu adapt`: adapt a system to an unlabeled target domain (and target SNR) with one method."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import typer

from ._app import app, console, friendly, note, print_table, setup_logging
from .options import Link
from .options import (DEFAULT_SNR_SOURCE, Adaptation, BitsOpt, Channel, ChannelOpt, CrOpt, Features, GridOpt, KDOpt,
                      Method, SelectOpt, SnrSourceOpt, SnrTargetOpt, VerboseOpt, ViewDropoutOpt, resolve_select,
                      takes)


def _load(data, source, target, *, backbone, weights, seed, cr, channel, bits, snr_s, num_devices, finetune,
          max_per_class, cache_dir, device, link=None):
    """(folder, source set, target set, SystemConfig, extractor, weights identity) for the job."""
    from ..config import SystemConfig
    from ..models.extractor import FEATURE_DIMS
    from ..pipeline import check_domain, configure_torch, domain_features, domain_views, make_extractor, open_dataset

    configure_torch()
    folder = open_dataset(data)
    check_domain(folder, source)
    check_domain(folder, target)
    sys_cfg = SystemConfig(num_classes=len(folder.classes), classes=list(folder.classes), num_devices=num_devices,
                           backbone=backbone, weights=weights, feature_dim=FEATURE_DIMS[backbone], cr=cr,
                           channel=channel, snr_db=snr_s, bits=bits, **(link or {}))
    ex = make_extractor(backbone, weights, seed=seed)
    if finetune:
        sys_cfg.feature_norm = False
        sets = domain_views(folder, [source, target], sys_cfg, max_per_class)
    else:
        sets = domain_features(folder, [source, target], ex, sys_cfg, cache_dir=cache_dir,
                               max_per_class=max_per_class, device=device)
    return folder, sets[source], sets[target], sys_cfg, ex


def _summary(rows: list[dict], key: str) -> tuple[float, float]:
    vals = np.asarray([r[key] for r in rows], dtype=np.float64)
    return float(vals.mean()), float(vals.std(ddof=1)) if len(vals) > 1 else 0.0


def _metrics(job, result, rows, *, source, target, data_root, weights_id, seconds) -> dict[str, Any]:
    from ..channels.link import link_record

    kept = [r for r in rows if r["chosen"]] or rows
    mean, std = _summary(kept, "target_accuracy")
    smean, sstd = _summary(kept, "source_accuracy")
    return {"method": job.method, "source": source, "target": target, "data": data_root,
            "system": job.system.to_dict(), "snr_db_source": list(job.system.snr_db), "snr_db_target": job.target_snr,
            "link": link_record(job.system),
            "weights": weights_id, "settings": job.cfg.to_dict(), "select": job.select, "grid": job.grid,
            "seeds": sorted({r["seed"] for r in rows}), "target_accuracy": mean, "target_accuracy_std": std,
            "target_accuracy_per_seed": [r["target_accuracy"] for r in kept], "source_accuracy": smean,
            "source_accuracy_std": sstd, "train_seconds": result.train_seconds, "wall_seconds": seconds,
            "reported": "last epoch; target labels used only to score; accuracy = mean over eval_draws noise draws",
            "candidates": rows}


@app.command()
@friendly
@takes(feat=Features, ad=Adaptation, link=Link)
def adapt(
    feat: Features,
    ad: Adaptation,
    link: Link,
    method: Method = typer.Option(Method.dasein, "--method", help="The adaptation method"),
    source: str = typer.Option(..., "--source", help="Labeled source domain"),
    target: str = typer.Option(..., "--target", help="Unlabeled target domain (labels only for reporting)"),
    out: Path = typer.Option(Path("runs/adapt"), "--out", help="Checkpoint + metrics.json directory"),
    snr_source: SnrSourceOpt = DEFAULT_SNR_SOURCE,
    snr_target: SnrTargetOpt = None,
    channel: ChannelOpt = Channel.analog,
    bits: BitsOpt = 2,
    cr: CrOpt = 0.1,
    select: SelectOpt = None,
    grid: GridOpt = None,
    kd_direction: KDOpt = None,
    seed: int = typer.Option(0, "--seed", help="First seed"),
    seeds: int = typer.Option(1, "--seeds", help="Number of seeds (mean and std reported)"),
    finetune_backbone: bool = typer.Option(False, "--finetune-backbone", help="Train E_SRE end to end on images (GPU job)"),
    view_dropout: ViewDropoutOpt = 0.0,
    verbose: VerboseOpt = False,
) -> None:
    """Adapt to an unlabeled target domain (default: --snr-target = --snr-source); write a checkpoint and
    metrics.json (last epoch, never the best)."""
    from ..adapt import AdaptJob, report, run_job
    from ..adapt.job import DEFAULT_GRID
    from ..adapt.select import parse_grid
    from ..checkpoint import save_checkpoint
    from ..config import ConfigError, SystemConfig, parse_snr, write_json
    from ..progress import progress_bar

    setup_logging(verbose)
    t0 = time.perf_counter()
    dasein = method in (Method.dasein, Method.dasein_s1)
    cfg = ad.config(device=feat.compute, seed=seed, kd_direction=kd_direction,
                    finetune_backbone=finetune_backbone or None)
    validator = resolve_select(select) if dasein else None
    if select not in (None, "none") and not dasein:
        raise ConfigError("--select chooses DASEIN's step-1 settings: use it with --method dasein or dasein-s1")
    g = parse_grid(grid if grid is not None else (DEFAULT_GRID if validator else None))
    if source == target:
        raise ConfigError(f"source and target are the same domain ({source!r})")
    # every option is checked before any work (the dataset and the features come after)
    AdaptJob(method, SystemConfig(num_classes=2, feature_dim=1, cr=cr, channel=channel, bits=bits,
                                  view_dropout=view_dropout), cfg,
             seeds=seeds, select=validator, grid=g).validate()
    k = 4
    snr_s = parse_snr(snr_source, k)
    snr_t = parse_snr(snr_target, k) if snr_target is not None else snr_s
    link_kw = link.overrides(channel)  # the link model (fading, CSI, ...) of training and evaluation alike
    weights = feat.resolve(say=note)
    folder, src, tgt, sys_cfg, ex = _load(feat.data, source, target, backbone=feat.backbone, weights=weights,
                                          seed=seed, cr=cr, channel=channel, bits=bits, snr_s=snr_s, num_devices=k,
                                          finetune=finetune_backbone, max_per_class=feat.max_per_class,
                                          cache_dir=feat.cache_dir, device=feat.compute, link=link_kw)
    sys_cfg.view_dropout = view_dropout  # every model the job trains drops views at this rate
    job = AdaptJob(method, sys_cfg, cfg, seeds=seeds, snr_target=snr_t, select=validator, grid=g)
    ctx = {"folder": folder, "source_domain": source, "target_domain": target, "max_per_class": feat.max_per_class,
           "cache_dir": feat.cache_dir, "extractor": ex if not finetune_backbone else None, "out": out}
    if finetune_backbone:
        ctx["extractor"] = ex.module
    epochs_total = sum(set(g.get("epochs", [cfg.epochs]))) + (cfg.e_f(channel) if method == "dasein" else 0)
    with progress_bar(f"{method} {source}->{target}", epochs_total) as bar:
        done = [0]

        def on_epoch(e, rows):
            done[0] += 1
            bar(done[0], info=f"{rows[0].get('stage', '')} loss {sum(r.get('loss', 0) for r in rows) / len(rows):.3f}")

        ctx["on_epoch"] = on_epoch
        result = run_job(job, src, tgt, context=ctx)
    rows = report(result, src, tgt)
    m = _metrics(job, result, rows, source=source, target=target, data_root=str(folder.root),
                 weights_id=ex.identity, seconds=time.perf_counter() - t0)
    save_checkpoint(out, result.system.cpu(), train_cfg=cfg, weights_identity=ex.identity, seed=seed,
                    extra={"method": method, "source": source, "target": target, "data": str(folder.root),
                           "max_per_class": feat.max_per_class})
    write_json(Path(out) / "metrics.json", m)
    _print(m, rows, method, source, target, channel, cr)
    console.print(f"wall time {m['wall_seconds']:.1f} s; checkpoint and metrics.json in {out}")


def _print(m, rows, method, source, target, channel, cr) -> None:
    table = [{"seed": r["seed"], "candidate": ",".join(f"{k}={v:g}" for k, v in r["params"].items()) or "-",
              "chosen": "yes" if r["chosen"] else "",
              "model": "step 1 + 2" if "step1_target_accuracy" in r else ("step 1" if m["method"] == "dasein" else "-"),
              "score": r["scores"].get(m["select"], float("nan"))
              if m["select"] else "", "target_accuracy": r["target_accuracy"], "source_accuracy": r["source_accuracy"]}
             for r in rows]
    snr_t = ",".join(f"{s:g}" for s in m["snr_db_target"])
    snr_s = ",".join(f"{s:g}" for s in m["snr_db_source"])
    print_table(f"{method} {source}->{target}, {channel}, CR {cr}, SNR {snr_s} -> {snr_t} dB", table)
    console.print(f"target accuracy {100 * m['target_accuracy']:.2f} % ± {100 * m['target_accuracy_std']:.2f} "
                  f"(seeds {m['seeds']}); source {100 * m['source_accuracy']:.2f} %")

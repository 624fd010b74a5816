"""Running a method: in memory (``run_adapt``, for the emulator's adaptation service) and as the
``edge-emu adapt`` job (``run_adapt_job``: dataset -> features -> seeds -> checkpoint + metrics.json).

Reporting protocol: the model of the **last** epoch is evaluated (never the best one); the target
labels are read only to compute the reported accuracy (and the optional per-epoch target
accuracy curve, which nothing reads back). Evaluation noise is drawn from a forked RNG so that
turning the curves on or off leaves training bit-identical.
"""

from __future__ import annotations

import copy
import math
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import nn

from ..checkpoint import save_checkpoint
from ..config import ConfigError, SystemConfig, parse_snr, write_json
from ..metrics import confusion_matrix
from ..models.extractor import FEATURE_DIMS
from ..training.loop import predict
from .config import AdaptConfig
from .data import unlabeled


def _methods() -> dict[str, Callable]:
    from . import METHODS

    return METHODS


def check_method(method: str) -> Callable:
    m = _methods()
    if method not in m:
        extra = " (sc-da is not available in this build)" if method == "sc-da" else ""
        raise ConfigError(f"unknown method {method!r}{extra}; choose one of {', '.join(m)}")
    return m[method]


def evaluate_logits(system: nn.Module, data, snr_db: Sequence[float] | None = None, seed: int = 0,
                    device: str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """(logits, labels) of ``system`` on ``data`` at ``snr_db``; noise from a forked, seeded RNG."""
    old = None
    if snr_db is not None:
        old = [float(v) for v in system.channel.snr_db.tolist()]
        system.set_snr(list(snr_db))
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return predict(system, data, device=device)
    finally:
        if old is not None:
            system.set_snr(old)


def make_target_evaluator(target, snr_db: Sequence[float] | None, seed: int, device: str = "cpu",
                          key: str = "target_accuracy") -> Callable[[nn.Module], dict]:
    """Per-epoch target accuracy for the curves (reporting only), at the deployment SNR."""
    def ev(system: nn.Module) -> dict:
        logits, y = evaluate_logits(system, target, snr_db, seed + 99991, device)
        return {key: float((logits.argmax(1) == y).float().mean())}

    return ev


def run_adapt(source, target, *, method: str = "dasein", system_cfg: SystemConfig | None = None,
              cfg: AdaptConfig | None = None, snr_source: float | Sequence[float] = 5.0,
              snr_target: float | Sequence[float] | None = None, cr: float = 0.1, channel: str = "analog",
              bits: int = 2, backbone: str = "mobilenet_v2", weights: str = "imagenet",
              extractor: nn.Module | None = None, context: dict | None = None,
              curves: bool = False, target_labels=None) -> tuple[nn.Module, dict[str, Any]]:
    """Adapt in memory: ``source`` a labeled FeatureSet (train split), ``target`` target features
    (labels are ignored). Returns the adapted system (at the target SNR, eval mode) and its history.

    The emulator's adaptation service calls ``run_adapt(source_cache, collected_target,
    snr_source=..., snr_target=...)`` with the default method ``dasein`` (step 1 + step 2, the
    backbone frozen). ``curves=True`` with ``target_labels`` (a labeled copy of the target)
    adds per-epoch target accuracy for reporting.
    """
    fn = check_method(method)
    cfg = copy.deepcopy(cfg) if cfg is not None else AdaptConfig()
    cfg.validate()
    if system_cfg is None:
        k = int(source.x.shape[1]) if hasattr(source, "x") else 4
        a_in = int(source.x.shape[2]) if hasattr(source, "x") else FEATURE_DIMS[backbone]
        classes = list(getattr(source, "classes", []))
        system_cfg = SystemConfig(num_classes=len(classes) or int(source.y.max()) + 1, classes=classes,
                                  num_devices=k, backbone=backbone, weights=weights, feature_dim=a_in, cr=cr,
                                  channel=channel, snr_db=parse_snr(snr_source, k) if not isinstance(snr_source, (int, float)) else snr_source,
                                  bits=bits)
    k = system_cfg.num_devices
    if snr_target is not None:
        cfg.snr_target = parse_snr(snr_target if not isinstance(snr_target, (int, float)) else float(snr_target), k)
    if cfg.snr_target is None:
        cfg.snr_target = list(system_cfg.snr_db)
    ctx = dict(context or {})
    if curves and target_labels is not None:
        ctx["evaluate_target"] = make_target_evaluator(target_labels, cfg.snr_target, cfg.seed, cfg.device)
    else:
        cfg.eval_every = 0 if not curves else cfg.eval_every
    system, history = fn(system_cfg, source, unlabeled(target), cfg, extractor=extractor, context=ctx)
    system.set_snr(cfg.snr_target)
    system.cfg.snr_db = list(cfg.snr_target)
    system.eval()
    return system, history


def _mean_std(values: list[float]) -> tuple[float, float]:
    a = np.asarray(values, dtype=np.float64)
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def run_adapt_job(*, method: str, data: str | None, source: str, target: str, out: Path,
                  snr_source: str | float | Sequence[float] = "5", snr_target: str | float | Sequence[float] | None = None,
                  channel: str = "analog", bits: int = 2, cr: float = 0.1, epochs: int = 100,
                  finetune_epochs: int | None = None, seed: int = 0, seeds: int = 1,
                  backbone: str = "mobilenet_v2", weights: str = "imagenet", finetune_backbone: bool = False,
                  max_per_class: int | None = None, kd_direction: str = "hinton", cache_dir: Path | None = None,
                  device: str = "cpu", num_devices: int = 4, batch_size: int = 16, curves: bool = True,
                  show_progress: bool | None = None, sets: dict | None = None, extractor=None,
                  save: bool = True, keep_predictions: bool = False, builtin_per_class: int = 60,
                  extra_cfg: dict | None = None) -> dict[str, Any]:
    """The `edge-emu adapt` job. ``sets`` (domain -> FeatureSet) skips loading (experiments reuse it)."""
    from ..pipeline import (build_system, check_domain, configure_torch, domain_features, domain_views,
                            make_extractor, open_dataset, split_source)
    from ..progress import progress_bar

    check_method(method)
    if seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {seeds}")
    acfg = AdaptConfig(epochs=epochs, batch_size=batch_size, seed=seed, device=device,
                       finetune_backbone=finetune_backbone, finetune_epochs=finetune_epochs,
                       kd_direction=kd_direction, eval_every=1 if curves else 0, **(extra_cfg or {}))
    acfg.validate()
    snr_s = parse_snr(snr_source, num_devices) if not isinstance(snr_source, (int, float)) else [float(snr_source)] * num_devices
    snr_t = snr_s if snr_target is None else (parse_snr(snr_target, num_devices) if not isinstance(snr_target, (int, float)) else [float(snr_target)] * num_devices)
    if source == target:
        raise ConfigError(f"source and target are the same domain ({source!r})")
    t_all = time.perf_counter()
    folder = None
    if sets is None:
        configure_torch()
        folder = open_dataset(data, per_class=builtin_per_class)
        check_domain(folder, source)
        check_domain(folder, target)
        SystemConfig(num_classes=len(folder.classes), num_devices=num_devices, backbone=backbone, weights=weights,
                     feature_dim=1, cr=cr, channel=channel, snr_db=snr_s, bits=bits)
        ex = make_extractor(backbone, weights, seed=seed)
        extractor = ex.module
        weights_id = ex.identity
        probe = build_system(folder, ex, backbone=backbone, weights=weights, cr=cr, channel=channel, snr_db=snr_s,
                             bits=bits, num_devices=num_devices)
        if finetune_backbone:
            sets = domain_views(folder, [source, target], probe.cfg, max_per_class)
        else:
            sets = domain_features(folder, [source, target], ex, probe.cfg, cache_dir=cache_dir,
                                   max_per_class=max_per_class, device=device, show_progress=show_progress)
        classes = list(folder.classes)
        data_root = str(folder.root)
    else:
        classes = list(sets[source].classes)
        weights_id = weights
        data_root = str(data)
    system_cfg = SystemConfig(num_classes=len(classes), classes=classes, num_devices=num_devices, backbone=backbone,
                              weights=weights, feature_dim=FEATURE_DIMS[backbone], cr=cr, channel=channel,
                              snr_db=snr_s, bits=bits)
    t_feat = time.perf_counter() - t_all
    src_all, tgt = sets[source], sets[target]
    per_seed = []
    first_system = None
    total_epochs = epochs + (acfg.e_f(channel) if method == "dasein" else 0)
    for i in range(seeds):
        s = seed + i
        cfg = copy.deepcopy(acfg)
        cfg.seed = s
        cfg.snr_target = list(snr_t)
        train, val = split_source(src_all, 0.1, s)
        ctx = {"folder": folder, "source_domain": source, "target_domain": target, "max_per_class": max_per_class,
               "cache_dir": cache_dir, "source_val": val}
        if curves:
            ctx["evaluate_target"] = make_target_evaluator(tgt, snr_t, s, device)
        t0 = time.perf_counter()
        with progress_bar(f"{method} {source}->{target} seed {s}", total_epochs, show_progress) as bar:
            done = [0]

            def on_epoch(e, row, done=done, bar=bar):
                done[0] += 1
                bar(done[0], info=f"loss {row.get('loss', float('nan')):.3f}"
                    + (f" tgt {row['target_accuracy']:.3f}" if "target_accuracy" in row else ""))

            ctx["on_epoch"] = on_epoch
            fn = check_method(method)
            system, history = fn(system_cfg, train, unlabeled(tgt), cfg, extractor=extractor, context=ctx)
        train_s = time.perf_counter() - t0
        system.set_snr(snr_t)
        system.cfg.snr_db = list(snr_t)
        system.eval()
        if history.get("target_logits") is not None:
            logits_t, y_t = history.pop("target_logits"), tgt.y
        else:
            logits_t, y_t = evaluate_logits(system, tgt, None, s + 424242, device)
        pred_t = logits_t.argmax(1)
        # source accuracy: held-out source split, at the source SNR (where the source model lives)
        src_eval = val if val is not None else train
        logits_s, y_s = evaluate_logits(system, src_eval, snr_s, s + 515151, device)
        row = {"seed": s, "target_accuracy": float((pred_t == y_t).float().mean()),
               "source_accuracy": float((logits_s.argmax(1) == y_s).float().mean()),
               "train_seconds": train_s, "history": history.get("epochs", []),
               "confusion_matrix": confusion_matrix(pred_t, y_t, len(classes)).tolist()}
        for k, v in history.items():
            if k not in ("epochs",) and isinstance(v, (int, float, dict, list, str)):
                row[k] = v
        if keep_predictions:
            row["_system"] = system
        per_seed.append(row)
        if first_system is None:
            first_system = system
    accs = [r["target_accuracy"] for r in per_seed]
    srcs = [r["source_accuracy"] for r in per_seed]
    mean, std = _mean_std(accs)
    smean, sstd = _mean_std(srcs)
    metrics = {
        "method": method, "source": source, "target": target, "data": data_root, "channel": channel, "cr": cr,
        "a_out": max(1, int(round(cr * FEATURE_DIMS[backbone]))), "bits": bits,
        "snr_db_source": snr_s, "snr_db_target": snr_t, "backbone": backbone, "weights": weights_id,
        "epochs": epochs, "finetune_epochs": acfg.e_f(channel) if method == "dasein" else None,
        "kd_direction": kd_direction if method == "dasein" else None, "batch_size": batch_size,
        "seeds": [r["seed"] for r in per_seed],
        "target_accuracy": mean if seeds > 1 else accs[0],
        "target_accuracy_std": std, "target_accuracy_per_seed": accs,
        "source_accuracy": smean if seeds > 1 else srcs[0], "source_accuracy_std": sstd,
        "source_accuracy_per_seed": srcs,
        "num_scenes": {"source": len(src_all), "target": len(tgt)},
        "feature_seconds": t_feat, "wall_seconds": time.perf_counter() - t_all,
        "per_seed": [{k: v for k, v in r.items() if not k.startswith("_")} for r in per_seed],
        "classes": classes,
    }
    if save and out is not None:
        save_checkpoint(out, first_system.cpu(), train_cfg=acfg, weights_identity=weights_id, seed=seed,
                        extra={"method": method, "source": source, "target": target, "data": data_root,
                               "max_per_class": max_per_class})
        write_json(Path(out) / "metrics.json", metrics)
    if keep_predictions:
        metrics["_systems"] = [r["_system"] for r in per_seed]
    return metrics

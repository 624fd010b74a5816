"""`edge-emu train` as a function: source training with evaluation on every other domain."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

import torch

from ..channels.link import link_overrides, link_record
from ..checkpoint import save_checkpoint
from ..config import SystemConfig, TrainConfig, write_json
from ..models.extractor import resolve_weights
from ..pipeline import (build_system, check_domain, configure_torch, default_source, domain_features,
                        domain_views, make_extractor, open_dataset, split_source)
from ..progress import progress_bar
from .loop import accuracy
from .source import train_source


def run_train(*, data: str | None, source: str | None, out: Path, backbone: str = "resnet50", weights: str = "none",
              cr: float = 0.1, snr_db: list[float] | None = None, channel: str = "analog", bits: int = 2,
              num_devices: int = 4, train_cfg: TrainConfig | None = None, max_per_class: int | None = None,
              cache_dir: Path | None = None, show_progress: bool | None = None, modulation: str = "qpsk",
              link: dict[str, Any] | None = None,
              builtin_per_class: int = 60, view_dropout: float = 0.0,
              say: Callable[[str], Any] = print) -> dict[str, Any]:
    """``weights``: auto | imagenet | none | PATH, resolved (after every other check) by
    :func:`~edge_emulator.models.extractor.resolve_weights`, which ``say``s what it found.
    ``view_dropout``: the rate at which training zeroes received views (models/view_dropout.py),
    kept in the checkpoint's system config."""
    train_cfg = train_cfg or TrainConfig()
    train_cfg.validate()
    snr_db = snr_db if snr_db is not None else [5.0] * num_devices
    # the link model (--fading, --csi, ...: channels/link.py; None: AWGN), trained over and kept in the checkpoint
    link = link_overrides(channel, **(link or {}))
    # Validate the whole configuration before any work (the classes come with the data).
    SystemConfig(num_classes=2, num_devices=num_devices, backbone=backbone, weights=weights,
                 feature_dim=1, cr=cr, channel=channel, snr_db=snr_db, bits=bits, modulation=modulation,
                 view_dropout=view_dropout)
    weights = resolve_weights(backbone, weights, say)
    configure_torch()
    folder = open_dataset(data, per_class=builtin_per_class)
    source = check_domain(folder, source or default_source(folder))
    t0 = time.perf_counter()
    torch.manual_seed(train_cfg.seed)  # compressor / decoder initialisation is reproducible by seed
    ex = make_extractor(backbone, weights, seed=train_cfg.seed)
    system = build_system(folder, ex, backbone=backbone, weights=weights, cr=cr, channel=channel, snr_db=snr_db,
                          bits=bits, num_devices=num_devices, finetune=train_cfg.finetune_backbone, **link,
                          modulation=modulation, view_dropout=view_dropout)
    domains = [source] + [d for d in folder.domains if d != source]
    if train_cfg.finetune_backbone:
        sets = domain_views(folder, domains, system.cfg, max_per_class)
        extract_s = 0.0
    else:
        sets = domain_features(folder, domains, ex, system.cfg, cache_dir=cache_dir, max_per_class=max_per_class,
                               device=train_cfg.device, show_progress=show_progress)
        extract_s = sum(s.extract_seconds for s in sets.values() if not s.from_cache)
    t_feat = time.perf_counter() - t0
    train, val = split_source(sets[source], train_cfg.val_fraction, train_cfg.seed)
    t1 = time.perf_counter()
    with progress_bar(f"train {source}", train_cfg.epochs, show_progress) as bar:
        history = train_source(system, train, train_cfg, val,
                               on_epoch=lambda e, row: bar(e, info=f"loss {row['loss']:.3f}"))
    train_s = time.perf_counter() - t1
    system.eval()
    acc = {d: accuracy(system, sets[d], device=train_cfg.device) for d in domains if d != source}
    metrics = {
        "source": source,
        "source_accuracy": accuracy(system, val if val is not None else train, device=train_cfg.device),
        "source_train_accuracy": accuracy(system, train, device=train_cfg.device),
        "target_accuracy": acc,
        "link": link_record(system.cfg),
        "data": str(folder.root),
        "backbone": backbone, "weights": ex.identity, "cr": cr, "a_out": system.cfg.a_out, "channel": channel,
        "bits": bits, "snr_db": system.cfg.snr_db, "view_dropout": system.cfg.view_dropout,
        "epochs": train_cfg.epochs, "batch_size": train_cfg.batch_size,
        "seed": train_cfg.seed, "num_scenes": {d: len(s) for d, s in sets.items()},
        "skipped_images": {d: s.skipped for d, s in sets.items()},
        "feature_seconds": t_feat, "extract_seconds": extract_s, "train_seconds": train_s,
        "history": history,
    }
    save_checkpoint(out, system.cpu(), train_cfg=train_cfg, weights_identity=ex.identity, seed=train_cfg.seed,
                    extra={"source": source, "data": str(folder.root), "max_per_class": max_per_class})
    write_json(Path(out) / "metrics.json", metrics)
    return metrics

"""`edge-emu eval` as a function: accuracy and confusion matrix of a checkpoint on one domain."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch

from .checkpoint import load_checkpoint
from .config import SystemConfig, parse_snr, write_json
from .metrics import confusion_matrix, plot_confusion
from .models.system import make_channel
from .pipeline import Extractor, check_domain, configure_torch, domain_features, domain_views, open_dataset
from .training.loop import predict

log = logging.getLogger(__name__)


def run_eval(*, checkpoint: Path, data: str | None, domain: str, snr: str | None = None, channel: str | None = None,
             bits: int | None = None, out: Path | None = None, max_per_class: int | None = None,
             cache_dir: Path | None = None, seed: int = 0, device: str = "cpu") -> dict[str, Any]:
    configure_torch()
    system, meta = load_checkpoint(checkpoint, with_extractor=True)
    folder = open_dataset(data)
    check_domain(folder, domain)
    if folder.classes != system.cfg.classes:
        raise ValueError(f"dataset classes {folder.classes} differ from the checkpoint's {system.cfg.classes}")
    cfg = system.cfg
    if channel is not None or bits is not None:
        if channel == "digital" and cfg.channel == "analog":
            log.warning("evaluating an analog-trained system on the digital link: features are clipped to [-1, 1]")
        d = cfg.to_dict()
        d.update({k: v for k, v in {"channel": channel, "bits": bits}.items() if v is not None})
        cfg = SystemConfig.from_dict(d)
        system.cfg = cfg
        system.channel = make_channel(cfg)
    if snr is not None:
        system.set_snr(parse_snr(snr, cfg.num_devices))
        cfg.snr_db = parse_snr(snr, cfg.num_devices)
    torch.manual_seed(seed)
    if meta.get("extractor_file"):
        sets = domain_views(folder, [domain], cfg, max_per_class)
    else:
        ex = Extractor(system.extractor, cfg.backbone, cfg.weights, meta.get("weights_identity", ""))
        sets = domain_features(folder, [domain], ex, cfg, cache_dir=cache_dir, max_per_class=max_per_class)
        system.extractor = None
    logits, y = predict(system, sets[domain], device=device)
    pred = logits.argmax(1)
    cm = confusion_matrix(pred, y, cfg.num_classes)
    out = Path(out or checkpoint)
    png = plot_confusion(cm, cfg.classes, out / f"confusion-{domain}.png",
                         title=f"{domain}: {float((pred == y).float().mean()):.1%} ({cfg.channel}, SNR {cfg.snr_db[0]:g} dB)")
    result = {"checkpoint": str(checkpoint), "domain": domain, "accuracy": float((pred == y).float().mean()),
              "n": int(len(y)), "channel": cfg.channel, "bits": cfg.bits, "snr_db": cfg.snr_db,
              "confusion_matrix": cm.tolist(), "classes": cfg.classes, "confusion_png": str(png)}
    write_json(out / f"eval-{domain}.json", result)
    return result

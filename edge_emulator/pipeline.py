"""Wiring shared by the commands: dataset -> extractor -> feature cache -> system -> training.

Nothing here holds state between calls; every function takes what it needs.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import torch

from .cache import FeatureCache, FeatureSet, select_samples
from .config import SystemConfig
from .data import DatasetError, MultiDomainImageFolder
from .models import EdgeInferenceSystem, build_extractor
from .models.extractor import FEATURE_DIMS
from .progress import progress_bar
from .scenes import ViewSet

log = logging.getLogger(__name__)

BUILTIN = "builtin"


def open_dataset(data: str | Path | None, per_class: int = 60) -> MultiDomainImageFolder:
    """``None`` or ``"builtin"`` -> the generated built-in dataset; otherwise a dataset folder."""
    if data is None or str(data) == BUILTIN:
        from .data import builtin_root

        return MultiDomainImageFolder(builtin_root(per_class=per_class))
    return MultiDomainImageFolder(Path(data))


def check_domain(folder: MultiDomainImageFolder, domain: str) -> str:
    if domain not in folder.domains:
        raise DatasetError(f"unknown domain {domain!r}; available: {', '.join(folder.domains)}")
    return domain


def default_source(folder: MultiDomainImageFolder) -> str:
    for d in ("render", "photo", "amazon"):
        if d in folder.domains:
            return d
    return folder.domains[0]


@dataclass
class Extractor:
    """A built E_SRE with the identity of its weights (for cache keys and checkpoints)."""

    module: torch.nn.Module
    backbone: str
    weights: str
    identity: str
    seed: int = 0


def make_extractor(backbone: str, weights: str, seed: int = 0) -> Extractor:
    module, resolved = build_extractor(backbone, weights, seed=seed)
    return Extractor(module.eval(), backbone, weights, resolved.identity, seed)


def domain_features(folder: MultiDomainImageFolder, domains: Sequence[str], ex: Extractor, cfg: SystemConfig, *,
                    cache_dir: Path | None = None, max_per_class: int | None = None, device: str = "cpu",
                    show_progress: bool | None = None) -> dict[str, FeatureSet]:
    """Frozen-backbone features of each domain, from the cache or extracted once (with a progress bar)."""
    cache = FeatureCache(cache_dir)
    out = {}
    for d in domains:
        n = len(select_samples(folder.samples(d), max_per_class))
        with progress_bar(f"features {d} ({ex.backbone})", n, show_progress) as bar:
            out[d] = cache.get_or_extract(folder, d, ex.module, backbone=ex.backbone, weights_id=ex.identity,
                                          image_size=cfg.image_size, view_size=cfg.view_size,
                                          num_views=cfg.num_devices, max_per_class=max_per_class,
                                          device=device, progress=bar)
        fs = out[d]
        log.info("%s: %d scenes (%s, %.1f s)%s", d, len(fs), "cache" if fs.from_cache else "extracted",
                 fs.extract_seconds, f", {fs.skipped} unreadable skipped" if fs.skipped else "")
    return out


def domain_views(folder: MultiDomainImageFolder, domains: Sequence[str], cfg: SystemConfig,
                 max_per_class: int | None = None) -> dict[str, ViewSet]:
    return {d: ViewSet(select_samples(folder.samples(d), max_per_class), d, folder.classes, cfg.num_devices,
                       cfg.image_size, cfg.view_size) for d in domains}


def split_source(data, val_fraction: float, seed: int):
    """Reproducible train / validation split of the labeled source domain (stratified by class)."""
    from .data import stratified_split

    if val_fraction <= 0 or len(data) < 10:
        return data, None
    tr, va = stratified_split(data.y.numpy(), 1.0 - val_fraction, seed)
    return data.subset(torch.as_tensor(tr, dtype=torch.long)), data.subset(torch.as_tensor(va, dtype=torch.long))


def build_system(folder: MultiDomainImageFolder, ex: Extractor | None, *, backbone: str, weights: str, cr: float,
                 channel: str, snr_db: list[float], bits: int, num_devices: int = 4, finetune: bool = False,
                 **kw: Any) -> EdgeInferenceSystem:
    cfg = SystemConfig(num_classes=len(folder.classes), classes=list(folder.classes), num_devices=num_devices,
                       backbone=backbone, weights=weights, feature_dim=FEATURE_DIMS[backbone], cr=cr,
                       channel=channel, snr_db=snr_db, bits=bits, **kw)
    if finetune:
        cfg.feature_norm = False  # the statistics would drift as the backbone trains
    return EdgeInferenceSystem(cfg, ex.module if (finetune and ex is not None) else None)


def configure_torch(threads: int | None = None) -> None:
    """Use the cores we have, no more (2 on the reference machine); reproducible kernels."""
    n = threads or int(os.environ.get("EDGE_EMU_THREADS", "0")) or max(1, os.cpu_count() or 1)
    torch.set_num_threads(n)

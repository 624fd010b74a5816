"""On-disk cache of frozen-backbone features (the CPU path of the paper's protocol).

With a frozen E_SRE, f^k = E_SRE(x^k) (eq. 1) does not change during training, so every view's
feature is computed once and stored. Training the compressors and decoder afterwards costs no
backbone pass.

A cache entry is keyed by everything that changes f: the dataset (the relative path, label and
SHA-256 of the content of every image in the domain; not its location or modification times, so a
copied, moved or re-synced dataset hits the cache and an edited image misses it), the domain, the backbone, the
weights actually loaded, the scene and view geometry, K, a per-class limit and the layout
version. A changed key recomputes. Each entry is a safetensors file (features float16
[N, K, a_in], labels int64 [N]) plus a JSON sidecar holding the key, the file list and the
SHA-256 of the tensor file; a damaged or truncated entry fails that check and is rebuilt.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
from torch import nn

from .config import write_json
from .models.extractor import sha256_file

log = logging.getLogger(__name__)
CACHE_LAYOUT_VERSION = 2  # 2: keyed by image content instead of root + mtime


def default_cache_dir() -> Path:
    base = os.environ.get("EDGE_EMU_CACHE")
    return Path(base) / "features" if base else Path.home() / ".cache" / "edge_emulator" / "features"


@dataclass
class FeatureSet:
    """Cached backbone features of one domain: x [N, K, a_in] float32, y [N] int64."""

    x: torch.Tensor
    y: torch.Tensor
    domain: str
    classes: list[str]
    paths: list[str] = field(default_factory=list)
    skipped: int = 0
    extract_seconds: float = 0.0
    from_cache: bool = False

    kind = "features"

    def __len__(self) -> int:
        return int(self.y.shape[0])

    def batch(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.x[idx], self.y[idx]

    def subset(self, idx: torch.Tensor) -> "FeatureSet":
        return FeatureSet(self.x[idx], self.y[idx], self.domain, self.classes,
                          [self.paths[i] for i in idx.tolist()] if self.paths else [], 0)


def select_samples(samples: list[tuple[Path, int]], max_per_class: int | None) -> list[tuple[Path, int]]:
    """The first max_per_class images of each class (deterministic; samples are sorted)."""
    if not max_per_class:
        return list(samples)
    seen: dict[int, int] = {}
    out = []
    for p, y in samples:
        if seen.get(y, 0) < max_per_class:
            out.append((p, y))
            seen[y] = seen.get(y, 0) + 1
    return out


def _content_digest(path: Path) -> str:
    """SHA-256 of a file's bytes (PACS, 9,991 images / 203 MB: about a second)."""
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest() if hasattr(hashlib, "file_digest") else \
            hashlib.sha256(fh.read()).hexdigest()


def cache_key(root: Path, domain: str, samples: list[tuple[Path, int]], *, backbone: str, weights_id: str,
              image_size: int, view_size: int, num_views: int, max_per_class: int | None) -> tuple[str, dict]:
    root = Path(root).resolve()
    files = hashlib.sha256()
    for p, y in samples:
        files.update(f"{os.path.relpath(p, root)}|{y}|{_content_digest(p)}\n".encode())
    desc = {
        "layout": CACHE_LAYOUT_VERSION, "domain": domain, "files": files.hexdigest(),
        "n_files": len(samples), "backbone": backbone, "weights": weights_id, "image_size": image_size,
        "view_size": view_size, "num_views": num_views, "max_per_class": max_per_class,
    }
    key = hashlib.sha256(json.dumps(desc, sort_keys=True).encode()).hexdigest()[:20]
    return key, desc


class FeatureCache:
    def __init__(self, root: Path | None = None) -> None:
        self.root = Path(root) if root else default_cache_dir()

    def _paths(self, key: str, domain: str, backbone: str) -> tuple[Path, Path]:
        stem = f"{domain}-{backbone}-{key}"
        return self.root / f"{stem}.safetensors", self.root / f"{stem}.json"

    def load(self, key: str, domain: str, backbone: str) -> FeatureSet | None:
        """The cached entry, or None when absent or damaged (a damaged entry is removed)."""
        tensor_path, meta_path = self._paths(key, domain, backbone)
        if not tensor_path.exists() or not meta_path.exists():
            return None
        try:
            meta = json.loads(meta_path.read_text())
            if meta.get("sha256") != sha256_file(tensor_path):
                raise ValueError("checksum mismatch")
            from safetensors.torch import load_file

            t = load_file(str(tensor_path))
            x, y = t["features"].float(), t["labels"].long()
            if x.shape[0] != y.shape[0] or x.shape[0] != len(meta["paths"]):
                raise ValueError("inconsistent sizes")
        except Exception as exc:
            log.warning("feature cache entry %s is damaged (%s); rebuilding", tensor_path.name, exc)
            for p in (tensor_path, meta_path):
                p.unlink(missing_ok=True)
            return None
        return FeatureSet(x, y, domain, meta["classes"], meta["paths"], meta.get("skipped", 0),
                          meta.get("extract_seconds", 0.0), from_cache=True)

    def store(self, key: str, desc: dict, fs: FeatureSet, backbone: str) -> None:
        from safetensors.torch import save_file

        tensor_path, meta_path = self._paths(key, fs.domain, backbone)
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = tensor_path.with_suffix(".tmp")
        save_file({"features": fs.x.half().contiguous(), "labels": fs.y.contiguous()}, str(tmp))
        tmp.replace(tensor_path)
        write_json(meta_path, {**desc, "key": key, "classes": fs.classes, "paths": fs.paths, "skipped": fs.skipped,
                               "extract_seconds": fs.extract_seconds, "sha256": sha256_file(tensor_path)})

    def get_or_extract(self, folder, domain: str, extractor: nn.Module, *, backbone: str, weights_id: str,
                       image_size: int = 224, view_size: int = 150, num_views: int = 4,
                       max_per_class: int | None = None, batch_size: int = 32, device: str = "cpu",
                       progress: Callable[[int, int], None] | None = None) -> FeatureSet:
        samples = select_samples(folder.samples(domain), max_per_class)
        key, desc = cache_key(folder.root, domain, samples, backbone=backbone, weights_id=weights_id,
                              image_size=image_size, view_size=view_size, num_views=num_views,
                              max_per_class=max_per_class)
        hit = self.load(key, domain, backbone)
        if hit is not None:
            return hit
        fs = extract_features(samples, extractor, domain=domain, classes=folder.classes, num_views=num_views,
                              image_size=image_size, view_size=view_size, batch_size=batch_size, device=device,
                              progress=progress)
        fs.paths = [os.path.relpath(p, Path(folder.root).resolve()) for p in fs.paths]
        self.store(key, desc, fs, backbone)
        return fs


@torch.inference_mode()
def extract_features(samples: list[tuple[Path, int]], extractor: nn.Module, *, domain: str, classes: list[str],
                     num_views: int = 4, image_size: int = 224, view_size: int = 150, batch_size: int = 32,
                     device: str = "cpu", progress: Callable[[int, int], None] | None = None) -> FeatureSet:
    """Run the frozen extractor over every view of every readable image; unreadable ones are skipped."""
    from .models.extractor import preprocess
    from .scenes import load_views

    extractor = extractor.to(device).eval()
    t0 = time.perf_counter()
    feats, labels, paths, skipped = [], [], [], 0
    pending_v, pending_y, pending_p = [], [], []

    def flush() -> None:
        views = torch.stack(pending_v)  # [B, K, 3, v, v]
        b = views.shape[0]
        f = extractor(preprocess(views.flatten(0, 1).to(device))).view(b, num_views, -1)
        feats.append(f.float().cpu())
        labels.extend(pending_y)
        paths.extend(str(p) for p in pending_p)
        pending_v.clear(), pending_y.clear(), pending_p.clear()

    for i, (path, y) in enumerate(samples):
        v = load_views(Path(path), num_views, image_size, view_size)
        if v is None:
            skipped += 1
        else:
            pending_v.append(v), pending_y.append(y), pending_p.append(path)
            if len(pending_v) * num_views >= batch_size:
                flush()
        if progress:
            progress(i + 1, len(samples))
    if pending_v:
        flush()
    if skipped:
        log.warning("%s: skipped %d unreadable image(s) of %d", domain, skipped, len(samples))
    if not feats:
        raise ValueError(f"domain {domain!r}: no readable image")
    return FeatureSet(torch.cat(feats), torch.tensor(labels, dtype=torch.long), domain, list(classes), paths,
                      skipped, time.perf_counter() - t0)

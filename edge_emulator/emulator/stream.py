"""The replayed target-domain stream: frame id -> scene (image, label) -> device k's view.

Every device builds the same stream (same folder, domain, per-class limit and seed), so frame
``n`` is the same scene on every device: ``order[n mod N]`` of a seeded permutation of the
domain's images. The label rides along only for the metrics (the server copies it into its
prediction so ``up`` can score live accuracy); it never goes into an adaptation offer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..cache import select_samples
from ..data import DatasetError, MultiDomainImageFolder


class TargetStream:
    def __init__(self, folder: MultiDomainImageFolder, domain: str, *, max_per_class: int | None = None,
                 seed: int = 0, num_views: int = 4, image_size: int = 224, view_size: int = 150) -> None:
        if domain not in folder.domains:
            raise DatasetError(f"unknown domain {domain!r}; available: {', '.join(folder.domains)}")
        self.samples = select_samples(folder.samples(domain), max_per_class)
        if not self.samples:
            raise DatasetError(f"domain {domain!r} has no images")
        self.domain, self.classes = domain, list(folder.classes)
        self.order = np.random.default_rng([int(seed), 7411]).permutation(len(self.samples))
        self.geometry = (num_views, image_size, view_size)
        self._cache: dict[int, torch.Tensor | None] = {}

    def __len__(self) -> int:
        return len(self.samples)

    def scene(self, frame: int) -> tuple[Path, int]:
        p, y = self.samples[int(self.order[frame % len(self.samples)])]
        return Path(p), int(y)

    def views(self, frame: int) -> tuple[torch.Tensor | None, int]:
        """uint8 views [K, 3, v, v] of the frame's scene (None when unreadable) and its label."""
        from ..scenes import load_views

        path, y = self.scene(frame)
        return load_views(path, *self.geometry), y

    def view(self, frame: int, k: int) -> tuple[torch.Tensor | None, int]:
        v, y = self.views(frame)
        return (None if v is None else v[k]), y

"""From an image file to the K device views of one scene (paper Sec. IV-A3).

"All the images are cropped into 224 x 224 three-channel pixels" and split into K overlapping
150 x 150 views. Images of other sizes are resized (bilinear) to the scene size; greyscale,
palette and alpha images are converted to RGB by the data layer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image

from .views import split_views


def image_to_scene(img: Image.Image, image_size: int = 224) -> torch.Tensor:
    """PIL image -> uint8 tensor [3, S, S]."""
    if img.mode != "RGB":
        img = img.convert("RGB")
    if img.size != (image_size, image_size):
        img = img.resize((image_size, image_size), Image.BILINEAR)
    return torch.from_numpy(np.asarray(img, dtype=np.uint8).copy()).permute(2, 0, 1).contiguous()


def scene_views(img: Image.Image, num_views: int = 4, image_size: int = 224, view_size: int = 150) -> torch.Tensor:
    """PIL image -> uint8 views [K, 3, view, view] in device order."""
    return split_views(image_to_scene(img, image_size), num_views, view_size)


def load_views(path: Path, num_views: int = 4, image_size: int = 224, view_size: int = 150) -> torch.Tensor | None:
    """Image file -> views, or None (with a warning from the data layer) if unreadable."""
    from .data import load_rgb

    img = load_rgb(path)
    if img is None:
        return None
    return scene_views(img, num_views, image_size, view_size)


class ViewSet:
    """A domain as images, loaded lazily as views: the end-to-end (--finetune-backbone) path.

    Mirrors FeatureSet's interface (``len``, ``batch(idx)``, ``y``), with ``kind == "views"``.
    Unreadable images are dropped when the set is built, so a batch never fails.
    """

    kind = "views"

    def __init__(self, samples: list[tuple[Path, int]], domain: str, classes: list[str], num_views: int = 4,
                 image_size: int = 224, view_size: int = 150) -> None:
        from .data import load_rgb

        self.domain, self.classes = domain, list(classes)
        self.geometry = (num_views, image_size, view_size)
        keep = [(Path(p), y) for p, y in samples if load_rgb(Path(p)) is not None]
        self.skipped = len(samples) - len(keep)
        self.paths = [str(p) for p, _ in keep]
        self.y = torch.tensor([y for _, y in keep], dtype=torch.long)

    def __len__(self) -> int:
        return len(self.paths)

    def batch(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        views = [load_views(Path(self.paths[i]), *self.geometry) for i in idx.tolist()]
        return torch.stack(views), self.y[idx]

    def subset(self, idx: torch.Tensor) -> "ViewSet":
        new = object.__new__(ViewSet)
        new.domain, new.classes, new.geometry, new.skipped = self.domain, self.classes, self.geometry, 0
        new.paths = [self.paths[i] for i in idx.tolist()]
        new.y = self.y[idx]
        return new

"""Multi-view capture: one scene, K overlapping camera views (paper Fig. 'Data splitting').

A 224x224 scene is cut into K views of 150x150. For K = 4 the views are the four corners
(top-left, top-right, bottom-left, bottom-right), overlapping by 2*150 - 224 = 76 pixels, as
in the paper. Other K place the views on the most square grid that holds them, evenly spread
from one border to the other.
"""

from __future__ import annotations

import math

import torch


def view_offsets(num_views: int, image_size: int = 224, view_size: int = 150) -> list[tuple[int, int]]:
    """Top-left (row, col) of each view, in device order."""
    if view_size > image_size:
        raise ValueError(f"view size {view_size} exceeds image size {image_size}")
    rows = int(math.floor(math.sqrt(num_views)))
    while num_views % rows:
        rows -= 1
    cols = num_views // rows
    span = image_size - view_size

    def positions(n: int) -> list[int]:
        if n == 1:
            return [span // 2]
        return [round(i * span / (n - 1)) for i in range(n)]

    return [(r, c) for r in positions(rows) for c in positions(cols)]


def split_views(scene: torch.Tensor, num_views: int = 4, view_size: int = 150) -> torch.Tensor:
    """[..., C, H, W] scene -> [..., K, C, view, view] views in device order."""
    if scene.shape[-1] != scene.shape[-2]:
        raise ValueError(f"scene must be square, got {tuple(scene.shape[-2:])}")
    offsets = view_offsets(num_views, scene.shape[-1], view_size)
    views = [scene[..., r : r + view_size, c : c + view_size] for r, c in offsets]
    return torch.stack(views, dim=-4)

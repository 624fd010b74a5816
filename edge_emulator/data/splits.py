"""Reproducible index splits.

Both functions work on indices into a domain's :meth:`MultiDomainImageFolder.samples` list and
are fully determined by ``seed`` (``numpy.random.default_rng``); the returned parts are disjoint,
together cover ``0..n-1`` exactly, and each part is sorted ascending.

Label policy (the paper's unsupervised setting): :func:`stratified_split` reads labels only to
balance classes between the parts. It is meant for the labelled *source* domain. For a *target*
domain, split with :func:`split_indices`, which never sees labels. Target labels are only ever used
to report accuracy, never to train or adapt.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["split_indices", "stratified_split"]


def _allocate(n: int, fractions: Sequence[float]) -> list[int]:
    """Split ``n`` into integer sizes proportional to ``fractions`` (largest remainder)."""
    raw = [f * n for f in fractions]
    sizes = [math.floor(r) for r in raw]
    rest = n - sum(sizes)
    order = sorted(range(len(raw)), key=lambda i: (-(raw[i] - sizes[i]), i))
    for i in order[:rest]:
        sizes[i] += 1
    return sizes


def _check_fractions(fractions: Sequence[float]) -> list[float]:
    fr = [float(f) for f in fractions]
    if not fr:
        raise ValueError("fractions must not be empty")
    if any(not math.isfinite(f) or f < 0 for f in fr):
        raise ValueError(f"fractions must be finite and non-negative, got {fr}")
    if not math.isclose(sum(fr), 1.0, abs_tol=1e-6):
        raise ValueError(f"fractions must sum to 1, got {fr} (sum {sum(fr):.6g})")
    return fr


def split_indices(
    n: int, fractions: Sequence[float] = (0.8, 0.2), seed: int = 0
) -> list[np.ndarray]:
    """Randomly partition ``range(n)`` into ``len(fractions)`` parts of the given fractions.

    Sizes are rounded by the largest-remainder rule, so they always sum to ``n``. Uses no labels.
    """
    if int(n) != n or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    n = int(n)
    fr = _check_fractions(fractions)
    perm = np.random.default_rng(seed).permutation(n)
    parts: list[np.ndarray] = []
    start = 0
    for size in _allocate(n, fr):
        parts.append(np.sort(perm[start : start + size]).astype(np.int64))
        start += size
    return parts


def stratified_split(
    labels: Sequence[int] | np.ndarray, fraction: float = 0.8, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Split indices into ``(first, second)`` with about ``fraction`` of *every class* in ``first``.

    Each class with at least two samples keeps at least one sample in each part (when
    ``0 < fraction < 1``). Only for the labelled source domain; target labels are only ever used
    to report accuracy.
    """
    y = np.asarray(labels)
    if y.ndim != 1:
        raise ValueError(f"labels must be one-dimensional, got shape {y.shape}")
    fraction = float(fraction)
    if not (0.0 <= fraction <= 1.0):
        raise ValueError(f"fraction must lie in [0, 1], got {fraction}")
    rng = np.random.default_rng(seed)
    first: list[np.ndarray] = []
    second: list[np.ndarray] = []
    for cls in np.unique(y):
        idx = np.flatnonzero(y == cls)
        idx = idx[rng.permutation(len(idx))]
        k = int(math.floor(fraction * len(idx) + 0.5))
        if 0.0 < fraction < 1.0 and len(idx) >= 2:
            k = min(max(k, 1), len(idx) - 1)
        first.append(idx[:k])
        second.append(idx[k:])
    cat = lambda parts: np.sort(np.concatenate(parts)).astype(np.int64) if parts else np.zeros(0, np.int64)  # noqa: E731
    return cat(first), cat(second)

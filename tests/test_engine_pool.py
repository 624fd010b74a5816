"""The engine's FeaturePool: one gather lays out a step exactly as the per-set gathers did."""

from __future__ import annotations

import torch

from edge_emulator.adapt.engine import FeaturePool


def test_one_gather_equals_gather_concatenate_transpose():
    g = torch.Generator().manual_seed(0)
    src, tgt = torch.randn(50, 4, 16, generator=g), torch.randn(30, 4, 16, generator=g)
    pool = FeaturePool(src, tgt)
    steps, m, b = 3, 5, 8
    idx_s = torch.randint(0, 50, (steps, m, b), generator=g)
    idx_t = torch.randint(0, 30, (steps, m, b), generator=g)
    rows = pool.rows(idx_s, idx_t)
    assert rows.shape == (steps, m, 4, 2 * b)
    for t in range(steps):
        want = torch.cat([src[idx_s[t]], tgt[idx_t[t]]], 1).transpose(1, 2)  # [M, K, 2B, a_in]
        got = pool.take(rows[t])
        assert got.is_contiguous() and torch.equal(got, want)

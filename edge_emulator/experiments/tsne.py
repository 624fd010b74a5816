"""Exact t-SNE (van der Maaten & Hinton, JMLR 2008) in torch, for the feature plots.

O(N^2) memory and time per iteration, fine for the ~1000 points of a plot. Follows the
reference implementation: per-point bandwidths found by bisection to match ``perplexity``,
symmetrised P, early exaggeration 12 for the first 250 iterations, momentum 0.5 -> 0.8,
gains (delta-bar-delta) and learning rate max(N / 12 / 4, 50) as in scikit-learn's "auto".
"""

from __future__ import annotations

import math

import numpy as np
import torch


def _conditional_p(d2: torch.Tensor, perplexity: float, tol: float = 1e-5, iters: int = 64) -> torch.Tensor:
    """Row-wise P_{j|i} with entropy log(perplexity), by bisection on beta = 1 / (2 sigma_i^2)."""
    n = d2.shape[0]
    target = math.log(perplexity)
    beta = torch.ones(n, dtype=d2.dtype)
    lo = torch.full((n,), 0.0, dtype=d2.dtype)
    hi = torch.full((n,), float("inf"), dtype=d2.dtype)
    eye = torch.eye(n, dtype=torch.bool)
    for _ in range(iters):
        logits = -d2 * beta[:, None]
        logits = logits.masked_fill(eye, float("-inf"))
        logp = torch.log_softmax(logits, dim=1)
        p = logp.exp()
        h = -(p * logp.masked_fill(eye, 0.0)).sum(1)
        diff = h - target
        if bool((diff.abs() < tol).all()):
            break
        up = diff > 0  # entropy too high -> increase beta
        lo = torch.where(up, beta, lo)
        hi = torch.where(up, hi, beta)
        beta = torch.where(torch.isinf(hi), beta * 2.0, (lo + hi) / 2.0)
    return p


def tsne(x: np.ndarray | torch.Tensor, perplexity: float = 30.0, n_iter: int = 750, seed: int = 0) -> np.ndarray:
    """Embed ``x [N, D]`` into 2-D; returns ``[N, 2]`` float64."""
    x = torch.as_tensor(np.asarray(x), dtype=torch.float64)
    n = x.shape[0]
    if n < 3:
        return np.zeros((n, 2))
    perplexity = min(perplexity, (n - 1) / 3.0)
    x = x - x.mean(0)
    d2 = torch.cdist(x, x).pow(2)
    d2 = d2 / d2.max().clamp_min(1e-12)  # scale-free bandwidth search
    p = _conditional_p(d2 * n, perplexity)
    p = (p + p.t()) / (2.0 * n)
    p = p.clamp_min(1e-12)
    gen = torch.Generator().manual_seed(seed)
    y = torch.randn(n, 2, generator=gen, dtype=torch.float64) * 1e-4
    vel = torch.zeros_like(y)
    gains = torch.ones_like(y)
    lr = max(n / 12.0 / 4.0, 50.0)
    eye = torch.eye(n, dtype=torch.bool)
    for it in range(n_iter):
        exag = 12.0 if it < 250 else 1.0
        mom = 0.5 if it < 250 else 0.8
        diff = y[:, None, :] - y[None, :, :]  # [n, n, 2]
        num = 1.0 / (1.0 + diff.pow(2).sum(-1))
        num = num.masked_fill(eye, 0.0)
        q = (num / num.sum()).clamp_min(1e-12)
        w = (exag * p - q) * num  # [n, n]
        grad = 4.0 * (w[:, :, None] * diff).sum(1)
        inc = (grad > 0) != (vel > 0)
        gains = torch.where(inc, gains + 0.2, gains * 0.8).clamp_min(0.01)
        vel = mom * vel - lr * gains * grad
        y = y + vel
        y = y - y.mean(0)
    return y.numpy()

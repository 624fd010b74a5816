"""Kernel two-sample statistics (numpy): is a window of frames drawn like a reference sample?

What the drift detectors read (:mod:`edge_emulator.server.health` on the received features,
:mod:`edge_emulator.adapter.drift` on the cameras' backbone features). Gretton, Borgwardt, Rasch,
Schölkopf and Smola, "A Kernel Two-Sample Test", JMLR 13, 2012:

* :func:`mmd2_unbiased`: the unbiased squared MMD with a Gaussian kernel
  ``k(x, y) = exp(-||x - y||^2 / (2 s^2))`` (their eq. 3)::

      MMD^2_u = mean_{i!=j} k(x_i, x_j) + mean_{i!=j} k(y_i, y_j) - 2 mean_{i,j} k(x_i, y_j)

* :func:`median_bandwidth`: ``s`` by the median heuristic (the median pairwise distance);
* :func:`permutation_test`: the MMD^2_u of a *sum kernel* over feature blocks (one Gaussian per
  block, e.g. per camera, each with its own bandwidth: ``k(x, y) = sum_b k_b(x_b, y_b)``, a sum of
  kernels is a kernel), and its p-value under the permutation null (their Sec. 5: the pooled
  sample's labels shuffled ``permutations`` times; ``p = (1 + #{MMD_perm >= MMD}) / (1 +
  permutations)``, exact under exchangeability whatever the distribution). Per block, so that a
  block of near-pure noise (a link at -15 dB) or of larger scale cannot set every distance.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np


def sq_dists(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.maximum(d, 0.0)


def median_bandwidth(x: np.ndarray) -> float:
    """The median heuristic: the median pairwise distance of ``x`` (1.0 when degenerate)."""
    d = sq_dists(x, x)[np.triu_indices(len(x), 1)]
    s = float(np.sqrt(np.median(d))) if d.size else 0.0
    return s if s > 0 and math.isfinite(s) else 1.0


def mmd2_unbiased(x: np.ndarray, y: np.ndarray, bandwidth: float) -> float:
    """Unbiased MMD^2 between samples ``x`` [n, d] and ``y`` [m, d], Gaussian kernel (module doc)."""
    n, m = len(x), len(y)
    if n < 2 or m < 2:
        return float("nan")
    g = -1.0 / (2.0 * bandwidth * bandwidth)
    kxx, kyy, kxy = np.exp(g * sq_dists(x, x)), np.exp(g * sq_dists(y, y)), np.exp(g * sq_dists(x, y))
    sxx = (kxx.sum() - np.trace(kxx)) / (n * (n - 1))
    syy = (kyy.sum() - np.trace(kyy)) / (m * (m - 1))
    return float(sxx + syy - 2.0 * kxy.mean())


def _mmd2_from_gram(k: np.ndarray, is_x: np.ndarray) -> np.ndarray:
    """Unbiased MMD^2 for each row of ``is_x`` ([P, N] booleans: which pooled points are x) from
    the pooled Gram matrix ``k`` [N, N]."""
    sx = is_x.astype(np.float64)
    sy = 1.0 - sx
    n, m = sx.sum(1), sy.sum(1)
    kd = np.diag(k)
    kx, ky = sx @ k, sy @ k
    xx = ((kx * sx).sum(1) - sx @ kd) / (n * (n - 1))
    yy = ((ky * sy).sum(1) - sy @ kd) / (m * (m - 1))
    xy = (kx * sy).sum(1) / (n * m)
    return xx + yy - 2.0 * xy


def permutation_test(ref: Sequence[np.ndarray], live: Sequence[np.ndarray], *, permutations: int = 200,
                     rng: np.random.Generator, bandwidths: Sequence[float] | None = None) -> tuple[float, float]:
    """(MMD^2_u of the sum kernel, its permutation p-value) between ``ref`` and ``live``, each a list
    of per-block arrays (``[n, d_b]`` and ``[m, d_b]``; module docstring). ``bandwidths``: one per
    block (default: the median heuristic on the reference's block)."""
    if len(ref) != len(live) or not ref:
        raise ValueError("ref and live need the same feature blocks, at least one")
    n, m = len(ref[0]), len(live[0])
    if n < 2 or m < 2:
        raise ValueError(f"a two-sample test needs >= 2 points a side, got {n} and {m}")
    k = np.zeros((n + m, n + m))
    for b, (r, x) in enumerate(zip(ref, live)):
        pooled = np.concatenate([np.asarray(r, np.float64), np.asarray(x, np.float64)])
        s = median_bandwidth(np.asarray(r, np.float64)) if bandwidths is None else float(bandwidths[b])
        k += np.exp(sq_dists(pooled, pooled) / (-2.0 * s * s))
    labels = np.zeros((permutations + 1, n + m), bool)
    labels[0, :n] = True  # row 0: the observed split
    for p in range(1, permutations + 1):
        labels[p, rng.permutation(n + m)[:n]] = True
    stats = _mmd2_from_gram(k, labels)
    obs = float(stats[0])
    p_value = float((1 + np.sum(stats[1:] >= obs)) / (1 + permutations))
    return obs, p_value

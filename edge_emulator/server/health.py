"""Label-free health of the edge server's predictions, over a sliding window, per model version.

What the adaptation service's domain-drift detector reads (:mod:`edge_emulator.adapter.drift`).
Only *complete* frames count (every view in, none zeroed for another version): a dead device's
zeroed view or a switch's mismatched frame says nothing about the target domain.

Per frame, from the decoder's posterior ``p`` (C classes) and the received features ``z_hat``
(``[K * a_out]``):

* confidence ``max_c p_c``;
* entropy ``H(p) = -sum_c p_c log p_c`` (nats);
* kept: ``max_c p_c > epsilon``, the share of frames the KD mask of DASEIN step 2 would keep
  (eq. 15 of the paper, :func:`edge_emulator.losses.kd.confidence_mask`; epsilon = 0.6 as in
  ``AdaptConfig``).

**Reference.** The reference of version ``v`` is *captured from the first window after the
switch*: the first ``window`` complete frames the server decodes with ``v`` (none of an older
version). The bundles carry no reference: one taken on the parties' own stream needs no
storage and no trust in the adapter's sample. The live window is the last ``window`` complete
frames *after* the reference (disjoint from it, so the null statistics below are honest).

**Feature MMD.** The squared maximum mean discrepancy between the live window's ``z_hat`` and
the reference's, with a Gaussian kernel ``k(x, y) = exp(-||x - y||^2 / (2 s^2))``, ``s`` the
median pairwise distance within the reference (the median heuristic), unbiased estimate
(Gretton et al., "A Kernel Two-Sample Test", JMLR 13, 2012, eq. 3)::

    MMD^2_u = mean_{i!=j} k(x_i, x_j) + mean_{i!=j} k(y_i, y_j) - 2 mean_{i,j} k(x_i, y_j)

Its null spread is measured on the reference alone: ``NULL_SPLITS`` random halvings of the
reference, the MMD between the halves (``mmd_null``, ``mmd_null_sd``). Halves are smaller than a
window, so this null is wider than the true one: a conservative threshold.

:meth:`HealthMonitor.snapshot` returns one flat dict of floats (the ``health`` field of
``server/snr`` and of the server's status, ``transport.SCHEMAS``; docs/protocol.md).
"""

from __future__ import annotations

import math
import threading
from collections import deque
from typing import Any

import numpy as np

KD_EPSILON = 0.6  # the paper's KD mask threshold (AdaptConfig.epsilon)
NULL_SPLITS = 16  # random halvings of the reference for the MMD's null spread


def frame_signals(probs: np.ndarray, epsilon: float = KD_EPSILON) -> np.ndarray:
    """``[n, C]`` posteriors -> ``[n, 3]``: confidence, entropy (nats), kept (0/1)."""
    p = np.asarray(probs, dtype=np.float64)
    conf = p.max(1)
    ent = -(p * np.log(np.clip(p, 1e-12, 1.0))).sum(1)
    return np.stack([conf, ent, (conf > epsilon).astype(np.float64)], 1)


def _sq_dists(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.maximum(d, 0.0)


def median_bandwidth(x: np.ndarray) -> float:
    """The median heuristic: the median pairwise distance of ``x`` (1.0 when degenerate)."""
    d = _sq_dists(x, x)[np.triu_indices(len(x), 1)]
    s = float(np.sqrt(np.median(d))) if d.size else 0.0
    return s if s > 0 and math.isfinite(s) else 1.0


def mmd2_unbiased(x: np.ndarray, y: np.ndarray, bandwidth: float) -> float:
    """Unbiased MMD^2 between samples ``x`` [n, d] and ``y`` [m, d], Gaussian kernel (module doc)."""
    n, m = len(x), len(y)
    if n < 2 or m < 2:
        return float("nan")
    g = -1.0 / (2.0 * bandwidth * bandwidth)
    kxx, kyy, kxy = np.exp(g * _sq_dists(x, x)), np.exp(g * _sq_dists(y, y)), np.exp(g * _sq_dists(x, y))
    sxx = (kxx.sum() - np.trace(kxx)) / (n * (n - 1))
    syy = (kyy.sum() - np.trace(kyy)) / (m * (m - 1))
    return float(sxx + syy - 2.0 * kxy.mean())


class HealthMonitor:
    """Feed :meth:`add` with each decoded batch of one version; read :meth:`snapshot`. Thread-safe."""

    def __init__(self, window: int = 64, epsilon: float = KD_EPSILON, seed: int = 0) -> None:
        if window < 8:
            raise ValueError(f"the health window must hold at least 8 frames, got {window}")
        self.window, self.epsilon = int(window), float(epsilon)
        self.seed = int(seed)
        self._lock = threading.Lock()
        self.version: int | None = None
        self._reset(None)

    def _reset(self, version: int | None) -> None:
        self.version = version
        self._ref_sig: list[np.ndarray] = []
        self._ref_z: list[np.ndarray] = []
        self._ref: dict[str, Any] | None = None  # the reference's statistics, once captured
        self._sig: deque = deque(maxlen=self.window)
        self._z: deque = deque(maxlen=self.window)

    def add(self, version: int, probs: np.ndarray, z: np.ndarray) -> None:
        """Complete frames of ``version``: posteriors ``[n, C]``, received features ``[n, D]``.
        A newer version restarts the reference; an older one (stragglers) is ignored."""
        if len(probs) == 0:
            return
        sig = frame_signals(probs, self.epsilon)
        z = np.asarray(z, dtype=np.float64).reshape(len(probs), -1)
        with self._lock:
            if self.version is None or version > self.version:
                self._reset(version)
            elif version < self.version:
                return
            for s, f in zip(sig, z):
                if self._ref is None:
                    self._ref_sig.append(s)
                    self._ref_z.append(f)
                    if len(self._ref_sig) >= self.window:
                        self._capture()
                else:
                    self._sig.append(s)
                    self._z.append(f)

    def _capture(self) -> None:
        sig, z = np.stack(self._ref_sig), np.stack(self._ref_z)
        bw = median_bandwidth(z)
        rng = np.random.default_rng([self.seed, 2012])
        half = len(z) // 2
        nulls = []
        for _ in range(NULL_SPLITS):
            idx = rng.permutation(len(z))
            nulls.append(mmd2_unbiased(z[idx[:half]], z[idx[half:2 * half]], bw))
        self._ref = {"sig": sig, "z": z, "bw": bw, "null": float(np.mean(nulls)), "null_sd": float(np.std(nulls))}

    def snapshot(self) -> dict[str, float | None]:
        """One flat dict (floats or None): the version, the reference's and the window's signals."""
        with self._lock:
            ref = self._ref
            out: dict[str, float | None] = {"version": None if self.version is None else float(self.version),
                                            "window": float(self.window), "epsilon": self.epsilon,
                                            "ref_n": float(len(self._ref_sig)), "n": float(len(self._sig))}
            names = ("confidence", "entropy", "kept")
            if ref is not None:
                for i, name in enumerate(names):
                    out[f"ref_{name}"] = float(ref["sig"][:, i].mean())
                    out[f"ref_{name}_sd"] = float(ref["sig"][:, i].std(ddof=1))
                out.update(mmd_null=ref["null"], mmd_null_sd=ref["null_sd"], mmd_bandwidth=ref["bw"])
            if len(self._sig) >= 2:
                sig = np.stack(self._sig)
                for i, name in enumerate(names):
                    out[name] = float(sig[:, i].mean())
                    out[f"{name}_sd"] = float(sig[:, i].std(ddof=1))
                z = np.stack(self._z) if ref is not None else None
        if ref is not None and len(out) and out.get("n", 0) >= 2:
            out["mmd"] = mmd2_unbiased(z, ref["z"], ref["bw"])
        return {k: (v if v is None or math.isfinite(v) else None) for k, v in out.items()}

"""Label-free health of the edge server's predictions, over a sliding window, per model version.

The adaptation service's domain-drift detector (:mod:`edge_emulator.adapter.drift`) votes on
the three prediction signals; the received features' per-link MMD is reported beside them (the
detector's feature test runs in the service itself, on the cameras' backbone features). Only *complete* frames count (every view in, none zeroed for another version): a dead device's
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

**Feature MMD, per link.** For each link k, the squared maximum mean discrepancy between the live
window's received features of that link (``z_hat[:, k]``, ``a_out`` floats) and the reference's,
with a Gaussian kernel ``k(x, y) = exp(-||x - y||^2 / (2 s_k^2))``, ``s_k`` the median pairwise
distance within the reference's link k (the median heuristic), unbiased estimate (Gretton et
al., "A Kernel Two-Sample Test", JMLR 13, 2012, eq. 3)::

    MMD^2_u = mean_{i!=j} k(x_i, x_j) + mean_{i!=j} k(y_i, y_j) - 2 mean_{i,j} k(x_i, y_j)

Its null spread is measured on the reference alone: ``NULL_SPLITS`` random halvings of the
reference, the MMD between the halves (``mmd_null_l<k>``, ``mmd_null_sd_l<k>``). Halves are
smaller than a window, so this null is wider than the true one: a conservative threshold. The
statistic the domain detector reads is ``mmd_z = max_k (MMD^2_k - null_k) / null_sd_k`` (and
``mmd_link``, the k that attains it).

*Why per link, not one MMD over the concatenated ``K * a_out`` floats:* the received features of
a link at low SNR are mostly noise (at -15 dB, 30 times the signal power), and in a joint kernel
that link's noise sets every distance and washes out the other links' shift. Measured offline
(the drift scenario's photo source model, art_painting reference vs a cartoon window, links at
5/-15/5/5 dB, 64 frames, 20 random windows; ``docs/adapter.md``): the joint statistic reached
z 3.8 on average (under 4 in 60 % of the windows); the per-link maximum z 17.8 (at least 12.3),
with the null windows (art_painting against art_painting) at most z 2.3.

:meth:`HealthMonitor.snapshot` returns one flat dict of floats (the ``health`` field of
``server/snr`` and of the server's status, ``transport.SCHEMAS``; docs/protocol.md).
"""

from __future__ import annotations

import math
import threading
from collections import deque
from typing import Any

import numpy as np

from ..twosample import median_bandwidth, mmd2_unbiased

KD_EPSILON = 0.6  # the paper's KD mask threshold (AdaptConfig.epsilon)
NULL_SPLITS = 16  # random halvings of the reference for the MMD's null spread


def frame_signals(probs: np.ndarray, epsilon: float = KD_EPSILON) -> np.ndarray:
    """``[n, C]`` posteriors -> ``[n, 3]``: confidence, entropy (nats), kept (0/1)."""
    p = np.asarray(probs, dtype=np.float64)
    conf = p.max(1)
    ent = -(p * np.log(np.clip(p, 1e-12, 1.0))).sum(1)
    return np.stack([conf, ent, (conf > epsilon).astype(np.float64)], 1)


class HealthMonitor:
    """Feed :meth:`add` with each decoded batch of one version; read :meth:`snapshot`. Thread-safe.

    ``num_links``: K, the links whose received features the frames' ``z`` concatenates (the
    per-link MMD, module docstring)."""

    def __init__(self, window: int = 64, epsilon: float = KD_EPSILON, seed: int = 0, num_links: int = 1) -> None:
        if window < 8:
            raise ValueError(f"the health window must hold at least 8 frames, got {window}")
        if num_links < 1:
            raise ValueError(f"the health monitor needs at least one link, got {num_links}")
        self.window, self.epsilon = int(window), float(epsilon)
        self.K = int(num_links)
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

    def _links(self, z: np.ndarray) -> list[np.ndarray]:
        """``[n, K * a]`` -> K arrays ``[n, a]`` (one per link)."""
        return list(z.reshape(len(z), self.K, -1).transpose(1, 0, 2))

    def _capture(self) -> None:
        sig, z = np.stack(self._ref_sig), np.stack(self._ref_z)
        rng = np.random.default_rng([self.seed, 2012])
        half = len(z) // 2
        splits = [rng.permutation(len(z)) for _ in range(NULL_SPLITS)]
        links = []
        for zk in self._links(z):
            bw = median_bandwidth(zk)
            nulls = [mmd2_unbiased(zk[i[:half]], zk[i[half:2 * half]], bw) for i in splits]
            links.append({"z": zk, "bw": bw, "null": float(np.mean(nulls)), "null_sd": float(np.std(nulls))})
        self._ref = {"sig": sig, "links": links}

    @staticmethod
    def _mmd_fields(ref_links: list[dict], live: list[np.ndarray]) -> dict[str, float]:
        out: dict[str, float] = {}
        best, best_k = -math.inf, -1
        for k, (r, x) in enumerate(zip(ref_links, live)):
            m = mmd2_unbiased(x, r["z"], r["bw"])
            zk = (m - r["null"]) / max(r["null_sd"], 1e-12)
            out[f"mmd_l{k}"] = m
            if math.isfinite(zk) and zk > best:
                best, best_k = zk, k
        if best_k >= 0:
            out.update(mmd_z=best, mmd_link=float(best_k))
        return out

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
                for k, r in enumerate(ref["links"]):
                    out.update({f"mmd_null_l{k}": r["null"], f"mmd_null_sd_l{k}": r["null_sd"],
                                f"mmd_bandwidth_l{k}": r["bw"]})
            if len(self._sig) >= 2:
                sig = np.stack(self._sig)
                for i, name in enumerate(names):
                    out[name] = float(sig[:, i].mean())
                    out[f"{name}_sd"] = float(sig[:, i].std(ddof=1))
                z = np.stack(self._z) if ref is not None else None
        if ref is not None and out.get("n", 0) >= 2:
            out.update(self._mmd_fields(ref["links"], self._links(z)))
        return {k: (v if v is None or math.isfinite(v) else None) for k, v in out.items()}

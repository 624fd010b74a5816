"""View dropout: train the decoder D with some of the K received views missing (issue 11).

When a device dies, the edge server decodes the frame without its view: the missing view's
received features are zeros (``server/core.py``: a frame's slot starts as ``np.zeros((K, a_out))``
and a view that never arrives, or one made by another encoder version, stays or is set to 0). A
decoder trained only on complete frames never saw such an input. View dropout shows it during
training, after the link (eq. 3) and before D (eq. 4), as ModDrop does for the modalities of a
multi-modal network (N. Neverova, C. Wolf, G. Taylor, F. Nebout, "ModDrop: adaptive multi-modal
gesture recognition", IEEE TPAMI 38(8), 2016, arXiv:1501.00102) and "sensor dropout" for the
sensors of a driving policy (G.-H. Liu, A. Siravuru, S. Prabhakar, M. Veloso, G. Kantor,
"Learning end-to-end multimodal sensor policies for autonomous navigation", CoRL 2017).

For each sample b and view k of ``z_hat [..., K, a_out]``, in training mode:

    u_bk ~ U(0, 1) iid,  d_bk = 1[u_bk < p]
    if d_b1 = ... = d_bK = 1: d_bj = 0 for one j ~ U{1..K}       (at least one view kept)
    z~_bk = (1 - d_bk) z_hat_bk + d_bk z_miss,   z_miss = MISSING_VIEW_VALUE = 0

so a view is dropped with probability ``p - p^K / K`` (``p`` up to the rare all-dropped case) and
never all K of a sample. Unlike unit dropout there is no 1 / (1 - p) rescaling: at serving time a
missing view is exactly zero and the present ones arrive unscaled, and D must see what it will
be fed. In eval mode, for ``p = 0`` and for ``K = 1`` the block is the identity and draws nothing
from any generator (so ``p = 0`` leaves every training run bit for bit as it was). The draws come
from the ``torch.Generator`` passed to the call (default: torch's global generator), on the CPU.
"""

from __future__ import annotations

from itertools import combinations
from typing import Iterator

import torch
from torch import Tensor, nn

from ..config import ConfigError

#: what the edge server feeds the decoder for a view that did not arrive (``server/core.py``)
MISSING_VIEW_VALUE = 0.0


def check_rate(p: float) -> float:
    """The drop probability, checked: a number in [0, 1)."""
    try:
        p = float(p)
    except (TypeError, ValueError):
        raise ConfigError(f"view dropout must be a number in [0, 1), got {p!r}") from None
    if not 0.0 <= p < 1.0:
        raise ConfigError(f"view dropout must be in [0, 1), got {p:g}")
    return p


def expected_drop_rate(p: float, k: int) -> float:
    """E[d_bk] of the block: ``p - p^K / K`` (0 for K = 1)."""
    return 0.0 if k < 2 else p - p ** k / k


def sample_dropped(shape: tuple[int, ...], p: float, generator: torch.Generator | None = None) -> Tensor:
    """The drop mask ``d`` of the module doc, boolean ``shape = (..., K)`` (on the CPU)."""
    k = shape[-1]
    if p <= 0.0 or k < 2:
        return torch.zeros(shape, dtype=torch.bool)
    dropped = torch.rand(shape, generator=generator) < p
    rescue = torch.randint(k, shape[:-1], generator=generator)  # drawn always: a fixed number of draws
    all_gone = dropped.all(-1)
    flat, idx = dropped.view(-1, k), rescue.view(-1)
    rows = all_gone.view(-1).nonzero().squeeze(1)
    flat[rows, idx[rows]] = False
    return dropped


def drop_views(z_hat: Tensor, dropped: Tensor) -> Tensor:
    """``z_hat [..., K, a]`` with the views where ``dropped [..., K]`` is True set to ``MISSING_VIEW_VALUE``."""
    d = dropped.to(z_hat.device).unsqueeze(-1)
    return torch.where(d, torch.full_like(z_hat, MISSING_VIEW_VALUE), z_hat)


def missing_sets(k: int, n_missing: int) -> Iterator[tuple[int, ...]]:
    """Every set of ``n_missing`` of the ``k`` devices (the combinations an evaluation averages over)."""
    return combinations(range(k), n_missing)


def mask_of(missing: tuple[int, ...], batch: int, k: int) -> Tensor:
    """The drop mask ``[batch, k]`` of devices ``missing`` gone for every sample."""
    d = torch.zeros(batch, k, dtype=torch.bool)
    d[:, list(missing)] = True
    return d


class ViewDropout(nn.Module):
    """``z~ = (1 - d) z_hat + d z_miss`` per view, ``d`` as in the module doc; identity in eval mode."""

    def __init__(self, p: float = 0.0) -> None:
        super().__init__()
        self.p = check_rate(p)

    def extra_repr(self) -> str:
        return f"p={self.p:g}"

    def forward(self, z_hat: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``z_hat [..., K, a_out]`` (received features) -> the same with views dropped (training only)."""
        if not self.training or self.p <= 0.0 or z_hat.shape[-2] < 2:
            return z_hat
        return drop_views(z_hat, sample_dropped(tuple(z_hat.shape[:-1]), self.p, generator))

"""Maximum mean discrepancy (DASEIN eq. 5-6; Gretton et al., "A Kernel Two-Sample Test", JMLR 2012)."""

from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import Tensor, nn

from .kernels import _check_2d, gaussian_kernel_matrix

__all__ = ["MMDLoss"]


class MMDLoss(nn.Module):
    r"""Squared MMD between a source and a target batch (DASEIN eq. 6).

    .. math::

        \hat d(p, q) = \Big\| \frac{1}{n_s}\sum_i \phi(x^S_i) - \frac{1}{n_t}\sum_j \phi(x^T_j) \Big\|^2_{\mathcal H}
        = \frac{1}{n_s^2}\sum_{i,j} K(x^S_i, x^S_j) + \frac{1}{n_t^2}\sum_{i,j} K(x^T_i, x^T_j)
          - \frac{2}{n_s n_t}\sum_{i,j} K(x^S_i, x^T_j)

    Note: the paper calls eq. 6 an "unbiased estimation", but eq. 6 *as written* (sums over
    all pairs including ``i == j``, normalised by ``n^2``) is the **biased V-statistic**
    ``MMD_b^2`` of Gretton et al.; the unbiased U-statistic would drop the diagonal and divide
    by ``n(n-1)``. This module implements eq. 6 as written (always ``>= 0`` for a PSD kernel).

    Kernel choice:

    * default: the DSAN multi-kernel (sum of ``kernel_num`` Gaussians, bandwidths
      ``base / kernel_mul^(kernel_num//2) * kernel_mul^i`` around the mean pairwise squared
      distance of the joint batch; see :mod:`edge_emulator.losses.kernels`);
    * ``MMDLoss(kernel_num=1, fix_sigma=s)``: the single fixed-bandwidth Gaussian of eq. 6,
      ``K(x, y) = exp(-||x - y||^2 / (2 s^2))``;
    * ``kernels=[GaussianKernel(...), ...]``: any list of kernel modules
      ``k(u [n, d]) -> [n, n]``, summed (MK-MMD style, as ``tllib`` does).

    ``forward(x_s [n_s, d], x_t [n_t, d]) -> scalar``. Inputs must be 2-D (flatten
    ``[n, K, a]`` features to ``[n, K*a]`` first).
    """

    def __init__(
        self,
        kernel_mul: float = 2.0,
        kernel_num: int = 5,
        fix_sigma: Optional[float] = None,
        kernels: Optional[Sequence[nn.Module]] = None,
    ) -> None:
        super().__init__()
        if kernel_num < 1:
            raise ValueError(f"kernel_num must be >= 1, got {kernel_num}")
        if kernel_mul <= 0:
            raise ValueError(f"kernel_mul must be > 0, got {kernel_mul}")
        if fix_sigma is not None and fix_sigma <= 0:
            raise ValueError(f"fix_sigma must be > 0, got {fix_sigma}")
        self.kernel_mul = float(kernel_mul)
        self.kernel_num = int(kernel_num)
        self.fix_sigma = fix_sigma
        self.kernels = nn.ModuleList(kernels) if kernels is not None else None
        if self.kernels is not None and len(self.kernels) == 0:
            raise ValueError("kernels must be a non-empty sequence")

    def joint_kernel(self, x_s: Tensor, x_t: Tensor) -> Tensor:
        """Kernel matrix of the joint batch ``[x_s; x_t]``, shape ``[n_s + n_t, n_s + n_t]``."""
        if self.kernels is None:
            return gaussian_kernel_matrix(x_s, x_t, self.kernel_mul, self.kernel_num, self.fix_sigma)
        total = torch.cat([x_s, x_t], dim=0)
        return sum(k(total) for k in self.kernels)  # type: ignore[return-value]

    def forward(self, x_s: Tensor, x_t: Tensor) -> Tensor:
        _check_2d("x_s", x_s)
        _check_2d("x_t", x_t)
        if x_s.shape[1] != x_t.shape[1]:
            raise ValueError(f"feature dims differ: x_s has {x_s.shape[1]}, x_t has {x_t.shape[1]}")
        if x_s.shape[0] == 0 or x_t.shape[0] == 0:
            raise ValueError("MMD needs at least one source and one target sample")
        ns = x_s.shape[0]
        k = self.joint_kernel(x_s, x_t)
        k_ss = k[:ns, :ns].mean()
        k_tt = k[ns:, ns:].mean()
        k_st = k[:ns, ns:].mean()
        return k_ss + k_tt - 2.0 * k_st

    def extra_repr(self) -> str:
        if self.kernels is not None:
            return "kernels=custom"
        return f"kernel_mul={self.kernel_mul}, kernel_num={self.kernel_num}, fix_sigma={self.fix_sigma}"

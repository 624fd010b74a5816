"""Gaussian kernels for the kernel two-sample discrepancies (MMD, LMMD).

Two flavours are provided:

* :class:`GaussianKernel` -- one Gaussian kernel, the kernel of DASEIN eq. 6,
  ``k(x, y) = exp(-||x - y||^2 / (2 sigma^2))``, with a fixed ``sigma`` or one estimated from
  the batch (Transfer-Learning-Library style: ``sigma^2 = alpha * mean ||x_i - y_j||^2``).
* :func:`gaussian_kernel_matrix` / :class:`MultipleGaussianKernel` -- the multi-kernel used by
  the DSAN / LMMD reference implementation (Zhu et al., "Deep Subdomain Adaptation Network for
  Image Classification", IEEE TNNLS 2020): a sum of ``kernel_num`` Gaussians whose bandwidths
  are spread geometrically (factor ``kernel_mul``) around the mean pairwise squared distance
  of the joint batch ``[x; y]``::

      D_ij        = ||u_i - u_j||^2,        u = [x; y],  n = n_x + n_y
      b_base      = sum_ij D_ij / (n^2 - n)                 (or 2 * fix_sigma^2)
      b_i         = b_base / kernel_mul^(kernel_num // 2) * kernel_mul^i,  i = 0..kernel_num-1
      K(u_i, u_j) = sum_i exp(-D_ij / b_i)

  The bandwidths are computed from detached distances (they are not differentiated), as in
  the reference. With ``fix_sigma`` the base bandwidth is ``2 * fix_sigma^2`` so that
  ``kernel_num=1, fix_sigma=s`` is exactly the Gaussian of eq. 6 with ``sigma_b = s``. (The
  DSAN code uses ``fix_sigma`` directly as the bandwidth ``b``; this is the only deviation.)
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor, nn

__all__ = [
    "pairwise_sq_dists",
    "multi_kernel_bandwidths",
    "gaussian_kernel_matrix",
    "GaussianKernel",
    "MultipleGaussianKernel",
]

# Floor of a data-driven bandwidth: if every point in the batch coincides the mean distance is
# 0 and exp(-0/0) would be NaN; with the floor every kernel value is exp(0) = 1 instead.
_MIN_BANDWIDTH = 1e-12


def _check_2d(name: str, t: Tensor) -> None:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != 2:
        raise ValueError(
            f"{name} must be 2-D [n, d], got shape {tuple(t.shape)}; flatten per-device "
            f"features [n, K, a] to [n, K*a] first (e.g. z.flatten(1))"
        )


def pairwise_sq_dists(x: Tensor, y: Optional[Tensor] = None) -> Tensor:
    """Squared Euclidean distances ``D_ij = ||x_i - y_j||^2`` as an ``[n_x, n_y]`` tensor.

    Uses ``||x||^2 + ||y||^2 - 2 x.y`` (memory O(n_x n_y), not O(n_x n_y d)), clamped at 0.
    With ``y=None`` the distances of ``x`` to itself, with an exactly zero diagonal.
    """
    same = y is None
    y = x if y is None else y
    _check_2d("x", x)
    _check_2d("y", y)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"feature dims differ: x has {x.shape[1]}, y has {y.shape[1]}")
    xx = x.pow(2).sum(1, keepdim=True)
    yy = y.pow(2).sum(1, keepdim=True)
    d = (xx + yy.t() - 2.0 * (x @ y.t())).clamp_min(0.0)
    if same:
        eye = torch.eye(d.shape[0], dtype=torch.bool, device=d.device)
        d = d.masked_fill(eye, 0.0)
    return d


def multi_kernel_bandwidths(
    sq_dists: Tensor,
    kernel_mul: float = 2.0,
    kernel_num: int = 5,
    fix_sigma: Optional[float] = None,
) -> Tensor:
    """DSAN bandwidths ``b_i`` (a ``[kernel_num]`` tensor) for the joint distance matrix.

    ``sq_dists`` is the square ``[n, n]`` matrix of the joint batch. Data-driven base:
    ``sum(D) / (n^2 - n)`` (the mean over off-diagonal pairs, the diagonal being 0); with
    ``fix_sigma`` the base is ``2 * fix_sigma^2``. Then
    ``b_i = base / kernel_mul^(kernel_num // 2) * kernel_mul^i``. Never differentiated.
    """
    if kernel_num < 1:
        raise ValueError(f"kernel_num must be >= 1, got {kernel_num}")
    if kernel_mul <= 0:
        raise ValueError(f"kernel_mul must be > 0, got {kernel_mul}")
    d = sq_dists.detach()
    if fix_sigma is not None:
        if fix_sigma <= 0:
            raise ValueError(f"fix_sigma must be > 0, got {fix_sigma}")
        base = torch.tensor(2.0 * float(fix_sigma) ** 2, dtype=d.dtype, device=d.device)
    else:
        n = d.shape[0]
        if d.dim() != 2 or d.shape[1] != n:
            raise ValueError(f"sq_dists must be square [n, n], got {tuple(d.shape)}")
        pairs = max(n * n - n, 1)
        base = (d.sum() / pairs).clamp_min(_MIN_BANDWIDTH)
    base = base / (kernel_mul ** (kernel_num // 2))
    mults = torch.tensor([kernel_mul**i for i in range(kernel_num)], dtype=d.dtype, device=d.device)
    return base * mults


def gaussian_kernel_matrix(
    x: Tensor,
    y: Tensor,
    kernel_mul: float = 2.0,
    kernel_num: int = 5,
    fix_sigma: Optional[float] = None,
) -> Tensor:
    """Multi-kernel matrix on the joint batch ``u = [x; y]``, shape ``[n_x + n_y, n_x + n_y]``.

    ``K_ij = sum_{i'} exp(-||u_i - u_j||^2 / b_{i'})`` with the DSAN bandwidths of
    :func:`multi_kernel_bandwidths`. Blocks: ``K[:n_x, :n_x]`` source-source,
    ``K[n_x:, n_x:]`` target-target, ``K[:n_x, n_x:]`` source-target.
    """
    _check_2d("x", x)
    _check_2d("y", y)
    total = torch.cat([x, y], dim=0)
    d = pairwise_sq_dists(total)
    bw = multi_kernel_bandwidths(d, kernel_mul, kernel_num, fix_sigma)
    return torch.exp(-d.unsqueeze(0) / bw.view(-1, 1, 1)).sum(0)


class GaussianKernel(nn.Module):
    r"""Gaussian kernel ``k(x, y) = exp(-||x - y||^2 / (2 sigma^2))`` (DASEIN eq. 6).

    Args:
        sigma: fixed bandwidth ``sigma_b``. If ``None``, estimated from the batch as
            ``sigma^2 = alpha * mean_ij ||x_i - y_j||^2`` (detached), as
            ``tllib.modules.kernels.GaussianKernel`` does.
        alpha: multiplier of the estimated ``sigma^2`` (ignored when ``sigma`` is given).

    ``forward(x [n, d], y [m, d] = x) -> [n, m]``.
    """

    def __init__(self, sigma: Optional[float] = None, alpha: float = 1.0) -> None:
        super().__init__()
        if sigma is not None and sigma <= 0:
            raise ValueError(f"sigma must be > 0, got {sigma}")
        if alpha <= 0:
            raise ValueError(f"alpha must be > 0, got {alpha}")
        self.sigma = sigma
        self.alpha = alpha

    def forward(self, x: Tensor, y: Optional[Tensor] = None) -> Tensor:
        d = pairwise_sq_dists(x, y)
        if self.sigma is not None:
            two_sigma2 = 2.0 * float(self.sigma) ** 2
        else:
            two_sigma2 = (2.0 * self.alpha * d.detach().mean()).clamp_min(_MIN_BANDWIDTH)
        return torch.exp(-d / two_sigma2)

    def extra_repr(self) -> str:
        return f"sigma={self.sigma}, alpha={self.alpha}"


class MultipleGaussianKernel(nn.Module):
    """Module form of :func:`gaussian_kernel_matrix` (DSAN multi-kernel on ``[x; y]``)."""

    def __init__(
        self, kernel_mul: float = 2.0, kernel_num: int = 5, fix_sigma: Optional[float] = None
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

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        return gaussian_kernel_matrix(x, y, self.kernel_mul, self.kernel_num, self.fix_sigma)

    def extra_repr(self) -> str:
        return f"kernel_mul={self.kernel_mul}, kernel_num={self.kernel_num}, fix_sigma={self.fix_sigma}"


def stacked_kernel_matrix(u: Tensor, kernel_mul: float = 2.0, kernel_num: int = 5,
                          fix_sigma: Optional[float] = None) -> Tensor:
    """:func:`gaussian_kernel_matrix` for ``M`` independent joint batches at once.

    ``u [M, n, d]`` (each ``u[m] = [x_m; y_m]``) -> ``[M, n, n]``; every batch gets its own DSAN
    bandwidths from its own mean pairwise distance, so ``out[m]`` equals
    ``gaussian_kernel_matrix(x_m, y_m)``. Used to train several models in one pass.
    """
    if u.dim() != 3:
        raise ValueError(f"u must be [M, n, d], got shape {tuple(u.shape)}")
    n = u.shape[1]
    sq = u.pow(2).sum(-1)
    d = (sq.unsqueeze(2) + sq.unsqueeze(1) - 2.0 * (u @ u.transpose(1, 2))).clamp_min(0.0)
    d = d.masked_fill(torch.eye(n, dtype=torch.bool, device=u.device), 0.0)
    if fix_sigma is not None:
        base = torch.full((u.shape[0],), 2.0 * float(fix_sigma) ** 2, dtype=d.dtype, device=d.device)
    else:
        base = (d.detach().sum((1, 2)) / max(n * n - n, 1)).clamp_min(_MIN_BANDWIDTH)
    base = base / (kernel_mul ** (kernel_num // 2))
    out = torch.zeros_like(d)
    for i in range(kernel_num):
        out = out + torch.exp(-d / (base * kernel_mul**i).view(-1, 1, 1))
    return out

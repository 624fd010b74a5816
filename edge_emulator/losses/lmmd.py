"""Local (class-conditional) MMD, the UDA loss of DASEIN (eq. 7 with the weights omega).

From Zhu et al., "Deep Subdomain Adaptation Network for Image Classification" (DSAN),
IEEE TNNLS 2020; used by DASEIN (Section III-A1) on the received features ``z_hat``.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .kernels import stacked_kernel_matrix

__all__ = ["LMMDLoss"]


class LMMDLoss(nn.Module):
    r"""LMMD (DASEIN eq. 7; DSAN, Zhu et al. 2020).

    .. math::

        \hat d(p, q) = \frac{1}{|\mathcal C'|}\sum_{c \in \mathcal C'} \Big[
            \sum_{i,j=1}^{n_s} \omega^{Sc}_i \omega^{Sc}_j K(z^S_i, z^S_j)
          + \sum_{i,j=1}^{n_t} \omega^{Tc}_i \omega^{Tc}_j K(z^T_i, z^T_j)
          - 2 \sum_{i=1}^{n_s}\sum_{j=1}^{n_t} \omega^{Sc}_i \omega^{Tc}_j K(z^S_i, z^T_j) \Big]

    i.e. the squared RKHS distance between the class-``c`` weighted means of source and
    target, averaged over classes. Weights (eq. of omega,
    :math:`\omega^{*c}_i = y^*_{ic} / \sum_j y^*_{jc}`):

    * source: one-hot ground truth normalised by the class count in the batch;
    * target: the softmax predictions ``p_t`` normalised per class over the batch (column
      sums), computed from ``p_t.detach()`` as in the DSAN reference. (Eq. 7 literally uses the
      one-hot predicted labels; ``soft_target=False`` gives that variant.)

    Only the classes :math:`\mathcal C'` present **both** among the source labels and among
    the target pseudo-labels ``argmax p_t`` are counted; the weights of all other classes are
    zeroed, and the sum is divided by :math:`|\mathcal C'|` (not by ``C``, unlike the literal
    ``1/C`` of eq. 7; this is what DSAN does). If no class is shared, the loss is a
    differentiable zero.

    The kernel is the DSAN multi-kernel (``kernel_mul``, ``kernel_num``, ``fix_sigma``; see
    :func:`edge_emulator.losses.kernels.gaussian_kernel_matrix`), computed on the joint batch.

    Args:
        num_classes: number of classes ``C``.
        kernel_mul, kernel_num, fix_sigma: kernel bandwidths.
        soft_target: use soft target weights (default, DSAN) or one-hot pseudo-labels.

    ``forward(z_s [n_s, d], z_t [n_t, d], y_s [n_s] long, p_t [n_t, C] probabilities)``
    returns a scalar. Inputs must be 2-D: flatten per-device ``[n, K, a]`` features to
    ``[n, K*a]`` first. ``p_t`` must be probabilities (rows summing to 1), not logits.

    Inputs may carry a leading model dimension ``M`` (``[M, n, d]``, ``[M, n]``, ``[M, n, C]``):
    the loss of ``M`` independently trained models in one call, ``[M]`` out (each its own
    bandwidths and class mask, exactly the 2-D loss of that model's batch).

    After each call, ``num_shared_classes`` holds ``|C'|`` (an int; ``[M]`` when stacked) and
    ``last_estimate`` the same distance **without** the constant ``i = j`` terms of the source-source
    and target-target blocks (each class's V-statistic turned into the U-statistic
    ``sum_{i!=j} w_i w_j K_ij / (1 - sum_i w_i^2)``): the loss itself carries
    ``sum_i w_i^2 K_ii``, about 2.7 at batch 16 even for two batches of one distribution, while
    the estimate is about 0 there and falls as the domains align. Log the estimate to follow
    alignment; the loss (its gradient is the same: the dropped terms are constants) trains.
    """

    def __init__(
        self,
        num_classes: int,
        kernel_mul: float = 2.0,
        kernel_num: int = 5,
        fix_sigma: Optional[float] = None,
        soft_target: bool = True,
    ) -> None:
        super().__init__()
        if int(num_classes) < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        if kernel_num < 1:
            raise ValueError(f"kernel_num must be >= 1, got {kernel_num}")
        if kernel_mul <= 0:
            raise ValueError(f"kernel_mul must be > 0, got {kernel_mul}")
        if fix_sigma is not None and fix_sigma <= 0:
            raise ValueError(f"fix_sigma must be > 0, got {fix_sigma}")
        self.num_classes = int(num_classes)
        self.kernel_mul = float(kernel_mul)
        self.kernel_num = int(kernel_num)
        self.fix_sigma = fix_sigma
        self.soft_target = bool(soft_target)
        self.num_shared_classes: int | Tensor = 0
        self.last_estimate: Tensor = torch.zeros(())

    def _check(self, z_s: Tensor, z_t: Tensor, y_s: Tensor, p_t: Tensor) -> None:
        for name, t in (("z_s", z_s), ("z_t", z_t)):
            if not isinstance(t, Tensor) or t.dim() not in (2, 3):
                raise ValueError(f"{name} must be [n, d] (or [M, n, d] for M stacked models), got "
                                 f"{tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__}; flatten "
                                 f"per-device features [n, K, a] to [n, K*a] first (e.g. z.flatten(1))")
        if z_s.dim() != z_t.dim() or z_s.shape[-1] != z_t.shape[-1] or z_s.shape[:-2] != z_t.shape[:-2]:
            raise ValueError(f"feature dims differ: z_s {tuple(z_s.shape)}, z_t {tuple(z_t.shape)}")
        lead = tuple(z_s.shape[:-2])
        if tuple(y_s.shape) != lead + (z_s.shape[-2],):
            raise ValueError(f"y_s must be {lead + (z_s.shape[-2],)} labels, got shape {tuple(y_s.shape)} "
                             f"(per-device features [n, K, a] must be flattened to [n, K*a] first)")
        if y_s.dtype.is_floating_point or y_s.dtype.is_complex or y_s.dtype == torch.bool:
            raise TypeError(f"y_s must hold integer class indices, got dtype {y_s.dtype}")
        if tuple(p_t.shape) != lead + (z_t.shape[-2], self.num_classes):
            raise ValueError(
                f"p_t must be [n_t, C]=[{z_t.shape[-2]}, {self.num_classes}] probabilities, "
                f"got shape {tuple(p_t.shape)}"
            )
        if y_s.numel() and (int(y_s.min()) < 0 or int(y_s.max()) >= self.num_classes):
            raise ValueError(f"y_s labels must lie in [0, {self.num_classes}), got range "
                             f"[{int(y_s.min())}, {int(y_s.max())}]")
        if p_t.numel():
            p = p_t.detach().float()
            if bool((p < 0).any()) or not torch.allclose(
                p.sum(-1), torch.ones((), dtype=p.dtype, device=p.device), atol=1e-3
            ):
                raise ValueError("p_t must be probabilities (softmax output, rows summing to 1), not logits")

    def class_weights(self, y_s: Tensor, p_t: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
        """Masked weights ``(w_s [..., n_s, C], w_t [..., n_t, C], shared [..., C] bool)``.

        Columns of classes that are not shared by ``y_s`` and ``argmax p_t`` are zero.
        """
        c = self.num_classes
        w_s = F.one_hot(y_s.long(), c).to(dtype)
        p = p_t.detach().to(dtype)
        pseudo = p.argmax(-1)
        hit_t = F.one_hot(pseudo, c).sum(-2) > 0
        w_t = p if self.soft_target else F.one_hot(pseudo, c).to(dtype)
        s_sum = w_s.sum(-2, keepdim=True)
        t_sum = w_t.sum(-2, keepdim=True)
        shared = (s_sum.squeeze(-2) > 0) & hit_t
        w_s = w_s / torch.where(s_sum > 0, s_sum, torch.ones_like(s_sum))
        w_t = w_t / torch.where(t_sum > 0, t_sum, torch.ones_like(t_sum))
        mask = shared.to(dtype).unsqueeze(-2)
        return w_s * mask, w_t * mask, shared

    def forward(self, z_s: Tensor, z_t: Tensor, y_s: Tensor, p_t: Tensor) -> Tensor:
        """Scalar for 2-D inputs; ``[M]`` (one loss per stacked model) for ``[M, n, d]`` inputs."""
        self._check(z_s, z_t, y_s, p_t)
        if z_s.dim() == 2:
            out = self.forward(z_s.unsqueeze(0), z_t.unsqueeze(0), y_s.unsqueeze(0), p_t.unsqueeze(0))
            self.last_estimate = self.last_estimate[0]
            self.num_shared_classes = int(self.num_shared_classes[0])
            return out[0]
        w_s, w_t, shared = self.class_weights(y_s, p_t, z_s.dtype)
        count = shared.sum(-1)
        self.num_shared_classes = count.detach()
        ns = z_s.shape[1]
        k = stacked_kernel_matrix(torch.cat([z_s, z_t], dim=1), self.kernel_mul, self.kernel_num, self.fix_sigma)
        k_ss, k_tt, k_st = k[:, :ns, :ns], k[:, ns:, ns:], k[:, :ns, ns:]
        # per class c: sum_ij w_ic w_jc K_ij of each block, [M, C]
        ss = (w_s * (k_ss @ w_s)).sum(1)
        tt = (w_t * (k_tt @ w_t)).sum(1)
        st = (w_s * (k_st @ w_t)).sum(1)
        denom = count.clamp_min(1).to(z_s.dtype)
        loss = (ss + tt - 2.0 * st).sum(-1) / denom
        with torch.no_grad():
            self.last_estimate = ((self._u_stat(ss, w_s, k_ss) + self._u_stat(tt, w_t, k_tt) - 2.0 * st).sum(-1)
                                  / denom)
        return loss

    @staticmethod
    def _u_stat(block: Tensor, w: Tensor, k: Tensor) -> Tensor:
        """``block`` without its i = j terms, renormalised: (sum_{i!=j} w_i w_j K_ij) / (1 - sum_i w_i^2).

        The V-statistic keeps sum_i w_i^2 K_ii, a constant (K_ii = kernel_num) that does not
        measure any distance; without it two batches of one distribution give about 0. A class
        with a single sample in the batch has no i != j pair and contributes 0 to this estimate.
        """
        w2 = (w * w).sum(1)
        diag = (w * w * torch.diagonal(k, dim1=1, dim2=2).unsqueeze(-1)).sum(1)
        off = 1.0 - w2
        return torch.where(off > 1e-6, (block - diag) / off.clamp_min(1e-6), torch.zeros_like(block))

    def extra_repr(self) -> str:
        return (f"num_classes={self.num_classes}, kernel_mul={self.kernel_mul}, "
                f"kernel_num={self.kernel_num}, fix_sigma={self.fix_sigma}, soft_target={self.soft_target}")

"""Domain-adversarial training (DANN baseline of DASEIN Section IV).

Ganin et al., "Domain-Adversarial Training of Neural Networks", JMLR 2016; the module layout
follows ``tllib.modules.grl`` and ``tllib.alignment.dann`` (Transfer-Learning-Library).
"""

from __future__ import annotations

import math
from typing import Any, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd import Function

__all__ = [
    "GradientReverseFunction",
    "GradientReverseLayer",
    "WarmStartGradientReverseLayer",
    "DomainDiscriminator",
    "DomainAdversarialLoss",
]


class GradientReverseFunction(Function):
    r"""Identity forward, ``-coeff * grad`` backward: :math:`R(x) = x`, :math:`dR/dx = -\lambda I`."""

    @staticmethod
    def forward(ctx: Any, input: Tensor, coeff: float = 1.0) -> Tensor:  # noqa: A002
        ctx.coeff = float(coeff)
        return input.view_as(input) * 1.0

    @staticmethod
    def backward(ctx: Any, grad_output: Tensor) -> tuple[Tensor, None]:
        return grad_output.neg() * ctx.coeff, None


class GradientReverseLayer(nn.Module):
    """Gradient reversal layer with a constant coefficient ``coeff`` (``lambda`` of DANN)."""

    def __init__(self, coeff: float = 1.0) -> None:
        super().__init__()
        self.coeff = float(coeff)

    def forward(self, input: Tensor) -> Tensor:  # noqa: A002
        return GradientReverseFunction.apply(input, self.coeff)

    def extra_repr(self) -> str:
        return f"coeff={self.coeff}"


class WarmStartGradientReverseLayer(nn.Module):
    r"""Gradient reversal layer whose coefficient warms up from ``lo`` to ``hi``.

    .. math::

        \lambda(i) = \frac{2 (hi - lo)}{1 + \exp(-\alpha\, i / N)} - (hi - lo) + lo

    with ``i`` the iteration counter and ``N = max_iters`` (DANN: ``alpha = 10``, ``lo = 0``,
    ``hi = 1`` gives ``2 / (1 + exp(-10 p)) - 1``, ``p = i / N``). ``lambda(0) = lo`` and
    ``lambda -> hi`` as ``i / N -> infinity`` (at ``i = N`` it is
    ``(hi - lo) tanh(alpha / 2) + lo``).

    Call :meth:`step` once per iteration, or pass ``auto_step=True`` to step on every forward.
    """

    def __init__(
        self,
        alpha: float = 10.0,
        lo: float = 0.0,
        hi: float = 1.0,
        max_iters: int = 1000,
        auto_step: bool = False,
    ) -> None:
        super().__init__()
        if max_iters <= 0:
            raise ValueError(f"max_iters must be > 0, got {max_iters}")
        self.alpha = float(alpha)
        self.lo = float(lo)
        self.hi = float(hi)
        self.max_iters = int(max_iters)
        self.auto_step = bool(auto_step)
        self.iter_num = 0

    @property
    def coeff(self) -> float:
        """The coefficient at the current iteration."""
        span = self.hi - self.lo
        return 2.0 * span / (1.0 + math.exp(-self.alpha * self.iter_num / self.max_iters)) - span + self.lo

    def forward(self, input: Tensor) -> Tensor:  # noqa: A002
        coeff = self.coeff
        if self.auto_step:
            self.step()
        return GradientReverseFunction.apply(input, coeff)

    def step(self) -> None:
        """Advance the iteration counter by one."""
        self.iter_num += 1

    def extra_repr(self) -> str:
        return (f"alpha={self.alpha}, lo={self.lo}, hi={self.hi}, max_iters={self.max_iters}, "
                f"auto_step={self.auto_step}, iter_num={self.iter_num}")


class DomainDiscriminator(nn.Sequential):
    """Domain classifier: ``Linear(in, h) - ReLU - Dropout - Linear(h, h) - ReLU - Dropout - Linear(h, 1)``.

    Outputs one logit per sample (``[n, 1]``): source = 1, target = 0 (no sigmoid; use
    BCE-with-logits). As the non-batch-norm ``tllib`` DomainDiscriminator.
    """

    def __init__(self, in_features: int, hidden: int = 256, dropout: float = 0.5) -> None:
        if in_features < 1 or hidden < 1:
            raise ValueError(f"in_features and hidden must be >= 1, got {in_features}, {hidden}")
        super().__init__(
            nn.Linear(in_features, hidden),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(hidden, hidden),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(hidden, 1),
        )
        self.in_features = int(in_features)


class DomainAdversarialLoss(nn.Module):
    r"""DANN domain-adversarial loss.

    .. math::

        \mathcal L_{adv} = \tfrac12 \Big[ \mathrm{BCE}(D(R(f_s)), 1) + \mathrm{BCE}(D(R(f_t)), 0) \Big]

    with ``D`` the domain discriminator (logits) and ``R`` the gradient reversal layer: the
    discriminator minimises this loss while the features upstream of ``R`` receive the
    reversed gradient, i.e. maximise it. Each BCE is averaged over its own domain's batch
    (so ``n_s`` and ``n_t`` may differ).

    Args:
        discriminator: maps ``[n, d]`` features to ``[n, 1]`` (or ``[n]``) logits.
        grl: the reversal layer; default ``WarmStartGradientReverseLayer(alpha=10, lo=0,
            hi=1, max_iters=1000, auto_step=True)`` (as ``tllib``).

    After each forward, ``domain_accuracy`` holds the discriminator's accuracy (a float in
    ``[0, 1]``, the mean of the source and the target accuracies; logit > 0 means source).
    """

    def __init__(self, discriminator: nn.Module, grl: Optional[nn.Module] = None) -> None:
        super().__init__()
        self.discriminator = discriminator
        self.grl = grl if grl is not None else WarmStartGradientReverseLayer(
            alpha=10.0, lo=0.0, hi=1.0, max_iters=1000, auto_step=True
        )
        self.domain_accuracy: float = float("nan")

    def forward(self, f_s: Tensor, f_t: Tensor) -> Tensor:
        """Scalar for ``[n, d]`` features; ``[M]`` for ``[M, n, d]`` (M stacked models, each with its
        own discriminator: ``discriminator`` must then map ``[M, n, d]`` to ``[M, n, 1]``)."""
        if f_s.dim() not in (2, 3) or f_s.dim() != f_t.dim():
            raise ValueError(f"features must be 2-D [n, d], got {tuple(f_s.shape)} and {tuple(f_t.shape)}")
        if f_s.shape[-2] == 0 or f_t.shape[-2] == 0:
            raise ValueError("DomainAdversarialLoss needs at least one source and one target sample")
        ns, nt = f_s.shape[-2], f_t.shape[-2]
        d = self.discriminator(self.grl(torch.cat([f_s, f_t], dim=-2)))
        d = d.reshape(*f_s.shape[:-2], -1)
        if d.shape[-1] != ns + nt:
            raise ValueError(f"discriminator must output one logit per sample, got {d.shape[-1]} "
                             f"for {ns + nt} samples")
        d_s, d_t = d[..., :ns], d[..., ns:]
        loss_s = F.binary_cross_entropy_with_logits(d_s, torch.ones_like(d_s), reduction="none").mean(-1)
        loss_t = F.binary_cross_entropy_with_logits(d_t, torch.zeros_like(d_t), reduction="none").mean(-1)
        with torch.no_grad():
            acc = 0.5 * ((d_s > 0).float().mean(-1) + (d_t <= 0).float().mean(-1))
        self.domain_accuracy = float(acc) if acc.dim() == 0 else acc
        return 0.5 * (loss_s + loss_t)

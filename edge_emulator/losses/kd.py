"""Confidence-masked knowledge distillation (DASEIN Section III-A2, eq. of m and the KD distance)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["confidence_mask", "MaskedDistillationLoss"]

_DIRECTIONS = ("hinton", "paper")


def confidence_mask(p_tc: Tensor, epsilon: float = 0.6) -> Tensor:
    r"""DASEIN mask ``m``: ``m_i = 1`` iff :math:`\max_c \hat p_{tc, i, c} > \epsilon` (strictly).

    ``p_tc`` is ``[n, C]`` teacher probabilities; returns a ``[n]`` bool tensor. Samples whose
    maximum probability is at or below ``epsilon`` are dropped.
    """
    if p_tc.dim() != 2:
        raise ValueError(f"p_tc must be [n, C] probabilities, got shape {tuple(p_tc.shape)}")
    if p_tc.shape[0] == 0:
        return torch.zeros(0, dtype=torch.bool, device=p_tc.device)
    return p_tc.detach().max(dim=1).values > epsilon


class MaskedDistillationLoss(nn.Module):
    r"""KD loss on the confident target samples (DASEIN step 2, the third term of ``L_2``).

    With ``p_tc = softmax(teacher_logits)`` (detached), ``p_st = softmax(student_logits)`` and
    the mask :math:`m_i = [\max_c p_{tc,i,c} > \epsilon]` (:func:`confidence_mask`):

    * ``direction="hinton"`` (default, the usual KD; Hinton et al. 2015):
      :math:`d_i = -\sum_c p_{tc,i,c} \log p_{st,i,c}`, the cross-entropy of the student to the
      teacher's soft label;
    * ``direction="paper"``: DASEIN's literal equation
      :math:`d_i = -\sum_c p_{st,i,c} \log p_{tc,i,c}`. Being linear in ``p_st`` it pushes the
      student towards the one-hot of the teacher's argmax rather than to ``p_tc``.

    The loss is :math:`\frac{1}{\sum_i m_i} \sum_i m_i d_i`, and a differentiable zero when
    no sample is kept. Logs come from ``log_softmax`` (numerically safe); the inputs may be
    logits or log-probabilities (``log_softmax`` of log-probabilities is the identity), not
    probabilities.

    ``forward(student_logits [n, C], teacher_logits [n, C]) -> scalar``. After each call,
    ``kept_fraction`` (float in ``[0, 1]``), ``num_kept`` (int) and ``last_mask`` (``[n]``
    bool) describe the mask, for logging (tensors with a leading ``M`` when stacked).
    """

    def __init__(self, epsilon: float = 0.6, direction: str = "hinton") -> None:
        super().__init__()
        if direction not in _DIRECTIONS:
            raise ValueError(f"direction must be one of {_DIRECTIONS}, got {direction!r}")
        if not 0.0 <= epsilon < 1.0:
            raise ValueError(f"epsilon must lie in [0, 1), got {epsilon}")
        self.epsilon = float(epsilon)
        self.direction = direction
        self.kept_fraction: float = float("nan")
        self.num_kept: int = 0
        self.last_mask: Tensor | None = None

    def forward(self, student_logits: Tensor, teacher_logits: Tensor) -> Tensor:
        """Scalar for ``[n, C]`` logits; ``[M]`` (one loss per stacked model) for ``[M, n, C]``."""
        if student_logits.dim() not in (2, 3) or student_logits.shape != teacher_logits.shape:
            raise ValueError(
                f"student and teacher logits must both be [n, C] (or [M, n, C]) of the same shape, got "
                f"{tuple(student_logits.shape)} and {tuple(teacher_logits.shape)}"
            )
        if student_logits.dim() == 2:
            out = self.forward(student_logits.unsqueeze(0), teacher_logits.unsqueeze(0))
            self.last_mask = self.last_mask[0]
            self.num_kept = int(self.num_kept[0])
            self.kept_fraction = float(self.kept_fraction[0])
            return out[0]
        log_p_tc = F.log_softmax(teacher_logits.detach(), dim=-1)
        p_tc = log_p_tc.exp()
        mask = p_tc.max(dim=-1).values > self.epsilon  # confidence_mask, per model
        n = mask.shape[1]
        kept = mask.sum(1)
        self.last_mask = mask
        self.num_kept = kept
        self.kept_fraction = kept.to(student_logits.dtype) / n if n else torch.zeros_like(kept, dtype=torch.float)
        log_p_st = F.log_softmax(student_logits, dim=-1)
        if self.direction == "hinton":
            per_sample = -(p_tc * log_p_st).sum(-1)
        else:
            per_sample = -(log_p_st.exp() * log_p_tc).sum(-1)
        m = mask.to(per_sample.dtype)
        return (per_sample * m).sum(1) / kept.clamp_min(1).to(per_sample.dtype)

    def extra_repr(self) -> str:
        return f"epsilon={self.epsilon}, direction={self.direction!r}"

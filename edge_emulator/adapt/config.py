"""Hyper-parameters of the adaptation methods (paper Table II plus the step-2 settings)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from ..config import ConfigError, TrainConfig

KD_DIRECTIONS = ("hinton", "paper")


@dataclass
class AdaptConfig(TrainConfig):
    """TrainConfig (SGD, batch 16, E = 100, lr 1e-2 heads / 1e-3 backbone, annealing) plus:

    * ``lambda_uda`` (lambda of L_1, 0.1), ``lambda1`` / ``lambda2`` (L_2, 0.1 / 0.5);
    * ``finetune_epochs`` E_f (None: 20 analog, 10 digital), ``epsilon`` (KD mask, 0.6),
      ``kd_direction`` (``hinton`` = -sum p_tc log p_st, ``paper`` = -sum p_st log p_tc);
    * ``snr_target``: the deployment SNR (dB, one per device; None = the source SNR);
    * ``dann_weight``: weight of the adversarial loss (the GRL warms its coefficient up 0 -> 1);
    * ``eval_every``: target-accuracy curve every N epochs (0 = never; reporting only).
    * ``grad_clip_s2``: global gradient-norm clip of step 2 (None: off). At a low target SNR the
      received features carry noise of variance 10^(-SNR/10) per entry, so the decoder's
      gradients grow with the noise std: measured on PACS photo (source labels only) the
      gradient norm of the step-1 model is ~0.1-0.8 at 5 dB but ~40 at -15 dB and ~80 at -20 dB,
      and step 2 at the paper's learning rate diverged at -20 dB (source CE 1e4). Clipping at
      1.0 (the scale of the stable 5 dB regime) keeps the paper's learning rate otherwise.
    * ``val_fraction`` is 0 here: the harness splits the source before calling a method.
    """

    lambda_uda: float = 0.1
    lambda1: float = 0.1
    lambda2: float = 0.5
    finetune_epochs: Optional[int] = None
    epsilon: float = 0.6
    kd_direction: str = "hinton"
    snr_target: Optional[list[float]] = None
    dann_weight: float = 1.0
    eval_every: int = 1
    grad_clip_s2: Optional[float] = 1.0
    extra: dict = field(default_factory=dict)

    def validate(self) -> None:
        super().validate()
        if self.kd_direction not in KD_DIRECTIONS:
            raise ConfigError(f"unknown KD direction {self.kd_direction!r}; choose hinton or paper")
        if not (0.0 <= self.epsilon < 1.0):
            raise ConfigError(f"epsilon must be in [0, 1), got {self.epsilon}")
        if self.grad_clip_s2 is not None and self.grad_clip_s2 <= 0:
            raise ConfigError(f"grad_clip_s2 must be > 0 or None, got {self.grad_clip_s2}")
        if self.finetune_epochs is not None and self.finetune_epochs < 1:
            raise ConfigError(f"finetune epochs must be >= 1, got {self.finetune_epochs}")
        for name in ("lambda_uda", "lambda1", "lambda2", "dann_weight"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")

    def e_f(self, channel: str) -> int:
        """E_f: 20 for the analog link, 10 for the digital one (Sec. IV-C1), unless set."""
        if self.finetune_epochs is not None:
            return int(self.finetune_epochs)
        return 10 if channel == "digital" else 20

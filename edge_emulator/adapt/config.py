"""Hyper-parameters of the adaptation methods (paper Table II plus the step-2 settings)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from ..config import ConfigError, TrainConfig

KD_DIRECTIONS = ("hinton", "paper")
STEPS_PER_EPOCH = ("source", "max")

#: Named settings of step 1 (and the KD distance). A flag given with a preset overrides it.
#: * ``paper``: the paper literally (Table II: lambda 0.1, batch 16, E 100, one pass over the
#:   source an epoch; its own KD distance as printed, -sum p_st log p_tc; 10 % of the source
#:   held out to report source accuracy).
#: * ``dsan``: the defaults of the DSAN reference implementation (Zhu et al., TNNLS 2020;
#:   easezyc/deep-transfer-learning ``DSAN/main.py``: LMMD weight 0.5, batch 32 source + 32 target)
#:   with 30 epochs of max(n_s, n_t) // 32 steps and every source image used for training.
#: The defaults of ``edge-emu adapt`` and of the adaptation service (README states the rule):
#: label-free selection (``--select auto``) over the dsan preset if it meets its accuracy target
#: on PACS, else the specification itself (``--preset paper``, no selection).
DEFAULT_PRESET = "dsan"
DEFAULT_SELECT: str | None = "auto"

PRESETS: dict[str, dict] = {
    "paper": {"lambda_uda": 0.1, "batch_size": 16, "epochs": 100, "steps_per_epoch": "source",
              "val_fraction": 0.1, "kd_direction": "paper"},
    "dsan": {"lambda_uda": 0.5, "batch_size": 32, "epochs": 30, "steps_per_epoch": "max", "val_fraction": 0.0,
             "kd_direction": "hinton"},
}


@dataclass
class AdaptConfig(TrainConfig):
    """TrainConfig (SGD, batch 16, E = 100, lr 1e-2 heads / 1e-3 backbone, annealing) plus:

    * ``lambda_uda`` (lambda of L_1, 0.1), ``lambda1`` / ``lambda2`` (L_2, 0.1 / 0.5);
    * ``finetune_epochs`` E_f (None: 20 analog, 10 digital), ``epsilon`` (KD mask, 0.6),
      ``kd_direction`` (``hinton`` = -sum p_tc log p_st, ``paper`` = -sum p_st log p_tc);
    * ``snr_target``: the deployment SNR (dB, one per device; None = the source SNR);
    * ``dann_weight``: weight of the adversarial loss (the GRL warms its coefficient up 0 -> 1);
    * ``grad_clip_s2``: global gradient-norm clip of step 2 (None: off). At a low target SNR the
      received features carry noise of variance 10^(-SNR/10) per entry, so the decoder's
      gradients grow with the noise std: measured on PACS photo (source labels only) the
      gradient norm of the step-1 model is ~0.1-0.8 at 5 dB but ~40 at -15 dB and ~80 at -20 dB,
      and step 2 at the paper's learning rate diverged at -20 dB (source CE 1e4). Clipping at
      1.0 (the scale of the stable 5 dB regime) keeps the paper's learning rate otherwise.
    * ``steps_per_epoch``: ``source`` (n_s // B, the paper) or ``max`` (max(n_s, n_t) // B, DSAN);
    * ``eval_draws``: reported accuracy = mean over this many channel-noise draws of the test set;
    * ``val_fraction``: the share of the labeled source held out (source accuracy, validators).
    """

    lambda_uda: float = 0.1
    lambda1: float = 0.1
    lambda2: float = 0.5
    finetune_epochs: Optional[int] = None
    epsilon: float = 0.6
    kd_direction: str = "hinton"
    snr_target: Optional[list[float]] = None
    dann_weight: float = 1.0
    grad_clip_s2: Optional[float] = 1.0
    steps_per_epoch: str = "source"
    eval_draws: int = 3
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_preset(cls, name: str, **overrides) -> "AdaptConfig":
        """The preset's settings, then ``overrides`` (those not None) on top."""
        if name not in PRESETS:
            raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
        values = {**PRESETS[name], **{k: v for k, v in overrides.items() if v is not None}}
        cfg = cls(**values)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        super().validate()
        if self.kd_direction not in KD_DIRECTIONS:
            raise ConfigError(f"unknown KD direction {self.kd_direction!r}; choose hinton or paper")
        if not (0.0 <= self.epsilon < 1.0):
            raise ConfigError(f"epsilon must be in [0, 1), got {self.epsilon}")
        if self.grad_clip_s2 is not None and self.grad_clip_s2 <= 0:
            raise ConfigError(f"grad_clip_s2 must be > 0 or None, got {self.grad_clip_s2}")
        if self.steps_per_epoch not in STEPS_PER_EPOCH:
            raise ConfigError(f"steps per epoch must be source or max, got {self.steps_per_epoch!r}")
        if self.eval_draws < 1:
            raise ConfigError(f"eval draws must be >= 1, got {self.eval_draws}")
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

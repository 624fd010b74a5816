"""Fixed per-device feature standardisation between E_SRE and E_CCE.

f' = (f - mu_k) / sigma_k, with mu_k, sigma_k the per-dimension mean and standard deviation of
device k's backbone features over the labeled source training set, frozen afterwards.

Why: the features of a randomly initialised backbone (the only backbone a fresh install has
without downloadable weights) are dominated by one common component; after E_CCE's unit-power
normalisation the class information left is tiny, and SGD at the paper's learning rate cannot fit
even the source domain (measured: 30 % train accuracy on 6 classes). Standardising fixes it.
With ImageNet weights the features are already well conditioned and the block is off by
default, so the paper's E_CCE = ReLU + Linear is used unchanged. The statistics never see the
target domain: they are part of the source model, and adaptation does not change them.
"""

from __future__ import annotations

import torch
from torch import nn


class FeatureNormalizer(nn.Module):
    def __init__(self, num_devices: int, a_in: int, enabled: bool = False) -> None:
        super().__init__()
        self.enabled = enabled
        self.register_buffer("mean", torch.zeros(num_devices, a_in))
        self.register_buffer("std", torch.ones(num_devices, a_in))
        self.register_buffer("fitted", torch.tensor(0, dtype=torch.uint8))

    @torch.no_grad()
    def fit(self, f: torch.Tensor, eps: float = 1e-3) -> None:
        """Estimate the statistics from source features [N, K, a_in]."""
        if not self.enabled:
            return
        f = f.to(self.mean.device, torch.float32)
        self.mean.copy_(f.mean(0))
        self.std.copy_(f.std(0).clamp_min(eps))
        self.fitted.fill_(1)

    def forward(self, f: torch.Tensor, device: int | None = None) -> torch.Tensor:
        """[B, K, a_in] (all devices) or [B, a_in] with ``device`` set -> standardised."""
        if not self.enabled:
            return f
        if not int(self.fitted):
            raise RuntimeError("feature standardisation is enabled but not fitted: call "
                               "system.normalizer.fit(source_features [N, K, a_in]) before training")
        if device is None:
            return (f - self.mean) / self.std
        return (f - self.mean[device]) / self.std[device]

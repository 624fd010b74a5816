"""D, the edge server's decoder (paper eq. 4, Table I).

p_hat = softmax(D(z_hat)), z_hat = [z_hat^1, ..., z_hat^K] concatenated in device order;
D = Linear(K * a_out, 256) -> ReLU -> Linear(256, C). The module returns logits; callers take
softmax (or log-softmax inside the losses) for probabilities.
"""

from __future__ import annotations

import torch
from torch import nn


class Decoder(nn.Module):
    def __init__(self, num_devices: int, a_out: int, num_classes: int, hidden: int = 256) -> None:
        super().__init__()
        self.num_devices, self.a_out = num_devices, a_out
        self.net = nn.Sequential(nn.Linear(num_devices * a_out, hidden), nn.ReLU(), nn.Linear(hidden, num_classes))

    def forward(self, z_hat: torch.Tensor) -> torch.Tensor:
        """[B, K, a_out] received features -> [B, C] logits."""
        if z_hat.dim() != 3 or z_hat.shape[1:] != (self.num_devices, self.a_out):
            raise ValueError(f"expected received features [B, {self.num_devices}, {self.a_out}], got {tuple(z_hat.shape)}")
        return self.net(z_hat.flatten(1))

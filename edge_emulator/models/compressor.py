"""E_CCE, the compress and channel encoder (paper eq. 2, Table I).

z^k = E_CCE^k(f^k) = Linear(ReLU(f^k)), a_in -> a_out, CR = a_out / a_in. Each device k owns its
own compressor. The output is normalised to unit average transmit power per sample
(mean over the a_out entries of z^2 equals 1, "we normalize the output of the semantic
compressor to limit the transmit power to 1", Sec. IV-A2), which fixes the SNR convention of
the channel blocks. For the digital link the normalised output is then bounded by tanh into
(z_min, z_max) = (-1, 1) before the ADC (Sec. "Digital semantic transceivers").
"""

from __future__ import annotations

import torch
from torch import nn


def normalize_power(z: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Scale each vector (last dim) to mean power 1: z * sqrt(a / ||z||^2)."""
    power = z.pow(2).mean(dim=-1, keepdim=True)
    return z * torch.rsqrt(power + eps)


class Compressor(nn.Module):
    """One device's E_CCE: ReLU -> Linear(a_in, a_out) -> unit power [-> tanh for digital]."""

    def __init__(self, a_in: int, a_out: int, bounded: bool = False) -> None:
        super().__init__()
        self.linear = nn.Linear(a_in, a_out)
        self.bounded = bounded

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        z = normalize_power(self.linear(torch.relu(f)))
        return torch.tanh(z) if self.bounded else z


class DeviceCompressors(nn.Module):
    """The K devices' compressors; maps [B, K, a_in] -> [B, K, a_out] in device order."""

    def __init__(self, num_devices: int, a_in: int, a_out: int, bounded: bool = False) -> None:
        super().__init__()
        self.devices = nn.ModuleList(Compressor(a_in, a_out, bounded) for _ in range(num_devices))

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        if f.dim() != 3 or f.shape[1] != len(self.devices):
            raise ValueError(f"expected features [B, {len(self.devices)}, a_in], got {tuple(f.shape)}")
        return torch.stack([c(f[:, k]) for k, c in enumerate(self.devices)], dim=1)

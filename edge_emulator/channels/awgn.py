"""Additive white Gaussian noise links (paper eq. 3, and eq. 20 for the modem path).

SNR convention (docs/ARCHITECTURE.md): SNR is in dB, one float for all links or one per
device, and the transmitted signal has unit average power, so the noise power of a link at
``s`` dB is ``10 ** (-s / 10)``:

* analog link (:class:`AWGNChannel`): per *real* sample, ``z_hat = z + n``, ``n ~ N(0, N0)``;
* modem link (:class:`ComplexAWGN`): per *complex* symbol of unit energy, ``SNR = Es/N0``,
  ``n ~ CN(0, N0)``, i.e. ``N0/2`` on each of I and Q.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

SNR = float | Sequence[float] | Tensor


def snr_db_to_noise_var(snr_db: SNR) -> Tensor:
    """Noise power of a unit-power link at ``snr_db`` dB: ``10 ** (-snr_db / 10)`` (float64)."""
    return torch.pow(10.0, -torch.as_tensor(snr_db, dtype=torch.float64) / 10.0)


def snr_vector(snr_db: SNR, num_devices: int) -> Tensor:
    """Per-device SNRs in dB as a float64 ``[K]`` tensor; a scalar applies to every device."""
    if num_devices < 1:
        raise ValueError(f"num_devices must be >= 1, got {num_devices}")
    snr = torch.as_tensor(snr_db, dtype=torch.float64).detach().flatten().cpu()
    if torch.as_tensor(snr_db).dim() == 0:
        snr = snr.expand(num_devices).clone()
    elif snr.numel() != num_devices:
        raise ValueError(f"expected one SNR or {num_devices} per-device SNRs, got {snr.numel()}")
    # +inf dB is the ideal (noiseless) link; NaN and -inf are meaningless.
    if torch.isnan(snr).any() or (snr == float("-inf")).any():
        raise ValueError(f"SNR values must be dB numbers (or +inf for a noiseless link), got {snr.tolist()}")
    return snr


def randn_like(x: Tensor, generator: torch.Generator | None) -> Tensor:
    """Standard normal noise shaped like real ``x``, drawn from ``generator`` if given.

    The generator may live on another device than ``x`` (e.g. a CPU generator for a CUDA
    tensor): noise is drawn where the generator lives, then moved.
    """
    if generator is None:
        return torch.randn(x.shape, dtype=x.dtype, device=x.device)
    noise = torch.randn(x.shape, dtype=x.dtype, device=generator.device, generator=generator)
    return noise.to(x.device)


class _PerDeviceNoise(nn.Module):
    """Holds the per-device SNR (dB) and noise power as ``[K]`` buffers; checks ``z``'s K.

    The buffers are non-persistent: the SNR is a property of the physical link set by
    configuration or :meth:`set_snr`, not a learned state to be restored from a checkpoint.
    """

    def __init__(self, snr_db: SNR, num_devices: int, generator: torch.Generator | None = None):
        super().__init__()
        self.num_devices = int(num_devices)
        self.generator = generator
        snr = snr_vector(snr_db, self.num_devices)
        self.register_buffer("snr_db", snr.float(), persistent=False)
        self.register_buffer("noise_var", snr_db_to_noise_var(snr).float(), persistent=False)

    def set_snr(self, snr_db: SNR) -> None:
        """Change the SNR of all links (float) or of each link (``K`` floats), in place."""
        snr = snr_vector(snr_db, self.num_devices)
        self.snr_db.copy_(snr)
        self.noise_var.copy_(snr_db_to_noise_var(snr))

    def _check(self, z: Tensor) -> None:
        if z.dim() < 2 or z.shape[1] != self.num_devices:
            raise ValueError(
                f"expected input [B, {self.num_devices}, ...], got shape {tuple(z.shape)}"
            )

    def _std(self, z: Tensor) -> Tensor:
        """Noise std per device, shaped ``[1, K, 1, ...]`` to broadcast over ``z``."""
        std = self.noise_var.to(device=z.device, dtype=z.real.dtype).sqrt()
        return std.view(1, -1, *([1] * (z.dim() - 2)))

    def extra_repr(self) -> str:
        snrs = [round(s, 2) for s in self.snr_db.tolist()]
        return f"num_devices={self.num_devices}, snr_db={snrs}"


class AWGNChannel(_PerDeviceNoise):
    """Analog AWGN link of eq. 3: ``z_hat^k = z^k + n^k``, ``n^k ~ N(0, sigma_k I)``.

    ``forward(z [B, K, a]) -> [B, K, a]``. Device ``k`` (dim 1) gets real noise of variance
    ``sigma_k = 10 ** (-SNR_k / 10)`` per real sample, which makes ``SNR_k`` the true SNR for
    the unit-power ``z`` the compressor emits. Noise is added in train *and* eval mode: it is
    the physical link, not a regulariser. Pass ``generator`` for reproducible noise.
    """

    def forward(self, z: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``generator`` (this call's noise; default the block's own, else the global RNG)."""
        self._check(z)
        return z + self._std(z) * randn_like(z, generator or self.generator)


class ComplexAWGN(_PerDeviceNoise):
    """Complex AWGN for unit-energy symbols (paper eq. 20): ``y = x + n``, ``n ~ CN(0, N0)``.

    ``N0 = 10 ** (-SNR_k / 10)`` on device ``k`` (dim 1 of ``x [B, K, n]``), split as ``N0/2``
    per real dimension, so that ``SNR = Es/N0`` with ``Es = 1``.
    """

    def forward(self, x: Tensor, generator: torch.Generator | None = None) -> Tensor:
        if not x.is_complex():
            raise ValueError(f"ComplexAWGN expects complex symbols, got dtype {x.dtype}")
        self._check(x)
        re = x.real
        std = self._std(x) / math.sqrt(2.0)
        g = generator or self.generator
        noise = torch.complex(randn_like(re, g), randn_like(re, g))
        return x + std * noise

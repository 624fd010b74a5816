"""Additive white Gaussian noise links (paper eq. 3, and eq. 20 for the modem path).

SNR convention (docs/ARCHITECTURE.md): SNR is in dB, one float for all links or one per
device, and the transmitted signal has unit average power, so the noise power of a link at
``s`` dB is ``10 ** (-s / 10)``:

* analog link (:class:`AWGNChannel`): per *real* sample, ``z_hat = z + n``, ``n ~ N(0, N0)``;
* modem link (:class:`ComplexAWGN`): per *complex* symbol of unit energy, ``SNR = Es/N0``,
  ``n ~ CN(0, N0)``, i.e. ``N0/2`` on each of I and Q.

The blocks are stateless (Sionna style): the SNR and the ``torch.Generator`` go into every call,
``AWGNChannel(K)(z, snr_db=[5, 0, -2, 0], generator=g)``, so the SNR a caller passes is the SNR of
the noise, with nothing stored in between.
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


def noise_power(snr_db: SNR, shape: Sequence[int], dtype: torch.dtype = torch.float32,
                device: torch.device | str | None = None) -> Tensor:
    """Noise power ``N0 = 10 ** (-snr_db / 10)`` broadcast to the links ``shape = [..., B, K]``.

    ``snr_db``: a float, K floats, or a tensor broadcastable to ``shape`` (per frame, per model);
    ``+inf`` is a noiseless link; NaN and ``-inf`` are refused (ValueError, one line).
    """
    snr = torch.as_tensor(snr_db, dtype=torch.float64).detach().cpu()
    if torch.isnan(snr).any() or (snr == float("-inf")).any():
        raise ValueError(f"SNR values must be dB numbers (or +inf for a noiseless link), got {snr.flatten().tolist()[:8]}")
    try:
        n0 = torch.broadcast_to(torch.pow(10.0, -snr / 10.0), tuple(shape))
    except RuntimeError:
        raise ValueError(f"SNR of shape {tuple(snr.shape)} ({snr.flatten().tolist()[:8]}) does not fit links of shape "
                         f"{tuple(shape)} [..., B, K]: give one SNR or one per link") from None
    return n0.to(device=device, dtype=dtype)


class _PerDeviceNoise(nn.Module):
    """Stateless noise block: holds only the number of links K (to check ``z``'s dim 1).

    The SNR is the state of the physical link, not of the block: every call takes it
    (``snr_db``: one float, ``[K]``, or any shape broadcastable to ``z.shape[:-1]``, e.g. ``[B, K]``
    per frame) and the ``generator`` its noise comes from (None: torch's global RNG).
    """

    def __init__(self, num_devices: int | None = None):
        super().__init__()
        if num_devices is not None and num_devices < 1:
            raise ValueError(f"num_devices must be >= 1, got {num_devices}")
        self.num_devices = None if num_devices is None else int(num_devices)

    def _check(self, z: Tensor) -> None:
        if z.dim() < 2 or (self.num_devices is not None and z.shape[-2] != self.num_devices):
            raise ValueError(
                f"expected input [B, {self.num_devices}, ...], got shape {tuple(z.shape)}"
            )

    @staticmethod
    def _std(z: Tensor, snr_db: SNR) -> Tensor:
        """Noise std per link (and frame), shaped ``[..., B, K, 1]`` to broadcast over ``z``."""
        return noise_power(snr_db, z.shape[:-1], z.real.dtype, z.device).sqrt().unsqueeze(-1)

    @staticmethod
    def _no_gains(gains) -> None:
        if gains is not None:
            raise ValueError("an AWGN link has no fading gains: build a fading block (--fading) to pass gains")

    def extra_repr(self) -> str:
        return f"num_devices={self.num_devices}"


class AWGNChannel(_PerDeviceNoise):
    """Analog AWGN link of eq. 3: ``z_hat^k = z^k + n^k``, ``n^k ~ N(0, sigma_k I)``.

    ``forward(z [B, K, a], snr_db, generator) -> [B, K, a]``. Link ``k`` (dim 1) gets real noise of
    variance ``sigma_k = 10 ** (-SNR_k / 10)`` per real sample, which makes ``SNR_k`` the true SNR
    for the unit-power ``z`` the compressor emits. Noise is added in train *and* eval mode: it is
    the physical link, not a regulariser.
    """

    def forward(self, z: Tensor, snr_db: SNR, generator: torch.Generator | None = None, gains=None) -> Tensor:
        """``snr_db``: the links' SNR of this call; ``generator``: its noise (None: the global RNG)."""
        self._check(z)
        self._no_gains(gains)
        return z + self._std(z, snr_db) * randn_like(z, generator)


class ComplexAWGN(_PerDeviceNoise):
    """Complex AWGN for unit-energy symbols (paper eq. 20): ``y = x + n``, ``n ~ CN(0, N0)``.

    ``N0 = 10 ** (-SNR_k / 10)`` on link ``k`` (dim -2 of ``x [B, K, n]``), split as ``N0/2``
    per real dimension, so that ``SNR = Es/N0`` with ``Es = 1``.
    """

    def forward(self, x: Tensor, snr_db: SNR, generator: torch.Generator | None = None) -> Tensor:
        if not x.is_complex():
            raise ValueError(f"ComplexAWGN expects complex symbols, got dtype {x.dtype}")
        self._check(x)
        re = x.real
        std = self._std(x, snr_db) / math.sqrt(2.0)
        noise = torch.complex(randn_like(re, generator), randn_like(re, generator))
        return x + std * noise

"""Digital DASEIN link: ADC -> bits -> QAM -> complex AWGN -> demapper -> DAC (eqs. 17-22),
and its differentiable training surrogate (eqs. 23-24)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .awgn import SNR, ComplexAWGN, randn_like
from .modem import MAPPINGS, Demapper, Mapper, bits_per_symbol, bits_to_index, index_to_bits
from .quantizer import adc_index, dac, quantize_index, rsin

Z_MIN, Z_MAX = -1.0, 1.0  # range of the tanh-bounded compressor output


def check_link_args(bits: int, r: int, modulation: str, mapping: str) -> None:
    """The digital link's settings, checked once for every block that builds one (ValueError)."""
    if bits < 1:
        raise ValueError(f"bits must be >= 1, got {bits}")
    if r < 1:
        raise ValueError(f"r must be >= 1, got {r}")
    bits_per_symbol(modulation)
    if mapping not in MAPPINGS:
        raise ValueError(f"unknown mapping {mapping!r}: use one of {MAPPINGS}")


def surrogate_link(z: Tensor, noise: Tensor, bits: int, r: int = 3) -> Tensor:
    """The training surrogate of the digital link (eqs. 23-24): ``g^-1(R_sin(g(z), r) + noise)``.

    ``noise`` is the real Gaussian noise already scaled to the link's noise power ``N0`` (in
    index units), shaped like ``z``. Modulation is bypassed; differentiable.
    """
    return dac(rsin(adc_index(z, bits, Z_MIN, Z_MAX), r) + noise, bits, Z_MIN, Z_MAX)


class DigitalLink(nn.Module):
    """Per-device digital link, ``forward(z [B, K, a], snr_db, generator) -> z_hat [B, K, a]``.

    ``z`` must already be bounded to ``(-1, 1)`` by :meth:`bound` (tanh); ``g`` maps that range
    onto ``[0, 2^bits - 1]``. Link ``k`` has ``N0_k = 10 ** (-SNR_k / 10)`` at the call's ``snr_db``
    (stateless: the SNR and the generator go into every call).

    * ``self.training`` -- the paper's surrogate (eqs. 23-24): ``z~_id = R_sin(g(z), r)``, plus
      *real* Gaussian noise of variance ``N0_k`` (the complex link noise power) in index units,
      then ``g^-1``. Modulation is bypassed; fully differentiable.
    * eval -- the real chain: ``round(g(z))`` -> ``bits`` natural binary bits per entry (MSB
      first, device ``k``'s ``a * bits`` bits in entry order) -> ``modulation`` symbols (zero
      padded) -> complex AWGN with ``Es/N0 = SNR_k`` -> hard demapper -> index -> ``g^-1``.
      Not differentiable (computed under ``no_grad``).
    """

    def __init__(
        self,
        num_devices: int | None = None,
        bits: int = 2,
        modulation: str = "qpsk",
        mapping: str = "gray",
        r: int = 3,
    ):
        super().__init__()
        check_link_args(bits, r, modulation, mapping)
        self.bits, self.r = int(bits), int(r)
        self.mapper = Mapper(modulation, mapping)
        self.demapper = Demapper(modulation, mapping)
        self.awgn = ComplexAWGN(num_devices)
        self.num_devices = self.awgn.num_devices

    @staticmethod
    def bound(z: Tensor) -> Tensor:
        """Bounded compressor output ``tanh(z)`` in ``(-1, 1) = (z_min, z_max)``."""
        return torch.tanh(z)

    def forward(self, z: Tensor, snr_db: SNR, generator: torch.Generator | None = None, gains=None) -> Tensor:
        """``snr_db``: the links' SNR of this call; ``generator``: its noise (None: the global RNG)."""
        self.awgn._check(z)
        self.awgn._no_gains(gains)
        return self._surrogate(z, snr_db, generator) if self.training else self._transmit(z, snr_db, generator)

    def _surrogate(self, z: Tensor, snr_db: SNR, generator: torch.Generator | None = None) -> Tensor:
        return surrogate_link(z, self.awgn._std(z, snr_db) * randn_like(z, generator), self.bits, self.r)

    @torch.no_grad()
    def _transmit(self, z: Tensor, snr_db: SNR, generator: torch.Generator | None = None) -> Tensor:
        idx = quantize_index(z, self.bits, Z_MIN, Z_MAX)  # [B, K, a]
        b = index_to_bits(idx, self.bits).flatten(-2)  # [B, K, a * bits]
        y = self.awgn(self.mapper(b), snr_db, generator)  # [B, K, ceil(a * bits / m)]
        b_hat = self.demapper(y, num_bits=b.shape[-1])
        idx_hat = bits_to_index(b_hat.unflatten(-1, (-1, self.bits)))
        return dac(idx_hat, self.bits, Z_MIN, Z_MAX).to(z.dtype)

    def extra_repr(self) -> str:
        return f"bits={self.bits}, r={self.r}"

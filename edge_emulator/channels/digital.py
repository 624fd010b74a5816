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
    """Per-device digital link, ``forward(z [B, K, a]) -> z_hat [B, K, a]``.

    ``z`` must already be bounded to ``(-1, 1)`` by :meth:`bound` (tanh); ``g`` maps that range
    onto ``[0, 2^bits - 1]``. Device ``k`` has ``N0_k = 10 ** (-SNR_k / 10)`` (``noise_var``).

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
        snr_db: SNR,
        num_devices: int,
        bits: int = 2,
        modulation: str = "qpsk",
        mapping: str = "gray",
        r: int = 3,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        if bits < 1:
            raise ValueError(f"bits must be >= 1, got {bits}")
        if r < 1:
            raise ValueError(f"r must be >= 1, got {r}")
        self.bits, self.r = int(bits), int(r)
        self.mapper = Mapper(modulation, mapping)
        self.demapper = Demapper(modulation, mapping)
        self.awgn = ComplexAWGN(snr_db, num_devices, generator=generator)
        self.num_devices = self.awgn.num_devices

    @staticmethod
    def bound(z: Tensor) -> Tensor:
        """Bounded compressor output ``tanh(z)`` in ``(-1, 1) = (z_min, z_max)``."""
        return torch.tanh(z)

    @property
    def noise_var(self) -> Tensor:
        """``[K]`` complex-noise power ``N0_k``; also the surrogate's real-noise variance."""
        return self.awgn.noise_var

    @property
    def snr_db(self) -> Tensor:
        return self.awgn.snr_db

    @property
    def generator(self) -> torch.Generator | None:
        return self.awgn.generator

    def set_snr(self, snr_db: SNR) -> None:
        """Change the SNR of all links (float) or of each link (``K`` floats)."""
        self.awgn.set_snr(snr_db)

    def forward(self, z: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``generator``: this call's noise (default the block's own, else the global RNG)."""
        self.awgn._check(z)
        g = generator or self.generator
        return self._surrogate(z, g) if self.training else self._transmit(z, g)

    def _surrogate(self, z: Tensor, generator: torch.Generator | None = None) -> Tensor:
        return surrogate_link(z, self.awgn._std(z) * randn_like(z, generator), self.bits, self.r)

    @torch.no_grad()
    def _transmit(self, z: Tensor, generator: torch.Generator | None = None) -> Tensor:
        idx = quantize_index(z, self.bits, Z_MIN, Z_MAX)  # [B, K, a]
        b = index_to_bits(idx, self.bits).flatten(-2)  # [B, K, a * bits]
        y = self.awgn(self.mapper(b), generator)  # [B, K, ceil(a * bits / m)]
        b_hat = self.demapper(y, num_bits=b.shape[-1])
        idx_hat = bits_to_index(b_hat.unflatten(-1, (-1, self.bits)))
        return dac(idx_hat, self.bits, Z_MIN, Z_MAX).to(z.dtype)

    def extra_repr(self) -> str:
        return f"bits={self.bits}, r={self.r}"

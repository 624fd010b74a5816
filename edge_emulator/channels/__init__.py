"""Channel blocks of the edge inference system (docs/ARCHITECTURE.md, "Channel block contract").

Every channel maps ``z [B, K, a] -> z_hat [B, K, a]``, is built from ``snr_db`` (one float or K
floats, dB) and exposes ``set_snr`` and a ``[K]`` ``noise_var``.
"""

from __future__ import annotations

from torch import nn

from .awgn import SNR, AWGNChannel, ComplexAWGN, snr_db_to_noise_var, snr_vector
from .digital import DigitalLink
from .modem import MAPPINGS, Demapper, Mapper, bits_per_symbol, bits_to_index, index_to_bits
from .quantizer import adc_index, dac, quantize_index, rsin

KINDS = ("analog", "digital")

__all__ = [
    "KINDS",
    "MAPPINGS",
    "SNR",
    "AWGNChannel",
    "ComplexAWGN",
    "Demapper",
    "DigitalLink",
    "Mapper",
    "adc_index",
    "bits_per_symbol",
    "bits_to_index",
    "build_channel",
    "dac",
    "index_to_bits",
    "quantize_index",
    "rsin",
    "snr_db_to_noise_var",
    "snr_vector",
]


def build_channel(
    kind: str,
    snr_db: SNR,
    num_devices: int,
    bits: int = 2,
    modulation: str = "qpsk",
    mapping: str = "gray",
    r: int = 3,
) -> nn.Module:
    """``AWGNChannel`` for ``kind="analog"`` (eq. 3), ``DigitalLink`` for ``"digital"``.

    The digital arguments are validated for both kinds so a bad configuration fails early.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown channel kind {kind!r}: use one of {KINDS}")
    if bits < 1:
        raise ValueError(f"bits must be >= 1, got {bits}")
    if r < 1:
        raise ValueError(f"r must be >= 1, got {r}")
    bits_per_symbol(modulation)
    if mapping not in MAPPINGS:
        raise ValueError(f"unknown mapping {mapping!r}: use one of {MAPPINGS}")
    if kind == "analog":
        return AWGNChannel(snr_db, num_devices)
    return DigitalLink(snr_db, num_devices, bits, modulation, mapping, r)

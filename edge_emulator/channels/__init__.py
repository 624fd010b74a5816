"""Channel blocks of the edge inference system (docs/ARCHITECTURE.md, "Channel block contract").

Every channel block is stateless (Sionna style) and maps
``block(z [B, K, a], snr_db, generator=None[, gains]) -> z_hat [B, K, a]``: the block holds the
*model* of the link (AWGN, digital modem, fading kind, CSI mode); the *state* of the links -- their
SNR in dB (one float, K floats, or per frame ``[B, K]``) and, for fading blocks, their gains -- and
the ``torch.Generator`` of the noise go into every call. ``build_channel`` picks the block of a
configuration; ``schedule.py`` parses per-link SNR trajectories (``--snr-schedule``).
"""

from __future__ import annotations

from torch import nn

from .awgn import SNR, AWGNChannel, ComplexAWGN, noise_power, snr_db_to_noise_var, snr_vector
from .digital import DigitalLink, check_link_args
from ..config import ConfigError
from .fading import (
    CSI_MODES,
    EQUALIZERS,
    FADING_KINDS,
    FadingAnalogLink,
    FadingDigitalLink,
    FadingModel,
    draw_gains,
    ls_estimate,
)
from .modem import MAPPINGS, Demapper, Mapper, bits_per_symbol, bits_to_index, index_to_bits
from .quantizer import adc_index, dac, quantize_index, rsin
from .schedule import ScheduleError, SnrSchedule

KINDS = ("analog", "digital")

__all__ = [
    "CSI_MODES",
    "EQUALIZERS",
    "FADING_KINDS",
    "FadingAnalogLink",
    "FadingDigitalLink",
    "FadingModel",
    "ScheduleError",
    "SnrSchedule",
    "draw_gains",
    "ls_estimate",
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
    "noise_power",
    "snr_db_to_noise_var",
    "snr_vector",
]


def build_channel(
    kind: str,
    num_devices: int | None = None,
    bits: int = 2,
    modulation: str = "qpsk",
    mapping: str = "gray",
    r: int = 3,
    fading: FadingModel | None = None,
    csi: str = "perfect",
    pilots: int = 4,
    equalizer: str = "zf",
) -> nn.Module:
    """The stateless block of a link: ``AWGNChannel`` for ``kind="analog"`` (eq. 3), ``DigitalLink``
    for ``"digital"`` (eqs. 17-24); with ``fading`` (a :class:`FadingModel` other than plain AWGN) or
    ``csi="estimated"``, ``FadingAnalogLink`` / ``FadingDigitalLink`` (fading.py). Every one is
    called as ``block(z, snr_db, generator[, gains])``.

    The digital arguments are validated for both kinds so a bad configuration fails early.
    ``equalizer`` (``zf`` | ``mmse``) is the analog fading link's (the digital link demaps the ZF
    symbols: ``mmse`` with ``digital`` is refused).
    """
    if kind not in KINDS:
        raise ValueError(f"unknown channel kind {kind!r}: use one of {KINDS}")
    check_link_args(bits, r, modulation, mapping)
    if equalizer not in EQUALIZERS:
        raise ConfigError(f"unknown equaliser {equalizer!r}: use one of {', '.join(EQUALIZERS)}")
    if kind == "digital" and equalizer != "zf":
        raise ConfigError("the MMSE equaliser is the analog link's: the digital link demaps the zero-forced symbols")
    if (fading is not None and not fading.is_awgn) or csi != "perfect":
        model = fading if fading is not None else FadingModel("none")
        return (FadingAnalogLink(model, csi, pilots, equalizer) if kind == "analog"
                else FadingDigitalLink(model, csi, pilots, bits, modulation, mapping, r))
    if kind == "analog":
        return AWGNChannel(num_devices)
    return DigitalLink(num_devices, bits, modulation, mapping, r)

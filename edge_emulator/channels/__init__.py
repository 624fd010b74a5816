"""Channel blocks of the edge inference system (docs/ARCHITECTURE.md, "Channel block contract").

Every channel maps ``z [B, K, a] -> z_hat [B, K, a]``, is built from ``snr_db`` (one float or K
floats, dB) and exposes ``set_snr`` and a ``[K]`` ``noise_var``. The fading blocks (fading.py) are
stateless instead: the SNR, the gains and the generator go into each call; ``FadingChannel`` wraps
one in the contract above. ``schedule.py`` parses per-link SNR trajectories (``--snr-schedule``).
"""

from __future__ import annotations

from torch import nn

from .awgn import SNR, AWGNChannel, ComplexAWGN, snr_db_to_noise_var, snr_vector
from .digital import DigitalLink, check_link_args
from .fading import (
    CSI_MODES,
    FADING_KINDS,
    FadingAnalogLink,
    FadingChannel,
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
    "FADING_KINDS",
    "FadingAnalogLink",
    "FadingChannel",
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
    fading: FadingModel | None = None,
    csi: str = "perfect",
    pilots: int = 4,
) -> nn.Module:
    """``AWGNChannel`` for ``kind="analog"`` (eq. 3), ``DigitalLink`` for ``"digital"``.

    The digital arguments are validated for both kinds so a bad configuration fails early.
    ``fading`` (a :class:`FadingModel`, or ``csi="estimated"``) returns a :class:`FadingChannel`
    around ``FadingAnalogLink`` / ``FadingDigitalLink`` with the same contract instead.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown channel kind {kind!r}: use one of {KINDS}")
    check_link_args(bits, r, modulation, mapping)
    if fading is not None or csi != "perfect":
        model = fading if fading is not None else FadingModel("none")
        link = (FadingAnalogLink(model, csi, pilots) if kind == "analog"
                else FadingDigitalLink(model, csi, pilots, bits, modulation, mapping, r))
        return FadingChannel(link, snr_db, num_devices)
    if kind == "analog":
        return AWGNChannel(snr_db, num_devices)
    return DigitalLink(snr_db, num_devices, bits, modulation, mapping, r)

"""Pilot symbols of a link, and the receiver's SNR estimate from them.

A digital link delivers demodulated, de-quantised values: their power says nothing about the
noise. An analog link's power does (``E|z_hat|^2 = 1 + sigma^2``), but on a good link barely:
its cross term ``2 <z, n> / a_out`` swamps ``sigma^2`` above ``10 log10(a_out / 4)`` dB, so a
20 dB link's power estimate over 16 frames lands 3 dB or more off in about one window of twelve
(simulated with unit-power z, ``a_out = 51``: 8 % of windows). A receiver estimates the SNR
from symbols it knows, as every standard preamble allows, on both kinds: each frame, the
link also carries ``P`` pilot symbols ``x = (1 + j) / sqrt(2)`` (QPSK, unit energy
``Es = 1``) through the same channel, ``y = h x + n``, ``n ~ CN(0, N0)``, ``Es / N0`` the
link's SNR; the receiver equalises them with the channel gain it uses for the data
(``y / h``; AWGN: ``h = 1``) and the server gets them beside ``z_hat``. Their residual is
``n / h``, so

    N0_hat = mean_p |y_p / h - x|^2,   E[N0_hat] = N0 / |h|^2,

the noise the decoder sees after equalisation, as the power estimate measures it. ``|n|^2`` is
exponential with mean ``N0``, so ``N0_hat`` over ``n`` pilots has a relative standard error of
``1 / sqrt(n)`` (4 pilots a frame, 16 frames: 64 pilots, 12.5 %, about 0.5 dB).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from .awgn import SNR, noise_power

PILOT = complex(1.0, 1.0) / math.sqrt(2.0)  # the known pilot symbol (unit energy)
MAX_PILOTS = 64  # per frame (a message with more is refused)


def received_pilots(num: int, snr_db: SNR, generator: torch.Generator | None = None,
                    gain: Tensor | None = None) -> Tensor:
    """``num`` equalised received pilots of one link, as float32 ``[2 * num]`` (real and imaginary
    parts interleaved): ``(h x + n) / h`` with ``n ~ CN(0, N0)``, ``N0 = 10 ** (-snr_db / 10)``."""
    if not 1 <= int(num) <= MAX_PILOTS:
        raise ValueError(f"pilots per frame must be within 1..{MAX_PILOTS}, got {num}")
    n0 = float(noise_power(snr_db, (1,), torch.float64)[0])
    re = torch.randn(int(num), generator=generator, dtype=torch.float64)
    im = torch.randn(int(num), generator=generator, dtype=torch.float64)
    n = torch.complex(re, im) * math.sqrt(n0 / 2.0)
    x = torch.full((int(num),), PILOT, dtype=torch.complex128)
    h = torch.ones((), dtype=torch.complex128) if gain is None else gain.reshape(()).to(torch.complex128)
    y = (h * x + n) / h
    return torch.view_as_real(y).reshape(-1).to(torch.float32)


def pilot_noise_power(rx: np.ndarray) -> float:
    """``N0_hat`` (module docstring) of one frame's received pilots ``[2 * P]`` (ValueError for an
    odd length, none, more than ``MAX_PILOTS`` or a non-finite value)."""
    a = np.asarray(rx, dtype=np.float64).reshape(-1)
    if a.size == 0 or a.size % 2 or a.size > 2 * MAX_PILOTS or not np.isfinite(a).all():
        raise ValueError(f"pilots: {a.size} floats (expected 2 per pilot, at most {2 * MAX_PILOTS}, finite)")
    y = a[0::2] + 1j * a[1::2]
    return float(np.mean(np.abs(y - PILOT) ** 2))

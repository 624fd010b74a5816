"""ADC / DAC of the digital link and the differentiable rounding surrogate (Sec. "Digital
Implementation of DASEIN", eqs. 17-18 and 22-23; equations numbered in order of appearance).

Index convention: ``g`` maps ``[z_min, z_max]`` linearly onto ``[0, 2^b - 1]``; the ADC index
is ``round(g(z))``, an integer in ``[0, 2^b - 1]``, and the DAC is ``g^-1``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def _levels(bits: int) -> int:
    if bits < 1:
        raise ValueError(f"bits must be >= 1, got {bits}")
    return 2**bits - 1


def adc_index(z: Tensor, bits: int, z_min: float = -1.0, z_max: float = 1.0) -> Tensor:
    """Continuous ADC index ``g(z) = (z - z_min) / (z_max - z_min) * (2^b - 1)`` (eq. 18).

    No clamping: ``z`` is assumed inside ``[z_min, z_max]`` (the digital system bounds it with
    tanh); :func:`quantize_index` clamps the integer index.
    """
    return (z - z_min) / (z_max - z_min) * _levels(bits)


def dac(index: Tensor, bits: int, z_min: float = -1.0, z_max: float = 1.0) -> Tensor:
    """DAC ``g^-1(index) = z_min + index / (2^b - 1) * (z_max - z_min)`` (eq. 22).

    Integer indices are returned as floats (default dtype); float indices keep their dtype.
    """
    if not index.is_floating_point():
        index = index.to(torch.get_default_dtype())
    return z_min + index / _levels(bits) * (z_max - z_min)


def quantize_index(z: Tensor, bits: int, z_min: float = -1.0, z_max: float = 1.0) -> Tensor:
    """Integer ADC index ``z_id = round(g(z))`` clamped to ``[0, 2^b - 1]`` (eq. 17), int64."""
    idx = torch.round(adc_index(z, bits, z_min, z_max))
    return idx.clamp_(0, _levels(bits)).to(torch.int64)


def rsin(x: Tensor, r: int = 3) -> Tensor:
    """Sinusoidal rounding surrogate ``R_sin(x, r)`` (eq. 23), differentiable.

    ``R_sin(x, 1) = x - sin(2 pi x) / (2 pi)`` and ``R_sin(x, r) = R_sin(R_sin(x, r-1), 1)``.
    The paper prints ``(x - sin(2 pi x)) / (2 pi)``; that misplaced bracket gives a function
    that does not approximate round (it maps 1 to 1/(2 pi)), so we use the form of the cited
    surrogate, whose fixed points are the integers (attracting, derivative 0) and the
    half-integers (repelling). Each step cubes the distance to the nearest integer (about
    ``6.6 e^3``), so r = 3 is within 1e-4 of round(x) once ``|x - round(x)| <= 0.3``.
    Note the gradient is a product of ``1 - cos(2 pi x_i)`` factors, large only near
    half-integers: it is below 1e-6 within 0.2 of an integer and exactly 0 in float32 within
    about 0.11, so entries whose index sits near a level get (almost) no gradient.
    """
    if r < 1:
        raise ValueError(f"r must be >= 1, got {r}")
    for _ in range(r):
        x = x - torch.sin(2 * math.pi * x) / (2 * math.pi)
    return x

"""Bits and square QAM modem of the digital link (eqs. 19-21).

* :func:`index_to_bits` / :func:`bits_to_index`: natural binary code, MSB first (the ADC's
  "natural binary coding").
* :class:`Mapper` / :class:`Demapper`: square ``2^m``-QAM (``m`` even; QPSK is ``m = 2``) with
  unit average symbol energy and hard, minimum-distance decisions.
"""

from __future__ import annotations

import math
import re

import torch
import torch.nn.functional as F
from torch import Tensor, nn

MAPPINGS = ("gray", "natural")


def bits_per_symbol(modulation: str) -> int:
    """Bits per symbol ``m`` of ``"qpsk"`` (2) or ``"<M>qam"`` / ``"qam<M>"`` / ``"<M>-qam"``
    with ``M = 2^m`` a square (``m`` even), e.g. ``"16qam"`` -> 4."""
    name = modulation.strip().lower().replace("-", "").replace("_", "")
    if name == "qpsk":
        return 2
    match = re.fullmatch(r"(\d+)qam|qam(\d+)", name)
    order = int(match.group(1) or match.group(2)) if match else 0
    m = order.bit_length() - 1
    if order < 4 or order != 2**m or m % 2:
        raise ValueError(
            f"unknown modulation {modulation!r}: use 'qpsk' or square QAM like '16qam', '64qam'"
        )
    return m


def index_to_bits(idx: Tensor, bits: int) -> Tensor:
    """Natural binary code of integer ``idx [...]`` -> ``[..., bits]`` int64, MSB first."""
    shifts = torch.arange(bits - 1, -1, -1, device=idx.device)
    return (idx.to(torch.int64).unsqueeze(-1) >> shifts) & 1


def bits_to_index(b: Tensor) -> Tensor:
    """Inverse of :func:`index_to_bits`: ``[..., bits]`` (MSB first) -> integer ``[...]`` int64."""
    n = b.shape[-1]
    weights = 2 ** torch.arange(n - 1, -1, -1, device=b.device)
    return (b.to(torch.int64) * weights).sum(-1)


def _gray(j: Tensor) -> Tensor:
    return j ^ (j >> 1)


def _inverse_gray(g: Tensor) -> Tensor:
    j = g.clone()
    shift = g >> 1
    while bool(shift.any()):
        j ^= shift
        shift = shift >> 1
    return j


class _SquareQAM(nn.Module):
    """Shared geometry of square ``2^m``-QAM.

    Constellation ordering: an ``m``-bit label ``L`` (MSB first) is split in two halves; the
    first ``m/2`` bits choose the in-phase level, the last ``m/2`` the quadrature level. A half
    label ``l`` selects the level index ``j`` (``j = gray^-1(l)`` for Gray, ``j = l`` for natural)
    and the amplitude ``(sqrt(M) - 1 - 2 j) / sqrt(Es)``, so label 0 sits at the upper-right
    corner and, for Gray, neighbouring levels differ in one bit. ``Es = 2 (M - 1) / 3`` makes the
    average symbol energy 1. QPSK is ``(1 - 2 b0 + 1j (1 - 2 b1)) / sqrt(2)``; with one bit per
    axis, Gray and natural mapping coincide for QPSK and differ from 16-QAM up.
    """

    def __init__(self, modulation: str = "qpsk", mapping: str = "gray"):
        super().__init__()
        if mapping not in MAPPINGS:
            raise ValueError(f"unknown mapping {mapping!r}: use one of {MAPPINGS}")
        self.modulation, self.mapping = modulation, mapping
        self.m = bits_per_symbol(modulation)
        self.order = 2**self.m
        self.side = 2 ** (self.m // 2)  # levels per axis
        self.scale = math.sqrt(2 * (self.order - 1) / 3)
        labels = torch.arange(self.order)
        half = self.m // 2
        re_level = self._level_index(labels >> half)
        im_level = self._level_index(labels & (self.side - 1))
        points = torch.complex(self._amplitude(re_level), self._amplitude(im_level))
        # constellation[L] = symbol of label L; kept for inspection and brute-force checks
        self.register_buffer("constellation", points, persistent=False)

    def _level_index(self, label: Tensor) -> Tensor:
        return _inverse_gray(label) if self.mapping == "gray" else label

    def _label(self, level: Tensor) -> Tensor:
        return _gray(level) if self.mapping == "gray" else level

    def _amplitude(self, level: Tensor) -> Tensor:
        return (self.side - 1 - 2 * level).float() / self.scale

    def extra_repr(self) -> str:
        return f"modulation={self.modulation!r}, mapping={self.mapping!r}, m={self.m}"


class Mapper(_SquareQAM):
    """Bits ``[..., n]`` -> unit-energy symbols ``[..., ceil(n / m)]`` (complex64).

    Bits that do not fill the last symbol are padded with zeros; pass ``num_bits = n`` to
    :class:`Demapper` to strip them. See :class:`_SquareQAM` for the ordering.
    """

    def forward(self, b: Tensor) -> Tensor:
        pad = -b.shape[-1] % self.m
        b = F.pad(b.to(torch.int64), (0, pad))
        labels = bits_to_index(b.unflatten(-1, (-1, self.m)))
        return self.constellation[labels]


class Demapper(_SquareQAM):
    """Hard minimum-distance demapper: symbols ``[..., s]`` -> bits ``[..., num_bits]`` int64.

    For a square grid the nearest point is found axis by axis (nearest level on I and on Q),
    which equals the exhaustive minimum-distance decision. ``num_bits`` (default ``s * m``)
    strips the mapper's zero padding.
    """

    def _nearest_level(self, y: Tensor) -> Tensor:
        level = torch.round((self.side - 1 - y * self.scale) / 2)
        return level.clamp_(0, self.side - 1).to(torch.int64)

    def forward(self, y: Tensor, num_bits: int | None = None) -> Tensor:
        half = self.m // 2
        labels = (self._label(self._nearest_level(y.real)) << half) | self._label(
            self._nearest_level(y.imag)
        )
        b = index_to_bits(labels, self.m).flatten(-2)
        return b if num_bits is None else b[..., :num_bits]

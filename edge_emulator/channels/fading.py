"""Block-fading links: Rayleigh / Rician fading, log-normal shadowing, pilot-based channel
estimation and zero-forcing equalisation, for the analog and the digital link (beyond the paper,
which normalises the channel gains away, eq. 3, and names fading as future work).

Sionna-style stateless blocks: a block holds only the *model* of the channel (fading kind, K-factor,
coherence, CSI mode, modem settings); the *state* of a link -- its average SNR in dB, its fading
gains -- and the random generator go into every call::

    link = FadingAnalogLink(FadingModel("rayleigh", coherence=4), csi="estimated", pilots=4)
    z_hat = link(z, snr_db=[5, 0, -2, 0], generator=g)            # gains drawn from g
    h = draw_gains(link.model, z.shape[:-2], K, generator=g)      # or draw them yourself ...
    z_hat = link(z, snr_db=5.0, generator=g, gains=h)              # ... and pass them in

Conventions
-----------
* Average SNR. ``snr_db`` is the link's average SNR ``Es/N0`` in dB *before* fading, exactly the SNR
  of the AWGN blocks (awgn.py): noise power ``N0 = 10 ** (-snr_db / 10)`` for unit-energy symbols.
  Fast fading has ``E|h|^2 = 1``, so the instantaneous SNR of a frame is ``|h|^2 * 10 ** (snr_db/10)``.
  Shadowing is zero-median in dB (``snr_db`` is the median over shadowing; its mean power gain is
  ``exp((sigma ln10 / 10)^2 / 2)``, about 1.4 dB above at 8 dB sigma).
* Frames and coherence. ``z [..., B, K, a]``: dim -3 (B) is the frame axis (one frame = one scene's
  K features), dim -2 the K links. One frame of a link sees a single gain (block fading: a frame's
  ``a`` samples are much shorter than the coherence time). ``FadingModel.coherence`` is the
  coherence time in frames: gains stay constant over ``coherence`` consecutive frames and are
  independent from block to block; blocks start at frame 0 of each call (draw the gains of a whole
  stream once with :func:`draw_gains` and pass slices to have blocks span calls). Links are
  independent. Shadowing blocks last ``shadowing_coherence`` frames (default: the whole call).
* Fading. Rayleigh ``h ~ CN(0, 1)``; Rician ``h = sqrt(K/(K+1)) + sqrt(1/(K+1)) CN(0, 1)`` (K-factor
  linear, line-of-sight phase 0); ``none``: ``h = 1``. Shadowing multiplies by ``10 ** (S / 20)``,
  ``S ~ N(0, sigma_dB^2)``. Gains are complex ``[..., B, K]`` (complex64 for float32 ``z``).
* Receiver. Zero-forcing equalisation ``x_hat = y / h_hat`` (the analog link may use the linear MMSE
  equaliser instead, ``equalizer="mmse"``: :class:`FadingAnalogLink`). ``csi="perfect"``: ``h_hat = h``.
  ``csi="estimated"``: each frame carries a preamble of ``pilots`` known symbols with the data's
  symbol energy, and the receiver uses the least-squares estimate over them at the link's SNR,
  ``h_hat = mean_i(y_i / p_i) = h + e``, ``e ~ CN(0, N0 / pilots)`` (one estimate per frame, not
  pooled over the coherence block; the preamble costs ``pilots`` extra symbols per frame).
* Analog link (:class:`FadingAnalogLink`): the ``a`` real samples of a frame are paired into
  ``ceil(a/2)`` complex symbols ``z[2i] + j z[2i+1]`` (a zero pads an odd ``a``), which have energy 2
  for unit power per real sample; complex noise ``CN(0, 2 N0)`` keeps ``N0`` per real sample, as in
  eq. 3; after ZF the pairs are split again. With perfect CSI a frame's real samples get noise of
  variance ``N0 / |h|^2`` (the same as a real amplitude ``|h|`` with coherent phase); with an
  estimated gain the phase error also mixes the two samples of a pair. Differentiable.
* Digital link (:class:`FadingDigitalLink`), eval mode: ``round(g(z))`` -> natural binary bits ->
  QPSK / square QAM of unit energy -> ``y = h x + n``, ``n ~ CN(0, N0)`` -> ``y / h_hat`` -> hard
  demapper -> DAC (eqs. 17-22 with the gain). Train mode: the paper's surrogate (eqs. 23-24,
  :func:`~edge_emulator.channels.digital.surrogate_link`) with real noise of the post-equalisation
  power ``N0 / |h_hat|^2`` of each frame and link in index units (the CSI error's self-interference
  term ``x (h / h_hat - 1)`` is not modelled in the surrogate).
* Random draws of one call, from one generator, in this order: fast-fading gains, shadowing (only
  when ``shadowing_db > 0``; both skipped when ``gains`` is given), channel noise, pilot noise.
  ``generator=None`` uses torch's global RNG. A CPU generator works for CUDA tensors (drawn on the
  generator's device, then moved).

Stacked models (the training engine's ``z [M, B, K, a]``)
---------------------------------------------------------
Every block and :func:`draw_gains` take any number of leading dims before ``[B, K, a]``. Pass
``generator=[g_0, ..., g_{M-1}]`` (a list or tuple of M generators) and dim 0 is the model axis:
model m's gains and noise come from ``g_m`` alone, so ``link(z, generator=gens)[m]`` equals
``link(z[m], generator=gens[m])`` (bit for bit). ``snr_db`` may then be a float, ``[K]``, or any
tensor broadcastable to ``[M, B, K]`` (e.g. ``[M, 1, K]``: one SNR set per model); ``gains`` are
``[M, B, K]``. A single generator for ``[M, B, K, a]`` draws everything in one go (M independent
channels, faster, but not the per-model streams).

``build_channel(kind, K, ..., fading=FadingModel(...))`` returns these blocks; the system
(models/system.py) builds its link from its configuration and passes the SNR (and the generator) of
every call through, like the AWGN blocks (awgn.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from ..config import ConfigError
from .awgn import SNR, noise_power
from .digital import Z_MAX, Z_MIN, check_link_args, surrogate_link
from .modem import Demapper, Mapper, bits_to_index, index_to_bits
from .quantizer import dac, quantize_index

FADING_KINDS = ("none", "rayleigh", "rician")
CSI_MODES = ("perfect", "estimated")
#: the analog receiver's equaliser: zero-forcing y / h_hat, or linear MMSE conj(h_hat) y / (|h_hat|^2 + N0)
EQUALIZERS = ("zf", "mmse")

Generators = torch.Generator | Sequence[torch.Generator] | None


@dataclass(frozen=True)
class FadingModel:
    """The statistics of a link's gain (not its state): see the module docstring.

    ``kind``: ``none`` | ``rayleigh`` | ``rician``; ``k_factor``: Rician K (linear, LOS power over
    scattered power; ignored otherwise); ``coherence``: frames per fading block (>= 1);
    ``shadowing_db``: log-normal shadowing sigma in dB (0: none); ``shadowing_coherence``: frames per
    shadowing block (None: one draw per link per call).
    """

    kind: str = "rayleigh"
    k_factor: float = 0.0
    coherence: int = 1
    shadowing_db: float = 0.0
    shadowing_coherence: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in FADING_KINDS:
            raise ConfigError(f"unknown fading {self.kind!r}: use one of {', '.join(FADING_KINDS)}")
        if not (math.isfinite(self.k_factor) and self.k_factor >= 0):
            raise ConfigError(f"the Rician K-factor must be a finite number >= 0 (linear), got {self.k_factor}")
        if int(self.coherence) != self.coherence or self.coherence < 1:
            raise ConfigError(f"coherence must be a whole number of frames >= 1, got {self.coherence}")
        if not (math.isfinite(self.shadowing_db) and self.shadowing_db >= 0):
            raise ConfigError(f"shadowing sigma must be >= 0 dB, got {self.shadowing_db}")
        sc = self.shadowing_coherence
        if sc is not None and (int(sc) != sc or sc < 1):
            raise ConfigError(f"shadowing coherence must be a whole number of frames >= 1, got {sc}")

    @property
    def is_awgn(self) -> bool:
        """True when every gain is exactly 1 (no fading, no shadowing)."""
        return self.kind == "none" and self.shadowing_db == 0

    def to_dict(self) -> dict:
        return asdict(self)


def _check_csi(csi: str, pilots: int) -> None:
    if csi not in CSI_MODES:
        raise ConfigError(f"unknown CSI mode {csi!r}: use one of {', '.join(CSI_MODES)}")
    if int(pilots) != pilots or pilots < 1:
        raise ConfigError(f"pilots must be a whole number >= 1, got {pilots}")


def _complex_dtype(real: torch.dtype) -> torch.dtype:
    return torch.complex128 if real == torch.float64 else torch.complex64


def _real_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype in (torch.float64, torch.complex128) else torch.float32


def _randn(shape, generator: torch.Generator | None, dtype: torch.dtype, device) -> Tensor:
    if generator is None:
        return torch.randn(shape, dtype=dtype, device=device)
    return torch.randn(shape, dtype=dtype, device=generator.device, generator=generator).to(device)


def _crandn(shape, generator: torch.Generator | None, dtype: torch.dtype, device) -> Tensor:
    """``CN(0, 1)`` samples (unit variance: 1/2 per real dimension), complex ``dtype``."""
    real = _real_dtype(dtype)
    re = _randn(shape, generator, real, device)
    im = _randn(shape, generator, real, device)
    return torch.complex(re, im) / math.sqrt(2.0)


def _blocks(x: Tensor, size: int, frames: int) -> Tensor:
    """Repeat each block of ``x [..., nb, K]`` ``size`` times along dim -2; keep ``frames``."""
    return x.repeat_interleave(size, dim=-2)[..., :frames, :]


def draw_gains(model: FadingModel, batch_shape: Sequence[int], num_links: int,
               generator: Generators = None, dtype: torch.dtype = torch.complex64,
               device: torch.device | str | None = None) -> Tensor:
    """Complex gains ``[*batch_shape, K]`` of ``model``; the last entry of ``batch_shape`` is the
    frame axis B (coherence blocks run along it, from frame 0), earlier entries are independent.

    ``generator``: one generator, or M generators for ``batch_shape = (M, ..., B)`` (model m's gains
    from ``generator[m]``).
    """
    batch_shape = tuple(int(s) for s in batch_shape)
    if not batch_shape:
        raise ValueError("batch_shape needs at least the frame axis B")
    if generator is not None and not isinstance(generator, torch.Generator):
        gens = list(generator)
        if len(gens) != batch_shape[0]:
            raise ValueError(f"{len(gens)} generators for {batch_shape[0]} models (dim 0)")
        return torch.stack([draw_gains(model, batch_shape[1:], num_links, g, dtype, device) for g in gens])
    *lead, frames = batch_shape
    k = int(num_links)
    nb = -(-frames // model.coherence)
    if model.kind == "none":
        h = torch.ones((*lead, frames, k), dtype=dtype, device=device)
    else:
        scatter = _crandn((*lead, nb, k), generator, dtype, device)
        if model.kind == "rician":
            kf = float(model.k_factor)
            scatter = math.sqrt(kf / (kf + 1)) + math.sqrt(1 / (kf + 1)) * scatter
        h = _blocks(scatter, model.coherence, frames)
    if model.shadowing_db > 0:
        size = model.shadowing_coherence or max(frames, 1)
        ns = -(-frames // size)
        s_db = model.shadowing_db * _randn((*lead, ns, k), generator, _real_dtype(dtype), device)
        h = h * _blocks(torch.pow(10.0, s_db / 20.0), size, frames).to(dtype)
    return h


def ls_estimate(gains: Tensor, snr_db: SNR, pilots: int, generator: torch.Generator | None = None) -> Tensor:
    """Least-squares estimate of ``gains [..., B, K]`` from ``pilots`` unit-energy pilot symbols per
    frame at the link SNR: ``h_hat = mean_i (h p_i + n_i) / p_i``, ``n_i ~ CN(0, N0)``, i.e.
    ``h + CN(0, N0 / pilots)``. (Pilots with energy ``Es`` and noise ``CN(0, Es N0)`` -- the analog
    link's pairs -- give the same estimate.)"""
    n0 = noise_power(snr_db, gains.shape, _real_dtype(gains.dtype), gains.device)
    noise = _crandn((*gains.shape, int(pilots)), generator, gains.dtype, gains.device)
    y_p = gains.unsqueeze(-1) + n0.sqrt().unsqueeze(-1).to(gains.dtype) * noise  # p_i = 1
    return y_p.mean(-1)


def _stacked(fn, z: Tensor, snr_db: SNR, generator: Generators, gains: Tensor | None, **kw):
    """Run ``fn`` per model (dim 0) when ``generator`` is a sequence of generators."""
    if generator is None or isinstance(generator, torch.Generator):
        return fn(z, snr_db, generator, gains, **kw)
    gens = list(generator)
    if z.dim() < 4 or len(gens) != z.shape[0]:
        raise ValueError(f"{len(gens)} generators need z [M={len(gens)}, B, K, a], got shape {tuple(z.shape)}")
    snr = torch.as_tensor(snr_db, dtype=torch.float64)
    per_model = snr.dim() == z.dim() - 1  # [M, B, K] (or [M, 1, K]): one SNR set per model
    if per_model:
        snr = torch.broadcast_to(snr, z.shape[:-1])
    outs = [fn(z[m], snr[m] if per_model else snr_db, g, None if gains is None else gains[m], **kw)
            for m, g in enumerate(gens)]
    if isinstance(outs[0], tuple):
        return tuple(torch.stack(parts) for parts in zip(*outs))
    return torch.stack(outs)


class _FadingBlock(nn.Module):
    """Shared parts: the fading model, the CSI mode and the per-call gains."""

    def __init__(self, model: FadingModel | None = None, csi: str = "perfect", pilots: int = 4):
        super().__init__()
        self.model = model if model is not None else FadingModel()
        _check_csi(csi, pilots)
        self.csi, self.pilots = csi, int(pilots)

    def _gains(self, z: Tensor, gains: Tensor | None, generator: torch.Generator | None) -> Tensor:
        shape = tuple(z.shape[:-1])
        cdtype = _complex_dtype(_real_dtype(z.dtype))
        if gains is None:
            return draw_gains(self.model, shape[:-1], shape[-1], generator, cdtype, z.device)
        if tuple(gains.shape) != shape:
            raise ValueError(f"gains must be [..., B, K] = {list(shape)}, got {list(gains.shape)}")
        return gains.to(device=z.device, dtype=cdtype)

    def receiver_gain(self, h: Tensor, snr_db: SNR, generator: torch.Generator | None) -> Tensor:
        """What the receiver equalises with: ``h`` (perfect CSI) or its LS pilot estimate."""
        return h if self.csi == "perfect" else ls_estimate(h, snr_db, self.pilots, generator)

    def fade(self, x: Tensor, h: Tensor, snr_db: SNR, generator: torch.Generator | None,
             energy: float = 1.0) -> Tensor:
        """``y = h x + n`` on complex symbols ``x [..., B, K, n]`` of average energy ``energy``,
        ``n ~ CN(0, energy * N0)``."""
        n0 = noise_power(snr_db, h.shape, _real_dtype(x.dtype), x.device) * energy
        n = _crandn(x.shape, generator, x.dtype, x.device)
        return h.unsqueeze(-1) * x + n0.sqrt().unsqueeze(-1).to(x.dtype) * n

    def extra_repr(self) -> str:
        m = self.model
        s = f"fading={m.kind!r}, coherence={m.coherence}, csi={self.csi!r}"
        if getattr(self, "equalizer", "zf") != "zf":
            s += f", equalizer={self.equalizer!r}"
        if m.kind == "rician":
            s += f", k_factor={m.k_factor:g}"
        if self.csi == "estimated":
            s += f", pilots={self.pilots}"
        if m.shadowing_db:
            s += f", shadowing_db={m.shadowing_db:g}"
        return s


class FadingAnalogLink(_FadingBlock):
    """Analog link over block fading: ``forward(z [..., B, K, a], snr_db, generator, gains) -> z_hat``.

    Reals paired into complex symbols, ``y = h s + n``, equalised with ``h`` or its pilot estimate
    ``h_hat``, pairs split again (module docstring). Same in train and eval mode; differentiable in
    ``z``. ``return_gains=True`` returns ``(z_hat, h, h_hat)``.

    ``equalizer``: ``"zf"`` (default) ``s_hat = y / h_hat``: unbiased, but a deep fade multiplies the
    noise by ``1 / |h_hat|^2``, and over Rayleigh fading ``E[1 / |h|^2]`` is infinite (the noise of
    a frame is unbounded). ``"mmse"``: the linear MMSE estimate of the symbol (energy 2, noise
    ``CN(0, 2 N0)``), ``s_hat = conj(h_hat) y / (|h_hat|^2 + N0)`` = the ZF output scaled by
    ``|h_hat|^2 / (|h_hat|^2 + N0)``: a faded frame is shrunk towards 0 instead of amplified (with
    perfect CSI its noise power per real sample is ``N0 |h|^2 / (|h|^2 + N0)^2 <= 1/4`` whatever the
    fade; ZF: ``N0 / |h|^2``), equal to ZF as ``N0 -> 0``. Biased (``E[s_hat | s] = s |h|^2 /
    (|h|^2 + N0)``). With an estimated gain it is the mismatched MMSE (``h_hat`` taken as the gain).
    """

    def __init__(self, model: FadingModel | None = None, csi: str = "perfect", pilots: int = 4,
                 equalizer: str = "zf"):
        super().__init__(model, csi, pilots)
        if equalizer not in EQUALIZERS:
            raise ConfigError(f"unknown equaliser {equalizer!r}: use one of {', '.join(EQUALIZERS)}")
        self.equalizer = equalizer

    def forward(self, z: Tensor, snr_db: SNR, generator: Generators = None, gains: Tensor | None = None,
                return_gains: bool = False):
        return _stacked(self._forward, z, snr_db, generator, gains, return_gains=return_gains)

    def _forward(self, z: Tensor, snr_db: SNR, generator, gains, return_gains: bool = False):
        if z.dim() < 3:
            raise ValueError(f"expected z [..., B, K, a], got shape {tuple(z.shape)}")
        h = self._gains(z, gains, generator)
        a = z.shape[-1]
        zp = torch.nn.functional.pad(z, (0, a % 2))
        s = torch.complex(zp[..., 0::2], zp[..., 1::2])  # energy 2 per symbol
        y = self.fade(s, h, snr_db, generator, energy=2.0)
        h_hat = self.receiver_gain(h, snr_db, generator)
        if self.equalizer == "zf":
            s_hat = y / h_hat.unsqueeze(-1)
        else:  # linear MMSE for symbols of energy 2 in CN(0, 2 N0): conj(h) / (|h|^2 + N0)
            n0 = noise_power(snr_db, h.shape, _real_dtype(z.dtype), z.device)
            s_hat = y * (h_hat.conj() / (h_hat.abs().pow(2) + n0)).unsqueeze(-1)
        z_hat = torch.stack((s_hat.real, s_hat.imag), dim=-1).flatten(-2)[..., :a].to(z.dtype)
        return (z_hat, h, h_hat) if return_gains else z_hat


class FadingDigitalLink(_FadingBlock):
    """Digital link over block fading, ``forward(z [..., B, K, a], snr_db, generator, gains)``.

    ``z`` must already be bounded to ``(-1, 1)`` (:meth:`bound`, tanh). Eval mode: :meth:`transmit`
    (ADC, bits, QAM, ``h x + n``, ZF, hard demapping, DAC; not differentiable); train mode:
    :meth:`surrogate` (eqs. 23-24 with the post-equalisation noise power ``N0 / |h_hat|^2``).
    """

    def __init__(self, model: FadingModel | None = None, csi: str = "perfect", pilots: int = 4,
                 bits: int = 2, modulation: str = "qpsk", mapping: str = "gray", r: int = 3):
        super().__init__(model, csi, pilots)
        check_link_args(bits, r, modulation, mapping)
        self.bits, self.r = int(bits), int(r)
        self.mapper = Mapper(modulation, mapping)
        self.demapper = Demapper(modulation, mapping)

    @staticmethod
    def bound(z: Tensor) -> Tensor:
        return torch.tanh(z)

    def forward(self, z: Tensor, snr_db: SNR, generator: Generators = None, gains: Tensor | None = None) -> Tensor:
        return self.surrogate(z, snr_db, generator, gains) if self.training else self.transmit(z, snr_db, generator, gains)

    def surrogate(self, z: Tensor, snr_db: SNR, generator: Generators = None, gains: Tensor | None = None) -> Tensor:
        """Training surrogate: ``g^-1(R_sin(g(z), r) + n)``, ``n`` real of variance ``N0 / |h_hat|^2``
        per frame and link (index units, modulation bypassed as in the paper). Differentiable."""
        return _stacked(self._surrogate, z, snr_db, generator, gains)

    def _surrogate(self, z, snr_db, generator, gains):
        h = self._gains(z, gains, generator)
        n0 = noise_power(snr_db, h.shape, z.dtype, z.device)
        noise = _randn(z.shape, generator, z.dtype, z.device)
        h_hat = self.receiver_gain(h, snr_db, generator)
        std = (n0 / h_hat.abs().pow(2).to(z.dtype)).sqrt().unsqueeze(-1)
        return surrogate_link(z, std * noise, self.bits, self.r)

    def transmit(self, z: Tensor, snr_db: SNR, generator: Generators = None, gains: Tensor | None = None,
                 return_gains: bool = False):
        """The real chain (eval). ``return_gains=True`` returns ``(z_hat, h, h_hat)``."""
        with torch.no_grad():
            return _stacked(self._transmit, z, snr_db, generator, gains, return_gains=return_gains)

    def _transmit(self, z, snr_db, generator, gains, return_gains: bool = False):
        if z.dim() < 3:
            raise ValueError(f"expected z [..., B, K, a], got shape {tuple(z.shape)}")
        h = self._gains(z, gains, generator)
        idx = quantize_index(z, self.bits, Z_MIN, Z_MAX)  # [..., B, K, a]
        b = index_to_bits(idx, self.bits).flatten(-2)  # [..., B, K, a * bits]
        x = self.mapper(b).to(_complex_dtype(_real_dtype(z.dtype)))
        y = self.fade(x, h, snr_db, generator)
        h_hat = self.receiver_gain(h, snr_db, generator)
        b_hat = self.demapper(y / h_hat.unsqueeze(-1), num_bits=b.shape[-1])
        idx_hat = bits_to_index(b_hat.unflatten(-1, (-1, self.bits)))
        z_hat = dac(idx_hat, self.bits, Z_MIN, Z_MAX).to(z.dtype)
        return (z_hat, h, h_hat) if return_gains else z_hat

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, bits={self.bits}, r={self.r}"

"""Channel blocks checked against their definitions (paper eq. 3 and the digital section)."""

from __future__ import annotations

import math

import pytest
import torch

from edge_emulator.channels import (
    AWGNChannel,
    ComplexAWGN,
    Demapper,
    DigitalLink,
    Mapper,
    adc_index,
    bits_per_symbol,
    bits_to_index,
    build_channel,
    dac,
    index_to_bits,
    quantize_index,
    rsin,
    snr_db_to_noise_var,
)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def qfunc(x: float) -> float:
    return 0.5 * math.erfc(x / math.sqrt(2))


def assert_rate(errors: int, n: int, p: float, rel: float = 0.02, sigmas: float = 5.0) -> None:
    """Measured rate within ``sigmas`` binomial standard errors (plus ``rel * p``) of ``p``."""
    tol = sigmas * math.sqrt(p * (1 - p) / n) + rel * p
    assert abs(errors / n - p) <= tol, (errors / n, p, tol)


def unit_power(shape, g: torch.Generator) -> torch.Tensor:
    z = torch.randn(shape, generator=g)
    return z / z.pow(2).mean(dim=(0, 2), keepdim=True).sqrt()  # exactly unit power per device


def measured_snr_db(z: torch.Tensor, z_hat: torch.Tensor) -> torch.Tensor:
    """Per-device ``10 log10(signal power / noise power)`` over batch and feature dims."""
    signal = z.pow(2).mean(dim=(0, 2))
    noise = (z_hat - z).pow(2).mean(dim=(0, 2))
    return 10 * torch.log10(signal / noise)


# --- AWGN (eq. 3) ---------------------------------------------------------------------------


def test_noise_var_definition():
    expected = torch.tensor([10.0, 1.0, 0.01], dtype=torch.float64)
    assert torch.allclose(snr_db_to_noise_var([-10.0, 0.0, 20.0]), expected)


@pytest.mark.parametrize("snr_db", [-15.0, 0.0, 5.0])
def test_awgn_measured_snr(snr_db):
    ch = AWGNChannel(num_devices=1)
    z = unit_power((1000, 1, 1000), gen(2))
    err = measured_snr_db(z, ch(z, snr_db, gen(1))) - snr_db
    assert err.abs().max() < 0.2, err


def test_awgn_per_device_snr_and_eval_mode():
    snrs = [-10.0, 0.0, 5.0, 20.0]
    ch = AWGNChannel(num_devices=4).eval()  # noise is physical: eval too
    z = unit_power((500, 4, 500), gen(4))
    err = measured_snr_db(z, ch(z, snrs, gen(3))) - torch.tensor(snrs)
    assert err.abs().max() < 0.2, err

    # the SNR is an argument of each call: another call at 7 dB, nothing stored in between
    err = measured_snr_db(z, ch(z, 7.0, gen(5))) - 7.0
    assert err.abs().max() < 0.2, err
    assert list(ch.state_dict()) == [] and list(ch.buffers()) == []
    with pytest.raises(ValueError, match="does not fit"):
        ch(z, [1.0, 2.0])
    with pytest.raises(ValueError, match=r"\[B, 4"):
        ch(torch.zeros(2, 3, 5), 0.0)


def test_awgn_per_frame_snr():
    """``snr_db [B, K]``: each frame at its own SNR (an SNR schedule), noise power per frame."""
    z = torch.zeros(2_000, 2, 200)
    snr = torch.tensor([[0.0, 10.0]] * 1_000 + [[-10.0, 20.0]] * 1_000)
    n0 = AWGNChannel(2)(z, snr, gen(6)).pow(2).mean(-1)  # [B, K]
    assert torch.allclose(n0[:1_000].mean(0), torch.tensor([1.0, 0.1]), rtol=0.02)
    assert torch.allclose(n0[1_000:].mean(0), torch.tensor([10.0, 0.01]), rtol=0.02)


def test_awgn_generator_reproducible():
    z = torch.zeros(4, 2, 8)
    ch = AWGNChannel(2)
    a, b = ch(z, 0.0, gen(5)), ch(z, 0.0, gen(5))
    assert torch.equal(a, b) and not torch.equal(a, ch(z, 0.0, gen(6)))
    with pytest.raises(ValueError, match="no fading gains"):
        ch(z, 0.0, gen(5), torch.ones(4, 2))


def test_complex_awgn_power_split():
    ch = ComplexAWGN(num_devices=2)
    n = ch(torch.zeros(100, 2, 2000, dtype=torch.complex64), [0.0, 10.0], gen(7))
    n0 = n.abs().pow(2).mean(dim=(0, 2))
    assert torch.allclose(n0, torch.tensor([1.0, 0.1]), rtol=0.02)  # total N0
    assert torch.allclose(n.real.var(dim=(0, 2)), n0 / 2, rtol=0.02)  # N0/2 per real dim
    with pytest.raises(ValueError, match="complex"):
        ch(torch.zeros(1, 2, 3), 0.0)


# --- quantizer (eqs. 17, 18, 22, 23) --------------------------------------------------------


@pytest.mark.parametrize("bits", [1, 2, 5, 8])
def test_adc_dac_definition(bits):
    top = 2**bits - 1
    z = torch.tensor([-1.0, 1.0, 0.0])
    assert torch.allclose(adc_index(z, bits), torch.tensor([0.0, top, top / 2]))
    w = torch.linspace(-1, 1, 101)
    assert torch.allclose(dac(adc_index(w, bits), bits), w, atol=1e-6)  # g^-1 inverts g
    idx = quantize_index(torch.tensor([-3.0, -1.0, 1.0, 3.0]), bits)  # out of range is clamped
    assert idx.dtype == torch.int64 and idx.tolist() == [0, 0, top, top]
    levels = dac(torch.arange(top + 1), bits)  # the DAC's levels are fixed points
    assert torch.equal(dac(quantize_index(levels, bits), bits), levels)


def test_rsin_approximates_round_with_gradient():
    x = torch.linspace(-3, 7, 20001, dtype=torch.float64)
    dist = (x - torch.round(x)).abs()  # distance to the nearest integer
    keep = dist < 0.3  # |frac(x) - 0.5| > 0.2
    x = x[keep].requires_grad_(True)
    y = rsin(x, 3)
    assert (y - torch.round(x)).abs().max() < 0.05
    (grad,) = torch.autograd.grad(y.sum(), x)
    # chain rule of x_{i+1} = x_i - sin(2 pi x_i) / (2 pi): product of (1 - cos(2 pi x_i))
    expected, xi = torch.ones_like(x), x.detach()
    for _ in range(3):
        expected = expected * (1 - torch.cos(2 * math.pi * xi))
        xi = xi - torch.sin(2 * math.pi * xi) / (2 * math.pi)
    assert (grad >= 0).all()
    # 1 - cos(.) cancels catastrophically near integers, so compare where it is well resolved
    far = dist[keep] >= 0.1
    assert torch.allclose(grad[far], expected[far], rtol=1e-4, atol=0)
    # non-zero wherever x is off an integer (the attracting fixed point, derivative 0); within
    # ~0.05 of an integer it drops below float64 resolution (float32: ~0.12), see rsin's doc.
    assert (grad[dist[keep] >= 0.05] > 0).all()
    half = torch.tensor([0.5, 2.5], requires_grad=True)  # repelling fixed point: slope 2^r
    (g_half,) = torch.autograd.grad(rsin(half, 3).sum(), half)
    assert torch.allclose(g_half, torch.tensor([8.0, 8.0]))


# --- bits and modem (eqs. 19-21) ------------------------------------------------------------


def test_natural_binary_code_msb_first():
    assert index_to_bits(torch.tensor(6), 3).tolist() == [1, 1, 0]
    idx = torch.arange(256)
    assert torch.equal(bits_to_index(index_to_bits(idx, 8)), idx)


@pytest.mark.parametrize("modulation,m", [("qpsk", 2), ("16qam", 4), ("QAM64", 6), ("256-qam", 8)])
def test_constellation_unit_energy(modulation, m):
    c = Mapper(modulation).constellation
    assert bits_per_symbol(modulation) == m and c.numel() == 2**m
    assert torch.isclose(c.abs().pow(2).mean(), torch.tensor(1.0))


def test_qpsk_points_and_16qam_gray_neighbours():
    c = Mapper("qpsk").constellation  # (1 - 2 b0 + 1j (1 - 2 b1)) / sqrt(2)
    s = 1 / math.sqrt(2)
    assert torch.allclose(c, torch.tensor([s + s * 1j, s - s * 1j, -s + s * 1j, -s - s * 1j]))

    def neighbour_bit_flips(mapping):
        c = Mapper("16qam", mapping).constellation
        d = (c[:, None] - c[None, :]).abs()
        i, j = torch.nonzero((d - 2 / math.sqrt(10)).abs() < 1e-5, as_tuple=True)
        return index_to_bits(i ^ j, 4).sum(-1)

    assert (neighbour_bit_flips("gray") == 1).all()
    assert (neighbour_bit_flips("natural") > 1).any()


@pytest.mark.parametrize("modulation", ["qpsk", "16qam"])
def test_demapper_is_minimum_distance(modulation):
    mapper, demapper = Mapper(modulation), Demapper(modulation)
    y = 0.8 * torch.randn(4000, dtype=torch.complex64, generator=gen(8))
    nearest = (y[:, None] - mapper.constellation[None, :]).abs().argmin(-1)
    m = mapper.m
    assert torch.equal(bits_to_index(demapper(y).unflatten(-1, (-1, m))), nearest)


def test_mapper_pads_and_demapper_strips():
    b = torch.randint(0, 2, (3, 2, 7), generator=gen(9))  # 7 bits: 4 QPSK symbols, 1 padded
    for modulation in ("qpsk", "16qam"):
        x = Mapper(modulation)(b)
        assert x.shape == (3, 2, math.ceil(7 / bits_per_symbol(modulation)))
        assert torch.equal(Demapper(modulation)(x, num_bits=7), b)


def test_qpsk_gray_ber_matches_theory():
    snrs = [0.0, 4.0, 8.0]  # QPSK: Es/N0 = SNR, BER = Q(sqrt(2 Eb/N0)) = Q(sqrt(Es/N0))
    n_bits = 400_000
    b = torch.randint(0, 2, (1, 3, n_bits), generator=gen(10))
    y = ComplexAWGN(3)(Mapper("qpsk")(b), snrs, gen(11))
    errors = (Demapper("qpsk")(y) != b).sum(dim=(0, 2))
    for k, snr in enumerate(snrs):
        assert_rate(int(errors[k]), n_bits, qfunc(math.sqrt(10 ** (snr / 10))))


def test_16qam_gray_ser_and_ber_match_theory():
    snr = 12.0
    es_n0, sqrt_m = 10 ** (snr / 10), 4
    p_axis = 2 * (1 - 1 / sqrt_m) * qfunc(math.sqrt(3 * es_n0 / 15))  # per-axis PAM error
    ser_theory = 1 - (1 - p_axis) ** 2  # exact for square QAM with min-distance decisions
    ber_approx = p_axis / 2  # Gray: ~one bit of the 2 per axis wrong per axis error
    n_sym = 200_000
    b = torch.randint(0, 2, (1, 1, 4 * n_sym), generator=gen(12))
    y = ComplexAWGN(1)(Mapper("16qam")(b), snr, gen(13))
    b_hat = Demapper("16qam")(y)
    sym_err = (b_hat != b).view(n_sym, 4).any(-1).sum()
    assert_rate(int(sym_err), n_sym, ser_theory)
    assert_rate(int((b_hat != b).sum()), 4 * n_sym, ber_approx, rel=0.1)


# --- digital link ---------------------------------------------------------------------------


def features(a: int = 5, k: int = 2) -> torch.Tensor:
    z = DigitalLink.bound(2 * torch.randn(64, k, a, generator=gen(14)))
    z[0, :, :2] = torch.tensor([-1.0, 1.0])  # range ends
    return z


@pytest.mark.parametrize("bits", range(1, 9))
@pytest.mark.parametrize("modulation", ["qpsk", "16qam"])
@pytest.mark.parametrize("mapping", ["gray", "natural"])
def test_digital_eval_high_snr_equals_quantisation(bits, modulation, mapping):
    z = features(a=5)  # 5 * bits is odd for odd bits: the last symbol is padded
    link = DigitalLink(2, bits, modulation, mapping).eval()
    assert torch.equal(link(z, 60.0, gen(15)), dac(quantize_index(z, bits), bits))


def test_digital_eval_low_snr_has_bit_errors():
    z = features()
    link = DigitalLink(2, bits=3).eval()
    diff = link(z, [60.0, -5.0], gen(16)) != dac(quantize_index(z, 3), 3)
    assert not diff[:, 0].any() and diff[:, 1].any()


def test_digital_train_surrogate_differentiable_and_noise_power():
    snrs = [-5.0, 0.0, 10.0]
    link = DigitalLink(3, bits=2).train()
    z = DigitalLink.bound(torch.randn(200, 3, 500, generator=gen(18))).requires_grad_(True)
    z_hat = link(z, snrs, gen(17))
    (grad,) = torch.autograd.grad(z_hat.sum(), z)
    assert torch.isfinite(grad).all() and (grad != 0).any()
    # noise in index units: g(z_hat) - R_sin(g(z)), real with variance N0_k
    noise = adc_index(z_hat, 2) - rsin(adc_index(z, 2), 3)
    assert torch.allclose(noise.detach().var(dim=(0, 2)), snr_db_to_noise_var(snrs).float(), rtol=0.03)

    # at g(z) = 0.5, i.e. z = -2/3 for 2 bits (g = 1.5 (z + 1)), R_sin's slope is 2^3, and the
    # DAC undoes g's slope: dz_hat/dz = 8
    z0 = torch.full((1, 3, 1), -2 / 3, requires_grad=True)
    (g0,) = torch.autograd.grad(link(z0, snrs, gen(19)).sum(), z0)
    assert torch.allclose(g0, torch.full_like(g0, 8.0), rtol=1e-4)


def test_digital_snr_goes_into_each_call():
    """No SNR is stored in the link: the same block at 3 and 13 dB, per call."""
    link = DigitalLink(2, bits=2).train()
    z = DigitalLink.bound(torch.randn(400, 2, 500, generator=gen(20)))
    for snrs in ([3.0, 13.0], [13.0, 3.0]):
        noise = adc_index(link(z, snrs, gen(21)), 2) - rsin(adc_index(z, 2), 3)
        assert torch.allclose(noise.var(dim=(0, 2)), snr_db_to_noise_var(snrs).float(), rtol=0.03)


# --- build_channel --------------------------------------------------------------------------


def test_build_channel_kinds():
    analog = build_channel("analog", 3)
    digital = build_channel("digital", 3, bits=4, modulation="16qam", mapping="natural", r=2)
    assert isinstance(analog, AWGNChannel) and isinstance(digital, DigitalLink)
    assert digital.bits == 4 and digital.r == 2 and digital.mapper.m == 4
    assert analog.num_devices == digital.num_devices == 3


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(kind="optical"), "unknown channel kind"),
        (dict(bits=0), "bits must be >= 1"),
        (dict(modulation="8psk"), "unknown modulation"),
        (dict(modulation="32qam"), "unknown modulation"),
        (dict(mapping="random"), "unknown mapping"),
    ],
)
def test_build_channel_errors(kwargs, match):
    args = dict(kind="digital", num_devices=3) | kwargs
    with pytest.raises(ValueError, match=match):
        build_channel(**args)

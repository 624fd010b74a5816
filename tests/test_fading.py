"""Fading blocks (channels/fading.py) against theory, the SNR schedule parser, and `eval --fading`.

Statistical bound used throughout: a Monte-Carlo estimate must lie within ``SIGMAS = 3`` of its
own standard error (SE) of the closed form; each SNR point has its own seed (independent checks). Error rates are averaged per frame and the SE is the
sample standard deviation of the per-frame rates over sqrt(frames), so bits that share a frame's
gain are not counted as independent. Sample sizes are chosen for an SE of about 5 % of the
smallest rate (a few seconds on a shared CPU). SNR convention of the BER tests: ``snr_db`` is
``Es/N0`` of the unit-energy QPSK symbol, so ``Eb/N0 = Es/N0 / 2``.
"""

from __future__ import annotations

import json
import math

import pytest
import torch
from typer.testing import CliRunner

from edge_emulator.channels import (
    AWGNChannel,
    FadingAnalogLink,
    FadingDigitalLink,
    FadingModel,
    ScheduleError,
    SnrSchedule,
    build_channel,
    dac,
    draw_gains,
    quantize_index,
)

SIGMAS = 3.0


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def qfunc(x: float) -> float:
    return 0.5 * math.erfc(x / math.sqrt(2))


def rayleigh_qpsk_ber(snr_db: float) -> float:
    """Average Gray-QPSK bit error rate over Rayleigh fading with perfect CSI, g = Eb/N0."""
    g = 10 ** (snr_db / 10) / 2
    return 0.5 * (1 - math.sqrt(g / (1 + g)))


def rayleigh_qpsk_ber_ls(snr_db: float, pilots: int) -> float:
    """The same with ZF on the LS estimate h_hat = h + CN(0, N0/pilots): the I bit errs when
    Re(y h_hat*) has the wrong sign; for jointly Gaussian y, h_hat with correlation rho,
    P = (1 - Re rho / sqrt(1 - Im rho^2)) / 2, rho = x c, c = 1/sqrt((1 + N0)(1 + N0/pilots))."""
    n0 = 10 ** (-snr_db / 10)
    c = 1 / math.sqrt((1 + n0) * (1 + n0 / pilots))
    return 0.5 * (1 - c / math.sqrt(2 - c * c))


def frame_bit_error_rate(link: FadingDigitalLink, snr_db: float, frames: int, entries: int, seed: int) -> torch.Tensor:
    """Per-frame bit error rates of the digital link's real chain (2-bit entries, one QPSK symbol each)."""
    g = gen(seed)
    idx = torch.randint(0, 4, (frames, 1, entries), generator=g)
    z_hat = link.eval()(dac(idx, 2), snr_db=snr_db, generator=g)
    diff = idx ^ quantize_index(z_hat, 2)
    errors = (diff & 1) + ((diff >> 1) & 1)
    return errors.float().sum((1, 2)) / (2 * entries)


def assert_close(samples: torch.Tensor, expected: float) -> float:
    """Mean of iid ``samples`` within SIGMAS standard errors of ``expected``; returns (mean - expected)/SE."""
    mean = samples.double().mean().item()
    se = samples.double().std().item() / math.sqrt(samples.numel())
    assert abs(mean - expected) <= SIGMAS * se, (mean, expected, se)
    return (mean - expected) / se


# --- theory --------------------------------------------------------------------------------


@pytest.mark.parametrize("snr_db", [0.0, 10.0, 20.0])
def test_rayleigh_outage_probability(snr_db):
    """P(instantaneous SNR < 0 dB) = 1 - exp(-thr / avg) with thr = 1 (linear)."""
    n = 40_000
    _, h, _ = FadingAnalogLink(FadingModel("rayleigh")).forward(torch.zeros(n, 1, 2), snr_db=snr_db,
                                                               generator=gen(100 + int(snr_db)), return_gains=True)
    inst = h.abs().pow(2) * 10 ** (snr_db / 10)
    p = 1 - math.exp(-1 / 10 ** (snr_db / 10))
    out = (inst < 1.0).double().flatten()
    assert_close(out, p)


@pytest.mark.parametrize("snr_db", [0.0, 10.0, 20.0])
def test_qpsk_ber_over_rayleigh_perfect_csi(snr_db):
    rates = frame_bit_error_rate(FadingDigitalLink(FadingModel("rayleigh"), csi="perfect"), snr_db, 30_000, 1,
                                 seed=200 + int(snr_db))
    assert_close(rates, rayleigh_qpsk_ber(snr_db))


@pytest.mark.parametrize("snr_db", [0.0, 10.0, 20.0])
def test_qpsk_ber_over_rayleigh_estimated_csi(snr_db):
    link = FadingDigitalLink(FadingModel("rayleigh"), csi="estimated", pilots=4)
    rates = frame_bit_error_rate(link, snr_db, 30_000, 1, seed=300 + int(snr_db))
    assert_close(rates, rayleigh_qpsk_ber_ls(snr_db, 4))
    assert rayleigh_qpsk_ber_ls(snr_db, 4) > rayleigh_qpsk_ber(snr_db)  # estimation costs


def test_rician_large_k_approaches_awgn():
    snr_db = 6.0
    awgn = qfunc(math.sqrt(10 ** (snr_db / 10)))  # Gray QPSK over AWGN, per bit Q(sqrt(Es/N0))
    rician = frame_bit_error_rate(FadingDigitalLink(FadingModel("rician", k_factor=1e4)), snr_db, 20_000, 1, seed=4)
    assert_close(rician, awgn)
    rayleigh = frame_bit_error_rate(FadingDigitalLink(FadingModel("rician", k_factor=0.0)), snr_db, 20_000, 1, seed=4)
    assert_close(rayleigh, rayleigh_qpsk_ber(snr_db))  # K = 0 is Rayleigh


@pytest.mark.parametrize("k", [0.0, 3.0, 20.0])
def test_rician_power_moments(k):
    """E|h|^2 = 1 and Var|h|^2 = (1 + 2K) / (K + 1)^2."""
    p = draw_gains(FadingModel("rician", k_factor=k), (50_000,), 1, gen(5), dtype=torch.complex128).abs().pow(2).flatten()
    assert_close(p, 1.0)
    assert_close((p - 1) ** 2, (1 + 2 * k) / (k + 1) ** 2)


def test_shadowing_db_spread_matches_sigma():
    sigma, n = 6.0, 20_000
    h = draw_gains(FadingModel("none", shadowing_db=sigma, shadowing_coherence=1), (n,), 2, gen(6))
    s_db = 20 * torch.log10(h.abs()).double().flatten()
    assert abs(s_db.mean().item()) <= SIGMAS * sigma / math.sqrt(s_db.numel())  # zero median in dB
    assert abs(s_db.std().item() - sigma) <= SIGMAS * sigma / math.sqrt(2 * s_db.numel())
    assert torch.allclose(h.angle(), torch.zeros(()), atol=1e-6)  # shadowing is a real gain
    # default: one shadowing draw per link for the whole call, on top of the fast fading
    h = draw_gains(FadingModel("rayleigh", shadowing_db=sigma), (400,), 3, gen(7))
    fast = draw_gains(FadingModel("rayleigh"), (400,), 3, gen(7))
    ratio = (h / fast).abs()
    assert torch.allclose(ratio, ratio[:1].expand_as(ratio), rtol=1e-5)


def test_coherence_blocks_constant_within_independent_across():
    coh, blocks, k = 8, 3_000, 2
    h = draw_gains(FadingModel("rayleigh", coherence=coh), (coh * blocks - 3,), k, gen(8))  # last block cut
    assert h.shape == (coh * blocks - 3, k)
    padded = torch.cat([h, h[-1:].expand(3, k)]).view(blocks, coh, k)
    assert torch.equal(padded, padded[:, :1].expand_as(padded))  # constant within each block
    first = padded[:, 0]  # one gain per block [blocks, K]
    bound = SIGMAS / math.sqrt(blocks - 1)  # the SE of a correlation of independent CN samples is ~1/sqrt(n)
    across = (first[1:] * first[:-1].conj()).mean().abs() / first.abs().pow(2).mean()
    links = (first[:, 0] * first[:, 1].conj()).mean().abs() / first.abs().pow(2).mean()
    assert across < bound and links < bound, (across, links, bound)


# --- the link blocks -----------------------------------------------------------------------


def test_analog_link_noise_after_equalisation():
    """Perfect CSI: a frame's real samples get noise of variance N0 / |h|^2; no noise at +inf dB."""
    g = gen(9)
    z = torch.randn(4_000, 2, 9, generator=g)  # odd a: the last real is paired with a zero
    link = FadingAnalogLink(FadingModel("rayleigh", coherence=4))
    z_hat, h, h_hat = link(z, snr_db=[0.0, 10.0], generator=g, return_gains=True)
    assert z_hat.shape == z.shape and torch.equal(h, h_hat)
    scaled = ((z_hat - z) ** 2 * h.abs().pow(2).unsqueeze(-1)).mean(-1)  # [B, K], E = N0
    assert_close(scaled[:, 0], 1.0)
    assert_close(scaled[:, 1], 0.1)
    clean = link(z, snr_db=float("inf"), generator=g)
    assert torch.allclose(clean, z, atol=1e-4)
    # no fading, perfect CSI: exactly the AWGN link's noise power per real sample
    awgn = FadingAnalogLink(FadingModel("none"))(z, snr_db=5.0, generator=g)
    assert_close(((awgn - z) ** 2).mean(-1).flatten(), 10 ** -0.5)


def test_ls_estimate_error_variance():
    """csi='estimated': h_hat - h ~ CN(0, N0 / pilots)."""
    link = FadingAnalogLink(FadingModel("rayleigh"), csi="estimated", pilots=8)
    _, h, h_hat = link(torch.zeros(20_000, 1, 2), snr_db=3.0, generator=gen(10), return_gains=True)
    err = (h_hat - h).abs().pow(2).flatten()
    assert_close(err, 10 ** -0.3 / 8)


def test_gains_and_per_frame_snr_go_in():
    z = torch.randn(6, 3, 4, generator=gen(11))
    h = torch.full((6, 3), 0.5 + 0.5j, dtype=torch.complex64)
    out = FadingAnalogLink(FadingModel("rayleigh"))(z, snr_db=torch.full((6, 3), float("inf")), generator=gen(0), gains=h)
    assert torch.allclose(out, z, atol=1e-5)  # y = h s, ZF with the same h
    with pytest.raises(ValueError, match="gains must be"):
        FadingAnalogLink()(z, snr_db=5.0, gains=h[:5])
    with pytest.raises(ValueError, match="does not fit"):
        FadingAnalogLink()(z, snr_db=[1.0, 2.0])


def test_stacked_models_with_per_model_generators():
    m, b, k, a = 3, 5, 4, 6
    z = torch.tanh(torch.randn(m, b, k, a, generator=gen(12)))
    snr = torch.tensor([[[0.0, 5, 10, 15]], [[-5, 0, 5, 10]], [[3, 3, 3, 3]]])  # [M, 1, K]
    for link in (FadingAnalogLink(FadingModel("rician", k_factor=2, coherence=2), csi="estimated"),
                 FadingDigitalLink(FadingModel("rayleigh"), csi="estimated").eval(),
                 FadingDigitalLink(FadingModel("rayleigh")).train()):
        gens = [gen(100 + i) for i in range(m)]
        stacked = link(z, snr_db=snr, generator=gens)
        alone = torch.stack([link(z[i], snr_db=snr[i], generator=gen(100 + i)) for i in range(m)])
        assert stacked.shape == z.shape and torch.equal(stacked, alone), type(link).__name__
    gains = draw_gains(FadingModel("rayleigh"), (m, b), k, [gen(i) for i in range(m)])
    assert torch.equal(gains[1], draw_gains(FadingModel("rayleigh"), (b,), k, gen(1)))
    with pytest.raises(ValueError, match="generators"):
        FadingAnalogLink()(z, snr_db=5.0, generator=gens[:2])


def test_digital_surrogate_is_differentiable_and_noisier_in_fades():
    link = FadingDigitalLink(FadingModel("rayleigh"), bits=4).train()
    z = torch.tanh(torch.randn(2_000, 1, 8, generator=gen(13))).requires_grad_()
    h = torch.ones(2_000, 1, dtype=torch.complex64)
    h[1_000:] = 0.1  # a 20 dB fade
    out = link(z, snr_db=10.0, generator=gen(14), gains=h)
    out.sum().backward()
    assert z.grad is not None and torch.isfinite(z.grad).all()
    err = (out.detach() - z.detach()).pow(2).mean(-1).flatten()
    assert err[1_000:].mean() > 10 * err[:1_000].mean()


def test_build_channel_gives_the_stateless_fading_blocks():
    ch = build_channel("digital", 2, bits=3, fading=FadingModel("rayleigh"), csi="estimated")
    assert isinstance(ch, FadingDigitalLink) and ch.bits == 3 and ch.csi == "estimated"
    z = torch.tanh(torch.randn(8, 2, 5, generator=gen(15)))
    assert ch.eval()(z, [0.0, 5.0], gen(16)).shape == z.shape
    assert list(ch.buffers(recurse=False)) == []  # the SNR and the gains go into the call
    assert isinstance(build_channel("analog", 2, fading=FadingModel("rayleigh")), FadingAnalogLink)
    assert isinstance(build_channel("analog", 2), AWGNChannel)  # AWGN without fading
    assert isinstance(build_channel("analog", 2, fading=FadingModel("none")), AWGNChannel)
    with pytest.raises(ValueError, match="does not fit"):
        ch(torch.zeros(8, 3, 5), [0.0, 5.0])


@pytest.mark.parametrize("kwargs, message", [
    ({"kind": "nakagami"}, "unknown fading"),
    ({"k_factor": -1.0}, "K-factor"),
    ({"coherence": 0}, "coherence"),
    ({"shadowing_db": -2.0}, "shadowing"),
])
def test_fading_model_errors_are_one_line(kwargs, message):
    with pytest.raises(ValueError, match=message) as e:
        FadingModel(**kwargs)
    assert "\n" not in str(e.value)


def test_csi_errors():
    with pytest.raises(ValueError, match="CSI"):
        FadingAnalogLink(csi="genie")
    with pytest.raises(ValueError, match="pilots"):
        FadingDigitalLink(csi="estimated", pilots=0)


# --- SNR schedule --------------------------------------------------------------------------


def test_schedule_step_and_linear():
    s = SnrSchedule.parse("1:0s=5,60s=-15", base_db=[2.0, 0.0, -2.0, 0.0])
    assert s.at(0.0).tolist() == [5.0, 0.0, -2.0, 0.0]
    assert s.at(59.9)[0].item() == 5.0 and s.at(60.0)[0].item() == -15.0 and s.at(1e4)[0].item() == -15.0
    lin = SnrSchedule.parse("2:10=0, 1min=-10 ; 4:500ms=inf".replace("inf", "3"), base_db=1.0, num_links=4, interp="linear")
    t = torch.tensor([0.0, 10.0, 35.0, 60.0, 99.0])
    got = lin.at(t)
    assert got.shape == (5, 4)
    assert got[:, 1].tolist() == [1.0, 0.0, -5.0, -10.0, -10.0]  # base before the first point
    assert got[:, 3].tolist() == [1.0, 3.0, 3.0, 3.0, 3.0]
    every = SnrSchedule.parse("*:0s=5,30s=inf", base_db=0.0, num_links=3)
    assert every.at(40.0).tolist() == [math.inf] * 3
    assert str(s) == "1:0s=5,60s=-15"


@pytest.mark.parametrize("text, message", [
    ("", "empty SNR schedule"),
    ("0s=5", "lacks 'LINK:'"),
    ("5:0s=5", "out of range: links are numbered 1..4"),
    ("0:0s=5", "out of range"),
    ("x:0s=5", "bad link"),
    ("1:0s5", "lacks '='"),
    ("1:soon=5", "bad time"),
    ("1:-3s=5", "negative time"),
    ("1:0s=loud", "bad SNR"),
    ("1:0s=nan", "bad SNR"),
    ("1:10s=5,10s=0", "increase strictly"),
    ("1:0s=5;1:3s=0", "scheduled twice"),
    ("1:", "no TIME=DB points"),
])
def test_schedule_errors_are_one_line(text, message):
    with pytest.raises(ScheduleError, match=message) as e:
        SnrSchedule.parse(text, base_db=0.0, num_links=4)
    assert "\n" not in str(e.value)
    with pytest.raises(ScheduleError, match="interpolated"):
        SnrSchedule.parse("1:0=inf,5=0", base_db=0.0, num_links=4, interp="linear")


# --- edge-emu eval --fading ----------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory, builtin_small):
    """An untrained resnet18 system (random init) saved as a checkpoint: enough for the plumbing."""
    from edge_emulator.checkpoint import save_checkpoint
    from edge_emulator.config import SystemConfig
    from edge_emulator.data import MultiDomainImageFolder
    from edge_emulator.models import EdgeInferenceSystem

    classes = MultiDomainImageFolder(builtin_small).classes
    cfg = SystemConfig(num_classes=len(classes), classes=classes, backbone="resnet18", weights="none", cr=0.05, feature_norm=False,
                       snr_db=[5.0] * 4)
    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("fading") / "ckpt"
    save_checkpoint(out, EdgeInferenceSystem.build(cfg, with_extractor=False))
    return out


@pytest.mark.parametrize("extra", [
    ["--fading", "rayleigh", "--coherence", "3"],
    ["--fading", "rician", "--rician-k", "8", "--csi", "estimated", "--pilots", "2", "--channel", "digital"],
])
def test_eval_over_a_fading_link(tiny_checkpoint, builtin_small, tmp_path, extra):
    from edge_emulator.cli import app

    args = ["eval", "--checkpoint", str(tiny_checkpoint), "--data", str(builtin_small), "--domain", "render",
            "--max-per-class", "1", "--out", str(tmp_path), "--link-snr", "0", *extra]
    r = CliRunner().invoke(app, args, catch_exceptions=False)
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "eval-render.json").read_text())
    assert res["fading"]["kind"] == extra[1] and res["n"] == 6 and 0.0 <= res["accuracy"] <= 1.0
    assert len(res["instantaneous_snr_db"]["mean"]) == 4
    again = CliRunner().invoke(app, args, catch_exceptions=False)  # same seed, same gains and noise
    assert json.loads((tmp_path / "eval-render.json").read_text())["accuracy"] == res["accuracy"], again.output


def test_eval_fading_errors_are_one_line(tiny_checkpoint, builtin_small):
    from edge_emulator.cli import app

    base = ["eval", "--checkpoint", str(tiny_checkpoint), "--data", str(builtin_small), "--domain", "render"]
    for extra, message in ((["--fading", "nakagami"], "'nakagami' is not one of"), (["--csi", "genie"], "'genie' is not one of"),
                           (["--fading", "rayleigh", "--coherence", "0"], "coherence")):
        r = CliRunner().invoke(app, base + extra)
        assert r.exit_code == 2 and message in r.output and r.output.count("\n") == 1, r.output


def test_eval_with_an_snr_schedule(tiny_checkpoint, builtin_small, tmp_path):
    from edge_emulator.cli import app

    args = ["eval", "--checkpoint", str(tiny_checkpoint), "--data", str(builtin_small), "--domain", "render",
            "--max-per-class", "1", "--out", str(tmp_path), "--snr-schedule", "2:0s=10,1s=-20", "--fps", "2"]
    r = CliRunner().invoke(app, args, catch_exceptions=False)
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "eval-render.json").read_text())
    segs = res["snr_schedule"]["segments"]  # frames at t = 0, 0.5, ..., 2.5 s
    assert [g["frames"] for g in segs] == [2, 4]
    assert [g["snr_db"][1] for g in segs] == [10.0, -20.0] and segs[0]["snr_db"][0] == 5.0
    assert res["fading"]["kind"] == "none"
    bad = CliRunner().invoke(app, args[:-4] + ["--snr-schedule", "9:0s=1"])
    assert bad.exit_code == 2 and "links are numbered 1..4" in bad.output

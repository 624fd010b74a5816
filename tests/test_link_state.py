"""The SNR is an argument, not a state (issue 11 section 1): it goes from the caller into the channel
block's forward, evaluation leaves the system as it was, old checkpoints still load, and the fading
link model reaches training and evaluation through `train`, `adapt`, `eval` and `experiment
snr-sweep`, every flag checked before any work.

Statistical bound: a measured noise power must lie within ``SIGMAS`` standard errors of its set value
(the variance of n Gaussian samples has SE ``var * sqrt(2 / n)``).
"""

from __future__ import annotations

import copy
import json
import math

import pytest
import torch
from typer.testing import CliRunner

from edge_emulator.cli import app
from edge_emulator.config import SystemConfig
from edge_emulator.cache import FeatureSet
from edge_emulator.models import EdgeInferenceSystem

SIGMAS = 4.0
K, A_IN, C = 4, 64, 3
runner = CliRunner()


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def cfg_of(**kw) -> SystemConfig:
    base = dict(num_classes=C, classes=[f"c{i}" for i in range(C)], num_devices=K, backbone="resnet18",
                weights="imagenet", feature_dim=A_IN, cr=0.5, snr_db=[5.0] * K)
    return SystemConfig(**{**base, **kw})


def features(n: int = 1_500, seed: int = 0) -> FeatureSet:
    g = gen(seed)
    y = torch.arange(n) % C
    return FeatureSet(torch.randn(n, K, A_IN, generator=g).relu(), y, "d", [f"c{i}" for i in range(C)])


def assert_power(measured: torch.Tensor, expected: torch.Tensor, n: int) -> None:
    se = expected * math.sqrt(2.0 / n)
    assert ((measured - expected).abs() <= SIGMAS * se).all(), (measured.tolist(), expected.tolist())


def state_of(system) -> tuple[dict, dict, bool]:
    return ({k: v.clone() for k, v in system.state_dict().items()}, copy.deepcopy(system.cfg.to_dict()),
            system.training)


def assert_unchanged(system, before) -> None:
    state, cfg, training = before
    now = system.state_dict()
    assert set(now) == set(state) and all(torch.equal(now[k], state[k]) for k in state)
    assert system.cfg.to_dict() == cfg and system.training == training


# --- the SNR reaches the noise ----------------------------------------------------------------


@pytest.mark.parametrize("snr", [[-10.0, 0.0, 5.0, 20.0], [3.0, 3.0, -5.0, 12.0]])
def test_the_snr_of_a_call_is_the_noise_power_of_that_call(snr):
    """forward_features(..., snr_db=s): the received z_hat - z has power 10^(-s/10) on each link, for
    an SNR the system was not built with; and the evaluation path (job.logits_of) passes it on."""
    from edge_emulator.adapt.job import logits_of
    from edge_emulator.channels import snr_db_to_noise_var

    torch.manual_seed(0)
    system = EdgeInferenceSystem(cfg_of()).eval()
    f = features().x
    z = system.encode_features(f)
    expected = snr_db_to_noise_var(snr).float()
    n = z.shape[0] * z.shape[2]
    with torch.no_grad():
        _, z_hat = system.forward_features(f, True, gen(1), snr_db=snr)
    assert_power((z_hat - z).pow(2).mean(dim=(0, 2)), expected, n)
    _, flat = logits_of(system, f, snr, seed=7, return_received=True)
    assert_power((flat.view_as(z) - z).pow(2).mean(dim=(0, 2)), expected, n)
    # one device's own link (the emulator's devices) at that device's SNR
    with torch.no_grad():
        sent = system.device_link(2)(z[:, 2:3], snr_db=snr[2], generator=gen(3))
    assert_power((sent - z[:, 2:3]).pow(2).mean(), expected[2], n)


def test_the_digital_training_surrogate_noise_follows_the_call():
    from edge_emulator.channels import adc_index, rsin, snr_db_to_noise_var

    torch.manual_seed(0)
    system = EdgeInferenceSystem(cfg_of(channel="digital")).train()
    f = features().x
    z = system.encode_features(f)
    for snr in ([0.0, 5.0, 10.0, -3.0], [10.0, -3.0, 0.0, 5.0]):
        _, z_hat = system.forward_features(f, True, gen(2), snr_db=snr)
        noise = adc_index(z_hat, 2) - rsin(adc_index(z, 2), 3)
        assert_power(noise.detach().pow(2).mean(dim=(0, 2)), snr_db_to_noise_var(snr).float(), z.shape[0] * z.shape[2])


def test_a_call_without_an_snr_is_refused():
    system = EdgeInferenceSystem(cfg_of())
    with pytest.raises(TypeError, match="snr_db"):
        system.forward_features(features(8).x)


def test_the_stacked_training_link_is_the_fading_block_per_model():
    """adapt.methods puts the systems' fading block under StackedHeads.link: model m's gains and noise
    are block(z[m], snr, g_m), bit for bit; without fading the link stays the AWGN one."""
    from edge_emulator.adapt.methods import with_link
    from edge_emulator.adapt.stacked import StackedHeads, noise_power
    from edge_emulator.channels import FadingAnalogLink, FadingDigitalLink

    for channel, kind in (("analog", FadingAnalogLink), ("digital", FadingDigitalLink)):
        cfg = cfg_of(channel=channel, fading="rayleigh", coherence=2, csi="estimated")
        torch.manual_seed(0)
        systems = [EdgeInferenceSystem(copy.deepcopy(cfg)) for _ in range(3)]
        heads = with_link(StackedHeads(systems), cfg).train()
        assert isinstance(heads.channel_block, kind)
        z = torch.tanh(torch.randn(3, 8, K, cfg.a_out, generator=gen(4)))
        snr = [5.0, 0.0, -5.0, 10.0]
        got = heads.link(z, noise_power(snr), [gen(10 + m) for m in range(3)])
        block = systems[0].channel.train()
        call = block.surrogate if channel == "digital" else block
        for m in range(3):
            want = call(z[m], -10 * torch.log10(noise_power(snr).double()), gen(10 + m))
            assert torch.equal(got[m], want), (channel, m)
    assert with_link(StackedHeads(systems), cfg_of()).channel_block is None


def test_mmse_equaliser_is_zf_scaled_and_bounds_the_noise_of_deep_fades():
    """equalizer="mmse": s_hat = conj(h) y / (|h|^2 + N0) = ZF * |h|^2 / (|h|^2 + N0); with perfect CSI
    the noise power per real sample of a frame is N0 |h|^2 / (|h|^2 + N0)^2 <= 1/4 (ZF: N0 / |h|^2)."""
    from edge_emulator.channels import FadingAnalogLink, FadingModel, draw_gains

    n, a, snr = 20_000, 8, 5.0
    n0 = 10 ** (-snr / 10)
    h = draw_gains(FadingModel("rayleigh"), (n,), 1, gen(1))
    z = torch.zeros(n, 1, a)  # the output is the equalised noise alone
    zf = FadingAnalogLink(FadingModel("rayleigh"))(z, snr, gen(2), gains=h)
    mmse = FadingAnalogLink(FadingModel("rayleigh"), equalizer="mmse")(z, snr, gen(2), gains=h)
    g2 = h.abs().pow(2)
    torch.testing.assert_close(mmse, zf * (g2 / (g2 + n0)).unsqueeze(-1), rtol=1e-4, atol=1e-6)
    expected = (n0 * g2 / (g2 + n0) ** 2).flatten()  # per frame
    measured = mmse.pow(2).mean(-1).flatten()
    assert expected.max() <= 0.25 + 1e-6
    mean, se = measured.mean(), measured.std() / math.sqrt(n)
    assert abs(mean - expected.mean()) <= SIGMAS * se, (float(mean), float(expected.mean()))
    assert zf.pow(2).mean(-1).max() > 100 * measured.max()  # ZF: the deep fades' noise explodes
    clean = FadingAnalogLink(FadingModel("rayleigh"), equalizer="mmse")(torch.ones(4, 1, a), float("inf"), gen(3))
    torch.testing.assert_close(clean, torch.ones(4, 1, a))  # N0 = 0: MMSE is ZF


def test_mmse_is_the_analog_links_equaliser_only():
    from edge_emulator.channels import FadingModel, build_channel
    from edge_emulator.config import ConfigError

    with pytest.raises(ConfigError, match="analog link"):
        build_channel("digital", 4, fading=FadingModel("rayleigh"), equalizer="mmse")
    with pytest.raises(ConfigError, match="equaliser"):
        build_channel("analog", 4, fading=FadingModel("rayleigh"), equalizer="dfe")
    assert build_channel("analog", 4, fading=FadingModel("rayleigh"), equalizer="mmse").equalizer == "mmse"


# --- evaluation leaves the system alone -------------------------------------------------------


def test_evaluation_at_another_snr_does_not_change_the_system():
    from edge_emulator.adapt.job import accuracy_draws, logits_of
    from edge_emulator.experiments.common import accuracy_at, received_features
    from edge_emulator.training.loop import accuracy

    data = features(200)
    for cfg in (cfg_of(), cfg_of(channel="digital", fading="rician", csi="estimated")):
        torch.manual_seed(0)
        system = EdgeInferenceSystem(cfg).eval()
        before = state_of(system)
        logits_of(system, data.x, [-15.0] * K, seed=1)
        accuracy_draws(system, data, [-20.0, 0.0, 5.0, 10.0], seed=2, draws=2)
        accuracy_at(system, data, -10.0, seed=3)
        received_features(system, data, -5.0, seed=4, n_max=50)
        accuracy(system, data, snr_db=[-12.0] * K)
        assert_unchanged(system, before)
        assert system.cfg.snr_db == [5.0] * K


def test_eval_command_keeps_the_checkpoint_and_reports_the_snr_it_used(tmp_path, builtin_small):
    from edge_emulator.checkpoint import load_checkpoint, save_checkpoint
    from edge_emulator.data import MultiDomainImageFolder
    from edge_emulator.evaluate import run_eval

    classes = MultiDomainImageFolder(builtin_small).classes
    cfg = SystemConfig(num_classes=len(classes), classes=classes, backbone="resnet18", weights="none", cr=0.05,
                       feature_norm=False, snr_db=[5.0] * 4)
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "ckpt", EdgeInferenceSystem.build(cfg, with_extractor=False))
    raw = (ckpt / "config.json").read_text(), (ckpt / "model.safetensors").read_bytes()
    res = run_eval(checkpoint=ckpt, data=str(builtin_small), domain="render", snr="-15", max_per_class=2,
                   out=tmp_path / "e")
    assert res["snr_db"] == [-15.0] * 4 and res["snr_db_trained"] == [5.0] * 4 and res["fading"] is None
    assert ((ckpt / "config.json").read_text(), (ckpt / "model.safetensors").read_bytes()) == raw
    system, _ = load_checkpoint(ckpt, with_extractor=False)
    assert system.cfg.snr_db == [5.0] * 4


# --- old checkpoints ----------------------------------------------------------------------------


def test_a_checkpoint_with_channel_buffers_and_no_link_fields_still_loads(tmp_path):
    """Older checkpoints: SNR tensors of the link in model.safetensors, no fading fields in config.json."""
    from safetensors.torch import load_file, save_file

    from edge_emulator.channels import AWGNChannel
    from edge_emulator.checkpoint import load_checkpoint, save_checkpoint

    torch.manual_seed(0)
    system = EdgeInferenceSystem(cfg_of(snr_db=[2.0, 0.0, -2.0, 0.0]))
    ckpt = save_checkpoint(tmp_path / "old", system)
    state = load_file(str(ckpt / "model.safetensors"))
    state["channel.snr_db"] = torch.tensor([2.0, 0.0, -2.0, 0.0])
    state["channel.noise_var"] = torch.pow(10.0, -state["channel.snr_db"] / 10)
    save_file(state, str(ckpt / "model.safetensors"))
    meta = json.loads((ckpt / "config.json").read_text())
    for name in ("fading", "rician_k", "coherence", "csi", "pilots", "shadowing_db", "equalizer"):
        meta["system"].pop(name)
    (ckpt / "config.json").write_text(json.dumps(meta))
    loaded, _ = load_checkpoint(ckpt, with_extractor=False)
    assert isinstance(loaded.channel, AWGNChannel) and loaded.cfg.fading == "none"
    assert loaded.cfg.snr_db == [2.0, 0.0, -2.0, 0.0]
    own = system.head_state_dict()
    assert all(torch.equal(loaded.head_state_dict()[k], v) for k, v in own.items())


# --- the link model through the commands ----------------------------------------------------------


def _ok(args):
    r = runner.invoke(app, args, catch_exceptions=False)
    assert r.exit_code == 0, r.output
    return r


def test_training_and_eval_over_rayleigh_links_end_to_end(builtin_small, tmp_path):
    out = tmp_path / "src"
    _ok(["train", "--data", str(builtin_small), "--source", "render", "--backbone", "resnet18", "--weights", "none",
         "--source-epochs", "15", "--batch-size", "8", "--cr", "0.25", "--out", str(out), "--fading", "rayleigh",
         "--coherence", "2", "--csi", "estimated", "--pilots", "2"])
    meta = json.loads((out / "config.json").read_text())["system"]
    assert (meta["fading"], meta["coherence"], meta["csi"], meta["pilots"]) == ("rayleigh", 2, "estimated", 2)
    m = json.loads((out / "metrics.json").read_text())
    assert m["link"]["kind"] == "rayleigh" and len(m["history"]) == 15
    assert m["source_train_accuracy"] > 0.4  # 6 classes: chance is 1/6, over fading links too
    # eval over the checkpoint's own link by default, or over another one
    _ok(["eval", "--checkpoint", str(out), "--data", str(builtin_small), "--domain", "clutter", "--out",
         str(tmp_path / "e1")])
    res = json.loads((tmp_path / "e1" / "eval-clutter.json").read_text())
    assert res["fading"]["kind"] == "rayleigh" and res["fading"]["csi"] == "estimated"
    _ok(["eval", "--checkpoint", str(out), "--data", str(builtin_small), "--domain", "clutter", "--out",
         str(tmp_path / "e2"), "--fading", "none", "--csi", "perfect"])
    assert json.loads((tmp_path / "e2" / "eval-clutter.json").read_text())["fading"] is None


def test_digital_training_over_rician_links(builtin_small, tmp_path):
    out = tmp_path / "dig"
    _ok(["train", "--data", str(builtin_small), "--source", "render", "--backbone", "resnet18", "--weights", "none",
         "--source-epochs", "2", "--batch-size", "8", "--cr", "0.25", "--out", str(out), "--channel", "digital",
         "--fading", "rician", "--rician-k", "3", "--shadowing-db", "2"])
    meta = json.loads((out / "config.json").read_text())["system"]
    assert (meta["channel"], meta["fading"], meta["rician_k"], meta["shadowing_db"]) == ("digital", "rician", 3.0, 2.0)


def test_adapt_over_rayleigh_links(builtin_small, tmp_path):
    out = tmp_path / "ada"
    _ok(["adapt", "--data", str(builtin_small), "--source", "render", "--target", "clutter", "--backbone", "resnet18",
         "--weights", "none", "--method", "dasein", "--select", "none", "--adapt-epochs", "2", "--finetune-epochs", "1",
         "--batch-size", "8", "--snr-target", "-5", "--out", str(out), "--fading", "rayleigh", "--coherence", "4"])
    m = json.loads((out / "metrics.json").read_text())
    assert m["link"]["kind"] == "rayleigh" and m["link"]["coherence"] == 4 and m["snr_db_target"] == [-5.0] * 4
    assert [r["stage"] for r in m["candidates"][0]["history"]] == ["s1", "s1", "s2"]
    saved = json.loads((out / "config.json").read_text())["system"]
    assert saved["fading"] == "rayleigh" and saved["snr_db"] == [-5.0] * 4


@pytest.mark.parametrize("args, message", [
    (["train", "--fading", "rayleigh", "--coherence", "0"], "coherence"),
    (["train", "--fading", "rician", "--rician-k", "-1"], "K-factor"),
    (["train", "--csi", "estimated", "--pilots", "0"], "pilots"),
    (["train", "--shadowing-db", "-3"], "shadowing"),
    (["adapt", "--source", "a", "--target", "b", "--fading", "rayleigh", "--coherence", "0"], "coherence"),
    (["experiment", "snr-sweep", "--csi", "estimated", "--pilots", "0"], "pilots"),
    (["eval", "--checkpoint", "nowhere", "--domain", "d", "--shadowing-db", "-1"], "shadowing"),
    (["train", "--channel", "digital", "--fading", "rayleigh", "--equalizer", "mmse"], "analog link"),
    (["train", "--equalizer", "dfe"], "'dfe' is not one of"),
    (["train", "--fading", "nakagami"], "'nakagami' is not one of"),
    (["experiment", "snr-sweep", "--csi", "genie"], "'genie' is not one of"),
])
def test_link_flags_are_checked_before_any_work(args, message, tmp_path):
    """A bad link flag: exit 2 and one line, before the (missing) dataset or checkpoint is opened."""
    if args[0] != "eval":
        args = [*args, "--data", str(tmp_path / "no-such-dataset")]
    r = runner.invoke(app, args)
    assert r.exit_code == 2 and message in r.output, r.output
    assert r.output.strip().count("\n") == 0 and "dataset" not in r.output and "checkpoint" not in r.output, r.output


# --- the emulator's devices hold a fading gain over its coherence time --------------------------


def test_a_device_holds_its_fading_gain_for_coherence_frames_and_the_link_uses_it():
    """A device encodes one frame per call, so the gain cannot come from the call's batch: it is
    held per coherence block of frame ids (block ``frame // coherence``) and handed to the link.
    With perfect CSI and zero-forcing, ``z_hat = z + n / h``: the received noise power of a frame
    is ``N0 / |h|^2`` of that frame's block, the same for every frame of a block."""
    from edge_emulator.device.core import DeviceCore
    from edge_emulator.transport import RejectCounter

    cfg = cfg_of(fading="rayleigh", coherence=4, cr=1.0, feature_dim=256)
    system = EdgeInferenceSystem(cfg, None).eval()
    dev = DeviceCore(system, 0, key=bytes(32), rejects=RejectCounter(), backbone=False, snr_db=10.0)
    blocks = [dev.block_gains(fr) for fr in range(12)]
    assert all(torch.equal(blocks[i], blocks[4 * (i // 4)]) for i in range(12))
    assert not torch.equal(blocks[0], blocks[4]) and not torch.equal(blocks[4], blocks[8])
    assert dev.block_gains(None) is None
    f = torch.rand(256)
    with torch.inference_mode():
        z = dev.compressor(f.unsqueeze(0))[0]
    n0 = 10 ** (-10.0 / 10)
    dev2 = DeviceCore(system, 0, key=bytes(32), rejects=RejectCounter(), backbone=False, snr_db=10.0)
    for fr in range(12):
        g = dev2.block_gains(fr)  # the gain of this frame's block (encode_feature gets the same one)
        noise = dev2.encode_feature(f, fr) - z
        expected = n0 / float(g.abs() ** 2)
        assert abs(float(noise.pow(2).mean()) - expected) <= SIGMAS * expected * math.sqrt(2.0 / 256), (fr, expected)
    awgn = DeviceCore(EdgeInferenceSystem(cfg_of(), None).eval(), 0, key=bytes(32), rejects=RejectCounter(),
                      backbone=False)
    assert awgn.block_gains(3) is None

"""View dropout (models/view_dropout.py) against its definition, in the system, the stacked heads, the
edge server's missing views, the checkpoint and the CLI; the missing-view evaluation."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from edge_emulator.config import ConfigError, SystemConfig
from edge_emulator.models import EdgeInferenceSystem
from edge_emulator.models.view_dropout import (MISSING_VIEW_VALUE, ViewDropout, expected_drop_rate, mask_of,
                                               missing_sets)

K, A_IN, C = 4, 32, 5


def small_cfg(**kw) -> SystemConfig:
    d = dict(num_classes=C, classes=[f"c{i}" for i in range(C)], num_devices=K, backbone="resnet18",
             feature_dim=A_IN, cr=0.25, snr_db=[10.0] * K, feature_norm=False)
    d.update(kw)
    return SystemConfig(**d)


def dropped_of(z_in: torch.Tensor, z_out: torch.Tensor) -> torch.Tensor:
    """Which views the block replaced (input views are never exactly zero)."""
    assert not (z_in == 0).all(-1).any()
    return (z_out == MISSING_VIEW_VALUE).all(-1)


# --------------------------------------------------------------------------- the block's definition
@pytest.mark.parametrize("p", [0.1, 0.25, 0.5, 0.9])
def test_drop_rate_matches_p_within_sampling_error(p):
    n = 40_000
    z = torch.randn(n, K, 3)
    d = dropped_of(z, ViewDropout(p).train()(z, torch.Generator().manual_seed(1)))
    expected = expected_drop_rate(p, K)  # p - p^K / K: the at-least-one-kept correction
    sigma = math.sqrt(p * (1 - p) / (n * K))
    assert abs(float(d.float().mean()) - expected) < 4 * sigma
    assert abs(expected - p) <= p ** K / K + 1e-12
    # every device alike
    per_view = d.float().mean(0)
    assert float((per_view - expected).abs().max()) < 4 * math.sqrt(p * (1 - p) / n)


@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_never_all_views_dropped(k):
    z = torch.randn(20_000, k, 2)
    d = dropped_of(z, ViewDropout(0.95).train()(z, torch.Generator().manual_seed(2)))
    assert not d.all(-1).any()
    if k == 1:
        assert not d.any()  # one view: nothing can go
    else:
        assert d.any(-1).float().mean() > 0.5
    if k == 2:  # both drawn dropped (p^2): the one kept is either view, evenly
        kept_first = (~d[:, 0] & d[:, 1]).float().mean()
        kept_second = (d[:, 0] & ~d[:, 1]).float().mean()
        assert abs(float(kept_first - kept_second)) < 0.03


def test_eval_mode_and_rate_zero_are_identity_and_draw_nothing():
    z = torch.randn(64, K, 3)
    for block in (ViewDropout(0.5).eval(), ViewDropout(0.0).train()):
        g = torch.Generator().manual_seed(3)
        state = g.get_state().clone()
        assert block(z, g) is z
        assert torch.equal(g.get_state(), state)


def test_seeded_by_the_generator_passed_in():
    z = torch.randn(256, K, 3)
    block = ViewDropout(0.3).train()
    a = block(z, torch.Generator().manual_seed(7))
    b = block(z, torch.Generator().manual_seed(7))
    c = block(z, torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.equal(a, c)
    # the views kept are untouched (no 1 / (1 - p) rescaling: the server sends them unscaled)
    kept = ~dropped_of(z, a)
    assert torch.equal(a[kept], z[kept])


def test_rate_outside_zero_one_is_refused():
    for bad in (-0.1, 1.0, 1.5, "x"):
        with pytest.raises(ConfigError):
            ViewDropout(bad)
        if not isinstance(bad, str):
            with pytest.raises(ConfigError):
                small_cfg(view_dropout=bad)


def test_missing_sets_cover_every_combination():
    assert [len(list(missing_sets(4, n))) for n in range(4)] == [1, 4, 6, 4]
    d = mask_of((1, 3), 5, 4)
    assert d.shape == (5, 4) and d[:, [1, 3]].all() and not d[:, [0, 2]].any()


# --------------------------------------------------------------------------- the server's missing view
def test_dropped_value_is_what_the_server_decodes_for_a_missing_view():
    """A frame whose dead devices' views never arrive, decoded by the edge server, gives the same
    prediction as the decoder fed the block's output with those views dropped."""
    from edge_emulator.server.core import ServerCore
    from edge_emulator.transport import RejectCounter, encode

    torch.manual_seed(0)
    system = EdgeInferenceSystem(small_cfg(view_dropout=0.5), None).eval()
    srv = ServerCore(system.cfg, system.decoder.state_dict(), key=bytes(range(32)), rejects=RejectCounter(),
                     deadline_s=60.0)
    frames, a = 24, system.cfg.a_out
    z = torch.randn(frames, K, a)
    block = ViewDropout(0.5).train()
    z_drop = block(z, torch.Generator().manual_seed(4))
    dropped = dropped_of(z, z_drop)
    assert dropped.any() and not dropped.all(-1).any()
    for fr in range(frames):
        for k in range(K):
            if not dropped[fr, k]:
                srv.on_features(encode("features", frame=fr, device=k, version=0, t_capture=time.time(),
                                       t_send=time.time(), z=z[fr, k].numpy().astype(np.float32), label=None),
                                key_device=k)
    preds = {p["frame"]: p for p in srv.decode(srv.collect(timeout=0.01)) + srv.drain()}
    assert sorted(preds) == list(range(frames))
    ref = torch.softmax(system.server_decode(z_drop), 1).detach().numpy()
    for fr in range(frames):
        assert preds[fr]["missing"] == [k for k in range(K) if dropped[fr, k]]
        np.testing.assert_allclose(preds[fr]["probs"], ref[fr], atol=1e-5)


# --------------------------------------------------------------------------- in the system and the stacked heads
def test_system_drops_views_in_training_only():
    torch.manual_seed(0)
    system = EdgeInferenceSystem(small_cfg(view_dropout=0.4), None)
    f = torch.randn(512, K, A_IN)
    snr = [10.0] * K
    system.train()
    _, z_hat = system.forward_features(f, True, torch.Generator().manual_seed(5), snr_db=snr)
    d = (z_hat == 0).all(-1)
    assert 0.25 < float(d.float().mean()) < 0.55 and not d.all(-1).any()
    system.eval()
    _, z_hat = system.forward_features(f, True, torch.Generator().manual_seed(5), snr_db=snr)
    assert not (z_hat == 0).all(-1).any()
    # off: the same noise as before view dropout existed (nothing drawn)
    torch.manual_seed(0)
    off = EdgeInferenceSystem(small_cfg(), None).train()
    g1, g2 = torch.Generator().manual_seed(6), torch.Generator().manual_seed(6)
    _, z_off = off.forward_features(f, True, g1, snr_db=snr)
    assert torch.equal(z_off, off.channel(off.encode_features(f), snr, g2))


def test_stacked_heads_read_the_rate_and_drop_per_model():
    from edge_emulator.adapt.stacked import StackedHeads, noise_power

    def systems(rates):
        out = []
        for r in rates:
            torch.manual_seed(0)
            out.append(EdgeInferenceSystem(small_cfg(view_dropout=r), None))
        return out

    with pytest.raises(ValueError, match="view-dropout"):
        StackedHeads(systems([0.25, 0.5]))
    heads = StackedHeads(systems([0.5, 0.5]))
    assert heads.view_dropout.p == 0.5
    # n = K samples, so the input has the same shape in the sample-major and the device-major layout
    f = torch.randn(2, K, K, A_IN)
    nv = noise_power([10.0] * K)
    heads.train()
    _, z_hat = heads(f, nv, [torch.Generator().manual_seed(9), torch.Generator().manual_seed(9)])
    d = (z_hat == 0).all(-1)
    assert d.any() and not d.all(-1).any()
    assert torch.equal(d[0], d[1])  # model m's draws come from generators[m] only
    one = StackedHeads(systems([0.5]))
    one.train()
    _, z1 = one(f[:1], nv, [torch.Generator().manual_seed(9)])
    assert torch.equal((z1 == 0).all(-1)[0], d[0])  # stacked equals one by one
    heads.eval()
    _, z_hat = heads(f, nv, [torch.Generator().manual_seed(9)] * 2)
    assert not (z_hat == 0).all(-1).any()


def test_missing_view_accuracy_averages_every_set_of_missing_devices():
    from edge_emulator.adapt.job import logits_of
    from edge_emulator.cache import FeatureSet
    from edge_emulator.experiments.view_dropout import missing_view_accuracy

    torch.manual_seed(0)
    system = EdgeInferenceSystem(small_cfg(), None).eval()
    x = torch.randn(60, K, A_IN)
    y = logits_of(system, x, [10.0] * K, 11).argmax(1)  # labels: the complete frames' predictions
    data = FeatureSet(x, y, "d", list(system.cfg.classes))
    acc = missing_view_accuracy(system, data, [10.0] * K, 11, draws=1, max_missing=2)
    assert acc[0] == 1.0  # the same noise draw as the labels
    _, z = logits_of(system, x, [10.0] * K, 11, return_received=True)
    z = z.view(60, K, -1)
    by_hand = []
    for missing in [(0,), (1,), (2,), (3,)]:
        zz = z.clone()
        zz[:, list(missing)] = 0
        by_hand.append(float((system.server_decode(zz).argmax(1) == y).float().mean()))
    assert acc[1] == pytest.approx(float(np.mean(by_hand)))
    with pytest.raises(ConfigError):
        missing_view_accuracy(system, data, [10.0] * K, 11, draws=1, max_missing=K)


# --------------------------------------------------------------------------- checkpoint and CLI
def test_rate_round_trips_through_the_checkpoint(tmp_path):
    from edge_emulator.checkpoint import load_checkpoint, save_checkpoint

    torch.manual_seed(0)
    system = EdgeInferenceSystem(small_cfg(weights="none", view_dropout=0.3), None)
    save_checkpoint(tmp_path / "ck", system)
    assert json.loads((tmp_path / "ck" / "config.json").read_text())["system"]["view_dropout"] == 0.3
    loaded, _ = load_checkpoint(tmp_path / "ck", with_extractor=False)
    assert loaded.cfg.view_dropout == 0.3 and loaded.view_dropout.p == 0.3
    loaded.set_view_dropout(0.1)
    assert loaded.cfg.view_dropout == 0.1 and loaded.view_dropout.p == 0.1
    # a checkpoint from before view dropout: off
    meta = json.loads((tmp_path / "ck" / "config.json").read_text())
    del meta["system"]["view_dropout"]
    (tmp_path / "ck" / "config.json").write_text(json.dumps(meta))
    old, _ = load_checkpoint(tmp_path / "ck", with_extractor=False)
    assert old.cfg.view_dropout == 0.0 and old.view_dropout.p == 0.0


def test_train_with_view_dropout_on_builtin_data(builtin_small, tmp_path):
    from edge_emulator.cli import app

    runner = CliRunner()
    out = tmp_path / "vd"
    r = runner.invoke(app, ["train", "--weights", "none", "--data", str(builtin_small), "--source", "render",
                            "--backbone", "resnet18", "--source-epochs", "3", "--batch-size", "8", "--cr", "0.25",
                            "--view-dropout", "0.25", "--out", str(out)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert json.loads((out / "config.json").read_text())["system"]["view_dropout"] == 0.25
    m = json.loads((out / "metrics.json").read_text())
    assert m["view_dropout"] == 0.25 and len(m["history"]) == 3 and all(math.isfinite(h["loss"]) for h in m["history"])
    bad = runner.invoke(app, ["train", "--weights", "none", "--data", str(builtin_small), "--view-dropout", "1",
                              "--out", str(tmp_path / "bad")])
    assert bad.exit_code == 2 and "view dropout" in bad.output


def test_emulator_defaults_on_paper_commands_off():
    import inspect

    from edge_emulator.adapter.main import AdapterOptions
    from edge_emulator.config import DEFAULT_VIEW_DROPOUT
    from edge_emulator.emulator.up import UpOptions, demo_options
    from edge_emulator.training.run import run_train

    assert 0 < DEFAULT_VIEW_DROPOUT < 1
    assert UpOptions().view_dropout == DEFAULT_VIEW_DROPOUT == demo_options("x").view_dropout
    assert AdapterOptions(checkpoint="c", connect=[], state_dir="s").view_dropout == DEFAULT_VIEW_DROPOUT
    assert inspect.signature(run_train).parameters["view_dropout"].default == 0.0
    assert SystemConfig(num_classes=2, feature_dim=1).view_dropout == 0.0

"""Adaptation methods: DASEIN beats Test-d under a channel change, every method runs, metrics.json,
target labels never reach training, and the CLI's one-line errors."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

from edge_emulator.adapt import METHODS, AdaptConfig, run_adapt
from edge_emulator.adapt.data import UnlabeledSet
from edge_emulator.cache import FeatureSet
from edge_emulator.cli import app

runner = CliRunner()
C, K, A_IN = 4, 4, 48


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    # tiny matrices: one thread is several times faster than two on a shared 2-core machine
    monkeypatch.setenv("EDGE_EMU_THREADS", "1")  # configure_torch() of the commands
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _domains(seed: int = 0, n_s: int = 160, n_t: int = 160):
    """Synthetic cached features: class prototypes per device; the target is shifted and rescaled."""
    g = torch.Generator().manual_seed(seed)
    proto = torch.randn(C, K, A_IN, generator=g)

    def make(n, shift, scale):
        y = torch.arange(n) % C
        x = (proto[y] * scale + shift + 0.7 * torch.randn(n, K, A_IN, generator=g)).relu()
        return FeatureSet(x, y, "d", [f"c{i}" for i in range(C)])

    return make(n_s, 0.0, 1.0), make(n_t, 0.35, 0.8)


def _acc(system, data) -> float:
    torch.manual_seed(123)
    with torch.no_grad():
        return float((system.forward_features(data.x).argmax(1) == data.y).float().mean())


def test_dasein_beats_test_d_at_a_harsh_target_snr():
    src, tgt = _domains()
    gains = []
    for seed in (0, 1):
        cfg = AdaptConfig(epochs=12, finetune_epochs=8, seed=seed, eval_every=0)
        kw = dict(cfg=cfg, cr=0.5, snr_source=5.0, snr_target=-15.0, backbone="resnet18", weights="imagenet")
        base, _ = run_adapt(src, tgt, method="test-d", **kw)
        ada, hist = run_adapt(src, tgt, method="dasein", **kw)
        assert [r["stage"] for r in hist["epochs"]] == ["s1"] * 12 + ["s2"] * 8
        assert ada.channel.snr_db.tolist() == [-15.0] * K and base.channel.snr_db.tolist() == [-15.0] * K
        gains.append(_acc(ada, tgt) - _acc(base, tgt))
    # measured gains 0.09-0.15 on seeds 0-3; the test-d model reaches 0.55-0.61
    assert min(gains) > 0.03 and sum(gains) / len(gains) > 0.06, gains


@pytest.mark.parametrize("method", ["test-d", "dann", "dasein-s1", "dasein"])
def test_every_method_runs(method):
    src, tgt = _domains(n_s=48, n_t=40)
    cfg = AdaptConfig(epochs=2, finetune_epochs=1, eval_every=1)
    system, hist = run_adapt(src, tgt, method=method, cfg=cfg, cr=0.25, snr_target=-5.0, backbone="resnet18",
                             weights="imagenet", curves=True, target_labels=tgt)
    rows = hist["epochs"]
    assert len(rows) == (3 if method == "dasein" else 2)
    assert all("loss" in r and "target_accuracy" in r for r in rows)
    assert not system.training


def test_digital_dasein_uses_e_f_10_by_default():
    src, tgt = _domains(n_s=32, n_t=32)
    cfg = AdaptConfig(epochs=1, eval_every=0)
    _, hist = run_adapt(src, tgt, method="dasein", cfg=cfg, cr=0.25, channel="digital", snr_target=0.0,
                        backbone="resnet18", weights="imagenet")
    assert sum(r["stage"] == "s2" for r in hist["epochs"]) == 10


def test_target_labels_never_reach_training():
    src, tgt = _domains(n_s=64, n_t=48)
    shuffled = FeatureSet(tgt.x.clone(), tgt.y[torch.randperm(len(tgt), generator=torch.Generator().manual_seed(5))],
                          "d", tgt.classes)
    states = []
    for t in (tgt, shuffled):
        cfg = AdaptConfig(epochs=3, finetune_epochs=2, eval_every=1)
        # curves on: the labels are read to report accuracy, which must not change training
        system, hist = run_adapt(src, t, method="dasein", cfg=cfg, cr=0.25, snr_target=-10.0, backbone="resnet18",
                                 weights="imagenet", curves=True, target_labels=t)
        states.append(system.head_state_dict())
    for k in states[0]:
        assert torch.equal(states[0][k], states[1][k]), k
    assert not hasattr(UnlabeledSet(tgt), "y")


def test_adapt_cli_writes_checkpoint_and_metrics(builtin_small, tmp_path):
    out = tmp_path / "run"
    r = runner.invoke(app, ["adapt", "--method", "dasein", "--data", str(builtin_small), "--source", "render",
                            "--target", "webcam", "--out", str(out), "--backbone", "resnet18", "--weights", "none",
                            "--epochs", "2", "--finetune-epochs", "1", "--seeds", "2", "--snr-target", "-10",
                            "--cr", "0.25"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    m = json.loads((out / "metrics.json").read_text())
    for key in ("method", "source", "target", "channel", "cr", "bits", "snr_db_source", "snr_db_target",
                "target_accuracy", "target_accuracy_std", "target_accuracy_per_seed", "source_accuracy",
                "wall_seconds", "per_seed"):
        assert key in m, key
    assert m["snr_db_target"] == [-10.0] * 4 and m["snr_db_source"] == [5.0] * 4
    assert len(m["target_accuracy_per_seed"]) == 2 and 0.0 <= m["target_accuracy"] <= 1.0
    hist = m["per_seed"][0]["history"]
    assert len(hist) == 3 and all("loss" in h and "target_accuracy" in h for h in hist)
    assert (out / "model.safetensors").is_file() and (out / "config.json").is_file()


@pytest.mark.parametrize("args,needle", [
    (["--method", "nope"], "unknown method"),
    (["--snr-target", "abc"], "SNR"),
    (["--target", "mars"], "unknown domain"),
    (["--cr", "1.5"], "CR"),
    (["--kd-direction", "sideways"], "KD direction"),
    (["--seeds", "0"], "seeds"),
    (["--target", "render"], "same domain"),
])
def test_adapt_cli_bad_input_is_one_line_exit_2(builtin_small, tmp_path, args, needle):
    base = {"--method": "dasein", "--data": str(builtin_small), "--source": "render", "--target": "webcam",
            "--out": str(tmp_path / "x"), "--backbone": "resnet18", "--weights": "none", "--epochs": "1"}
    for i in range(0, len(args), 2):
        base[args[i]] = args[i + 1]
    argv = ["adapt"] + [t for kv in base.items() for t in kv]
    r = runner.invoke(app, argv)
    assert r.exit_code == 2, r.output
    text = " ".join(r.output.split())  # rich wraps the one-line message at the terminal width
    assert text.startswith("error:") and text.count("error:") == 1 and needle in text, r.output
    assert "Traceback" not in r.output


def test_registry_has_the_methods():
    assert {"test-d", "dann", "dasein-s1", "dasein"} <= set(METHODS)

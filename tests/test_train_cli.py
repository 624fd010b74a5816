"""End-to-end source training and evaluation through the CLI, and its one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from edge_emulator.cli import app

runner = CliRunner()


def _train(args: list[str]):
    return runner.invoke(app, ["train", "--weights", "none", *args], catch_exceptions=False)


@pytest.fixture(scope="module")
def trained(builtin_small, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "src"
    r = _train(["--data", str(builtin_small), "--source", "render", "--backbone", "resnet18", "--source-epochs", "15",
                "--batch-size", "8", "--cr", "0.25", "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out


def test_train_writes_checkpoint_and_metrics(trained):
    for name in ("config.json", "model.safetensors", "metrics.json"):
        assert (trained / name).is_file()
    m = json.loads((trained / "metrics.json").read_text())
    assert m["source"] == "render"
    assert set(m["target_accuracy"]) == {"clutter", "webcam"}
    assert 0.0 <= m["source_accuracy"] <= 1.0
    assert len(m["history"]) == 15
    # The source model learns its own domain (6 classes: chance is 1/6).
    assert m["source_train_accuracy"] > 0.5


def test_eval_reports_accuracy_and_confusion_png(trained, builtin_small, tmp_path):
    r = runner.invoke(app, ["eval", "--checkpoint", str(trained), "--data", str(builtin_small), "--domain", "render",
                            "--link-snr", "-10", "--out", str(tmp_path)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "eval-render.json").read_text())
    assert res["snr_db"] == [-10.0] * 4 and res["n"] == 48
    assert (tmp_path / "confusion-render.png").stat().st_size > 1000
    assert sum(map(sum, res["confusion_matrix"])) == 48


def test_eval_on_the_digital_link(trained, builtin_small, tmp_path):
    r = runner.invoke(app, ["eval", "--checkpoint", str(trained), "--data", str(builtin_small), "--domain", "clutter",
                            "--channel", "digital", "--bits", "4", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output


def test_second_run_uses_the_feature_cache(trained, builtin_small, tmp_path):
    r = _train(["--data", str(builtin_small), "--source", "render", "--backbone", "resnet18", "--source-epochs", "1",
                "--out", str(tmp_path / "again")])
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "again" / "metrics.json").read_text())
    assert m["extract_seconds"] == 0.0


def test_digital_training_runs(builtin_small, tmp_path):
    r = _train(["--data", str(builtin_small), "--source", "clutter", "--backbone", "resnet18", "--source-epochs", "2",
                "--channel", "digital", "--bits", "2", "--out", str(tmp_path / "dig")])
    assert r.exit_code == 0, r.output
    cfg = json.loads((tmp_path / "dig" / "config.json").read_text())
    assert cfg["system"]["channel"] == "digital" and cfg["system"]["bits"] == 2


def test_finetune_backbone_end_to_end_on_a_tiny_slice(builtin_small, tmp_path):
    r = _train(["--data", str(builtin_small), "--source", "render", "--backbone", "resnet18", "--source-epochs", "1",
                "--batch-size", "4", "--max-per-class", "2", "--finetune-backbone", "--out", str(tmp_path / "ft")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "ft" / "extractor.safetensors").is_file()
    r = runner.invoke(app, ["eval", "--checkpoint", str(tmp_path / "ft"), "--data", str(builtin_small),
                            "--domain", "webcam", "--max-per-class", "1", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output



@pytest.mark.parametrize("method", ["test-d", "dann", "dasein-s1", "dasein"])
def test_adapt_finetunes_the_backbone_for_every_method(method, builtin_small, tmp_path):
    """``adapt --finetune-backbone`` trains E_SRE with the heads for each method, with the default
    ``--select auto`` grid: each candidate alone, on its own copy of the backbone (it used to stop
    with an internal error, the engine stacking one model only; and DANN built its systems without
    the backbone)."""
    r = runner.invoke(app, ["adapt", "--method", method, "--data", str(builtin_small), "--source", "render",
                            "--target", "clutter", "--backbone", "resnet18", "--weights", "none",
                            "--adapt-epochs", "1", "--batch-size", "4", "--max-per-class", "2",
                            "--finetune-backbone", "--finetune-epochs", "1", "--eval-draws", "1",
                            "--out", str(tmp_path / method)])
    assert r.exit_code == 0, r.output
    assert (tmp_path / method / "extractor.safetensors").is_file()
    m = json.loads((tmp_path / method / "metrics.json").read_text())
    assert len(m["candidates"]) == (4 if method.startswith("dasein") else 1)


BAD = [
    (["train", "--data", "/nonexistent/dir"], "does not exist"),
    (["train", "--source", "mars"], "unknown domain"),
    (["train", "--backbone", "vgg11"], "'vgg11' is not one of"),
    (["train", "--cr", "0"], "CR must be in (0, 1]"),
    (["train", "--cr", "1.5"], "CR must be in (0, 1]"),
    (["train", "--channel", "digital", "--bits", "0"], "must be >= 1"),
    (["train", "--snr-source", "1,2"], "SNR"),
    (["train", "--snr-source", "loud"], "SNR"),
    (["train", "--weights", "/nonexistent.pth"], "not found"),
    (["eval", "--checkpoint", "/nonexistent", "--domain", "render"], "no checkpoint"),
]


@pytest.mark.parametrize("args,message", BAD)
def test_bad_input_is_one_line_error_and_exit_2(args, message, builtin_small):
    if args[0] == "train" and "--data" not in args:
        args = [*args, "--data", str(builtin_small)]
    r = runner.invoke(app, args)
    assert r.exit_code == 2, r.output
    assert message in r.output
    assert "Traceback" not in r.output


def test_unreadable_checkpoint_and_wrong_architecture(trained, builtin_small, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(trained, bad)
    (bad / "model.safetensors").write_bytes(b"garbage")
    r = runner.invoke(app, ["eval", "--checkpoint", str(bad), "--data", str(builtin_small), "--domain", "render"])
    assert r.exit_code == 2 and "unreadable weights" in r.output
    cfg = json.loads((trained / "config.json").read_text())
    cfg["system"]["cr"] = 0.5  # weights of another architecture
    other = tmp_path / "other"
    shutil.copytree(trained, other)
    (other / "config.json").write_text(json.dumps(cfg))
    r = runner.invoke(app, ["eval", "--checkpoint", str(other), "--data", str(builtin_small), "--domain", "render"])
    assert r.exit_code == 2 and "does not fit" in r.output


def test_console_script_entry_point():
    r = subprocess.run([sys.executable, "-m", "edge_emulator.cli", "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "train" in r.stdout

"""A source-training run on a slice of the real PACS benchmark with the shared MobileNetV2 weights."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from edge_emulator.cli import app


def test_train_on_a_pacs_slice_with_imagenet_mobilenet(pacs, mobilenet_torch_home, tmp_path):
    out = tmp_path / "photo"
    r = CliRunner().invoke(app, ["train", "--data", str(pacs), "--source", "photo", "--backbone", "mobilenet_v2",
                                 "--weights", "imagenet", "--max-per-class", "4", "--source-epochs", "10",
                                 "--batch-size", "8", "--out", str(out)])
    assert r.exit_code == 0, r.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["weights"] == "MobileNet_V2_Weights.IMAGENET1K_V1"
    assert set(m["target_accuracy"]) == {"art_painting", "cartoon", "sketch"}
    assert m["num_scenes"]["photo"] == 28
    # ImageNet features make even 25 labeled scenes separable.
    assert m["source_train_accuracy"] > 0.6

"""Experiments: t-SNE, the resumable table and the sweeps on a small slice of the built-in data."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from edge_emulator.cli import app
from edge_emulator.experiments import tsne
from edge_emulator.experiments.table import parse_tasks

runner = CliRunner()


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    import torch

    monkeypatch.setenv("EDGE_EMU_THREADS", "1")  # configure_torch() of the commands
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)
COMMON = ["--backbone", "resnet18", "--weights", "none", "--adapt-epochs", "2"]


def test_tsne_keeps_clusters_apart():
    rng = np.random.default_rng(0)
    a = rng.normal(0, 1, (40, 10))
    b = rng.normal(8, 1, (40, 10))
    y = tsne(np.vstack([a, b]), perplexity=10, n_iter=300)
    assert y.shape == (80, 2) and np.isfinite(y).all()
    ca, cb = y[:40].mean(0), y[40:].mean(0)
    spread = max(y[:40].std(0).max(), y[40:].std(0).max())
    assert np.linalg.norm(ca - cb) > 2 * spread


def test_parse_tasks():
    doms = ["a", "b", "c"]
    assert len(parse_tasks(None, doms)) == 6
    assert parse_tasks(["a->b, c->a"], doms) == [("a", "b"), ("c", "a")]
    with pytest.raises(ValueError):
        parse_tasks(["a->z"], doms)


def test_table_writes_outputs_and_resumes(builtin_small, tmp_path, monkeypatch):
    out = tmp_path / "table"
    argv = ["experiment", "table", "--data", str(builtin_small), "--out", str(out), "--seeds", "1",
            "--tasks", "render->webcam", "--channels", "analog", *COMMON]
    r = runner.invoke(app, argv, catch_exceptions=False)
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "table.json").read_text())
    row = summary["channels"]["analog"]["rows"][0]
    cols = ("test-d", "dann", "dasein-s1-paper", "dasein-s1-dsan", "dasein-s1-auto", "dasein")
    assert row["task"] == "render->webcam" and all(row[m]["n"] == 1 for m in cols), row
    assert "sc-da" not in row  # only with --scda-tasks
    md = (out / "table.md").read_text()
    assert "Avg" in md and "render→webcam" in md
    assert list(out.glob("*.png"))
    # a second run trains nothing: every unit is already stored
    import edge_emulator.experiments.table as table_mod

    def boom(*a, **k):
        raise AssertionError("a finished unit was trained again")

    monkeypatch.setattr(table_mod, "run_job", boom)
    r = runner.invoke(app, argv, catch_exceptions=False)
    assert r.exit_code == 0, r.output


def test_table_in_worker_processes_matches_one_process(builtin_small, tmp_path):
    """--jobs 2 trains the units in two spawned workers (costliest first) and stores the same numbers."""
    base = ["experiment", "table", "--data", str(builtin_small), "--seeds", "1", "--channels", "analog",
            "--tasks", "render->webcam,webcam->render", "--columns", "test-d,dann", *COMMON]
    values = {}
    for jobs in (1, 2):
        out = tmp_path / f"jobs{jobs}"
        r = runner.invoke(app, [*base, "--out", str(out), "--jobs", str(jobs)], catch_exceptions=False)
        assert r.exit_code == 0, r.output
        summary = json.loads((out / "table.json").read_text())
        assert summary["jobs"] == jobs and summary["units_trained_this_run"] == 4
        values[jobs] = [(row["task"], c, row[c]["values"]) for row in summary["channels"]["analog"]["rows"]
                        for c in ("test-d", "dann")]
    assert values[1] == values[2]


def test_snr_sweep_on_a_slice(builtin_small, tmp_path):
    out = tmp_path / "snr"
    r = runner.invoke(app, ["experiment", "snr-sweep", "--data", str(builtin_small), "--out", str(out),
                            "--tasks", "render->webcam", "--crs", "0.25", "--snrs", "-15,5", "--ideal-snrs", "5",
                            "--finetune-epochs", "1", *COMMON], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    s = json.loads((out / "snr-sweep.json").read_text())
    cr = s["cr0.25"]
    assert set(cr) >= {"test-d", "dann", "dasein-s1", "dasein", "dasein-paper", "ideal"}
    assert len(cr["dasein"]["-15"]) == 1
    assert (out / "snr-sweep.png").is_file() and (out / "snr-sweep.md").is_file()


def test_bits_sweep_on_a_slice(builtin_small, tmp_path):
    out = tmp_path / "bits"
    r = runner.invoke(app, ["experiment", "bits-sweep", "--data", str(builtin_small), "--out", str(out),
                            "--tasks", "render->webcam", "--bits", "1,3", "--snrs", "-10,5", "--cr", "0.25",
                            "--finetune-epochs", "1", "--backbone", "resnet18", "--weights", "none", "--adapt-epochs", "1"],
                       catch_exceptions=False)
    assert r.exit_code == 0, r.output
    s = json.loads((out / "bits-sweep.json").read_text())
    assert set(s["dasein"]["-10"]) == {"1", "3"}


@pytest.mark.parametrize("argv,needle", [
    (["table", "--tasks", "render->mars"], "unknown domain"),
    (["table", "--channels", "smoke"], "--channels takes analog, digital or both"),
    (["snr-sweep", "--snrs", "x,y"], "--snrs"),
    (["bits-sweep", "--bits", "1.5"], "--bits"),
    (["cr-sweep", "--crs", "0,2"], "CR"),
    (["table", "--seeds", "0"], "seeds"),
])
def test_experiment_bad_input_is_one_line_exit_2(builtin_small, tmp_path, argv, needle):
    r = runner.invoke(app, ["experiment", *argv, "--data", str(builtin_small), "--out", str(tmp_path / "o"),
                            "--backbone", "resnet18", "--weights", "none"])
    assert r.exit_code == 2, r.output
    text = " ".join(r.output.split())  # rich wraps the one-line message at the terminal width
    assert text.startswith("error:") and text.count("error:") == 1 and needle in text, r.output

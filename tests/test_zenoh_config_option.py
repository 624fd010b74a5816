"""`--zenoh-config FILE` reaches every process's Zenoh session (and a missing file is one line)."""

from __future__ import annotations

import subprocess
import sys

import pytest
from typer.testing import CliRunner

from edge_emulator.cli import app
from edge_emulator.emulator.common import zenoh_extra_json5


def test_extra_config_is_read_from_the_environment(tmp_path, monkeypatch):
    f = tmp_path / "z.json5"
    f.write_text("{ scouting: { multicast: { enabled: false } } }")
    monkeypatch.setenv("EDGE_EMU_ZENOH_CONFIG", str(f))
    assert "multicast" in zenoh_extra_json5()
    monkeypatch.setenv("EDGE_EMU_ZENOH_CONFIG", str(tmp_path / "gone.json5"))
    with pytest.raises(ValueError, match="cannot read zenoh config"):
        zenoh_extra_json5()
    monkeypatch.delenv("EDGE_EMU_ZENOH_CONFIG")
    assert zenoh_extra_json5() is None


@pytest.mark.parametrize("cmd", [["router"], ["server", "--checkpoint", "/nonexistent"]])
def test_missing_zenoh_config_is_a_one_line_error(cmd, tmp_path):
    r = CliRunner().invoke(app, [*cmd, "--zenoh-config", str(tmp_path / "missing.json5")])
    assert r.exit_code == 2 and "zenoh config not found" in r.output and "Traceback" not in r.output


def test_router_starts_with_an_extra_config(tmp_path):
    from edge_emulator.transport import free_port

    f = tmp_path / "z.json5"
    f.write_text("{ scouting: { multicast: { enabled: false } } }")
    port = free_port()
    p = subprocess.Popen([sys.executable, "-m", "edge_emulator.cli", "router", "--listen", f"tcp/127.0.0.1:{port}",
                          "--zenoh-config", str(f)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []  # stderr is no terminal: the INFO log comes too
        while not any(ln.startswith("router listening on") for ln in lines) and len(lines) < 20:
            lines.append(p.stdout.readline())
        assert lines[-1].startswith("router listening on"), lines
    finally:
        p.terminate()
        p.wait(timeout=30)

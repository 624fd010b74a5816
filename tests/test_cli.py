"""One coherent CLI (issue 8, section 3): one name, one meaning, one default; choices are Enums; every
option checked before any work; --version, --debug; a bug is not reported as a user mistake."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from edge_emulator.cli import app

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]


def _commands() -> dict[str, object]:
    """'train', 'experiment table', ... -> the click command."""
    root = typer.main.get_command(app)
    out = {}
    for name, cmd in root.commands.items():
        for sub, c in getattr(cmd, "commands", {None: cmd}).items():
            out[f"{name} {sub}" if sub else name] = c
    return out


def _options(cmd) -> dict[str, object]:
    """Every flag of a command, the off-switches of boolean pairs (``--no-live``) included."""
    return {o: p for p in cmd.params for o in (*p.opts, *getattr(p, "secondary_opts", ()))}


def _error_lines(r) -> list[str]:
    return [ln for ln in r.output.splitlines() if ln.strip()]


def test_version():
    from edge_emulator import __version__

    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and r.output.strip() == f"edge-emu {__version__}"


@pytest.mark.parametrize("command,option,choices", [
    ("train", "--backbone", "mobilenet_v2|resnet18|resnet34|resnet50"),
    ("train", "--channel", "analog|digital"),
    ("train", "--modulation", "qpsk|16qam|64qam|256qam|1024qam"),
    ("adapt", "--method", "test-d|dann|sc-da|dasein-s1|dasein"),
    ("adapt", "--kd-direction", "hinton|paper"),
    ("adapt", "--preset", "paper|dsan"),
    ("adapt", "--select", "auto|none|im|snd|dev|src-acc"),
    ("eval", "--fading", "none|rayleigh|rician"),
    ("eval", "--csi", "perfect|estimated"),
    ("experiment table", "--validator", "im|snd|dev|src-acc"),
    ("experiment cr-sweep", "--preset", "paper|dsan"),
    ("up", "--backbone", "mobilenet_v2|resnet18|resnet34|resnet50"),
])
def test_help_lists_the_choices(command, option, choices):
    r = runner.invoke(app, [*command.split(), "--help"], env={"COLUMNS": "300"})
    assert r.exit_code == 0, r.output
    line = next(ln for ln in r.output.splitlines() if option in ln)
    assert choices in line, line


@pytest.mark.parametrize("args", [
    ["train", "--backbone", "vgg11"],
    ["train", "--modulation", "8psk"],
    ["adapt", "--source", "a", "--target", "b", "--method", "dasen"],
    ["adapt", "--source", "a", "--target", "b", "--kd-direction", "hintn"],
    ["experiment", "snr-sweep", "--preset", "papr"],
    ["eval", "--checkpoint", "x", "--domain", "d", "--fading", "rayleig"],
    ["experiment", "table", "--validator", "imm"],
    ["up", "--backbone", "resnet"],
])
def test_a_typo_in_a_choice_is_one_line_and_exit_2(args):
    r = runner.invoke(app, args)
    assert r.exit_code == 2, r.output
    lines = _error_lines(r)
    assert len(lines) == 1 and lines[0].startswith("error: Invalid value for"), r.output
    assert "is not one of" in lines[0]


@pytest.mark.parametrize("old", ["--snr", "--source-snr", "--epochs", "--torch-device"])
def test_the_ambiguous_names_are_gone_from_every_command(old):
    assert [c for c, cmd in _commands().items() if old in _options(cmd)] == []


#: one default per meaning: every command that takes the option gives it the same default
SHARED = ["--backbone", "--weights", "--snr-source", "--link-snr", "--snr-target", "--adapt-after",
          "--source-epochs", "--adapt-epochs", "--finetune-epochs", "--compute", "--preset", "--devices"]


@pytest.mark.parametrize("option", SHARED)
def test_one_default_per_meaning(option):
    def norm(v):
        try:
            return float(v)
        except (TypeError, ValueError):
            return str(v)

    defaults = {c: norm(_options(cmd)[option].default) for c, cmd in _commands().items() if option in _options(cmd)}
    assert defaults, option
    assert len(set(defaults.values())) == 1, defaults


def test_the_defaults_are_the_documented_policy():
    opts = _options(_commands()["train"])
    assert opts["--backbone"].default == "mobilenet_v2" and opts["--weights"].default == "auto"
    assert _options(_commands()["adapter"])["--adapt-after"].default == 80


def test_the_process_option_blocks_are_declared_once_and_taken_by_every_process():
    cmds = _commands()
    for role in ("router", "device", "server", "adapter"):
        assert {"--system", "--zenoh-config", "--insecure", "--parent-pid", "--verbose"} <= set(_options(cmds[role]))
    for role in ("device", "server", "adapter"):
        assert {"--connect", "--key", "--key-file", "--insecure-dev-key", "--stats"} <= set(_options(cmds[role]))


def test_the_enums_are_the_domain_lists():
    from edge_emulator.adapt import METHODS
    from edge_emulator.adapt.config import PRESETS
    from edge_emulator.adapt.select import VALIDATORS
    from edge_emulator.channels.fading import CSI_MODES, FADING_KINDS
    from edge_emulator.channels.modem import bits_per_symbol
    from edge_emulator.channels.schedule import INTERPOLATIONS
    from edge_emulator.cli import options as o
    from edge_emulator.config import BACKBONES, CHANNELS

    def vals(e):
        return sorted(m.value for m in e)

    assert vals(o.Backbone) == sorted(BACKBONES) and vals(o.Channel) == sorted(CHANNELS)
    assert vals(o.Method) == sorted(METHODS) and vals(o.Preset) == sorted(PRESETS)
    assert vals(o.Validator) == sorted(VALIDATORS) and vals(o.Select) == sorted([*VALIDATORS, "auto", "none"])
    assert vals(o.Fading) == sorted(FADING_KINDS) and vals(o.CSI) == sorted(CSI_MODES)
    assert vals(o.Interp) == sorted(INTERPOLATIONS)
    assert all(bits_per_symbol(m.value) >= 2 for m in o.Modulation)


@pytest.fixture
def no_work(monkeypatch):
    """Any training, dataset or checkpoint access fails the test: the options must be refused first."""
    import edge_emulator.adapter.main
    import edge_emulator.cli.adapt
    import edge_emulator.emulator.up
    import edge_emulator.evaluate
    import edge_emulator.training.run
    from edge_emulator import checkpoint, pipeline

    def forbidden(*a, **k):
        raise AssertionError("work started before the options were checked")

    # every module imported first: a name bound at import time is patched where it is used
    for mod in (edge_emulator.training.run, edge_emulator.evaluate, pipeline, checkpoint):
        for name in ("open_dataset", "read_config", "load_checkpoint"):
            if hasattr(mod, name):
                monkeypatch.setattr(mod, name, forbidden)


@pytest.mark.parametrize("args,message", [
    (["up", "--devices", "8", "--link-snr", "2,0,-2,0"], "got 4 SNR values for 8 devices"),
    (["up", "--devices", "3", "--snr-source", "1,2"], "got 2 SNR values for 3 devices"),
    (["up", "--adapt-epochs", "0"], "epochs must be >= 1"),
    (["up", "--source-epochs", "0"], "epochs must be >= 1"),
    (["train", "--cr", "2", "--data", "/nonexistent"], "CR must be in (0, 1]"),
    (["train", "--snr-source", "1,2", "--data", "/nonexistent"], "SNR"),
    (["adapt", "--source", "a", "--target", "b", "--lambda1", "-1", "--data", "/nonexistent"], "lambda"),
    (["experiment", "snr-sweep", "--adapt-epochs", "0", "--data", "/nonexistent"], "epochs must be >= 1"),
    (["experiment", "table", "--channels", "anlog", "--data", "/nonexistent"], "--channels"),
    (["adapter", "--checkpoint", "/nonexistent", "--fps", "4"], "give both --fps and --t0"),
    (["adapter", "--checkpoint", "/nonexistent", "--batch-size", "1"], "batch"),
    (["server", "--checkpoint", "/nonexistent", "--deadline-ms", "0"], "--deadline-ms must be > 0"),
    (["eval", "--checkpoint", "/nonexistent", "--domain", "d", "--pilots", "0"], "pilots"),
    (["eval", "--checkpoint", "/nonexistent", "--domain", "d", "--fps", "0"], "--fps must be > 0"),
    (["server", "--checkpoint", "/nonexistent", "--connect", "127.0.0.1:7447"], "bad endpoint"),
    (["device", "--checkpoint", "/nonexistent", "--index", "0", "--system", "a/b"], "bad system id"),
    (["device", "--checkpoint", "/nonexistent", "--ids", "0-3"], "--ids needs --replay"),
    (["device", "--checkpoint", "/nonexistent", "--replay", "--ids", "5-2"], "bad range"),
    (["adapter", "--checkpoint", "/nonexistent", "--margin", "0"], "--margin must be within"),
    (["up", "--replay-procs", "2"], "--replay-procs needs --replay"),
    (["up", "--teacher-ensemble", "0"], "--teacher-ensemble must be within 1..8"),
    (["adapter", "--checkpoint", "/nonexistent", "--teacher-ensemble", "9"], "--teacher-ensemble must be within 1..8"),
    (["dashboard", "--connect", "127.0.0.1:7447"], "bad endpoint"),
])
def test_every_option_is_checked_before_any_work(args, message, no_work, tmp_path):
    r = runner.invoke(app, [*args, *(["--out", str(tmp_path / "out")] if args[0] == "up" else [])])
    assert r.exit_code == 2, r.output
    lines = _error_lines(r)
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], r.output
    assert not (tmp_path / "out").exists()


def test_debug_prints_the_traceback_behind_the_error():
    plain = runner.invoke(app, ["train", "--cr", "2"])
    assert plain.exit_code == 2 and "Traceback" not in plain.output
    for argv, env in ((["--debug", "train", "--cr", "2"], {}), (["train", "--cr", "2"], {"EDGE_EMU_DEBUG": "1"})):
        r = runner.invoke(app, argv, env=env)
        assert r.exit_code == 2 and "Traceback" in r.output and "ConfigError" in r.output, r.output
        assert r.output.strip().splitlines()[-1].startswith("error: CR must be in (0, 1]")


@pytest.mark.parametrize("exc", [RuntimeError("boom"), ValueError("boom"), KeyError("boom")])
def test_an_internal_error_is_not_a_user_mistake(exc, monkeypatch):
    import edge_emulator.training.run as tr

    def bug(*a, **k):
        raise exc

    monkeypatch.setattr(tr, "run_train", bug)
    r = runner.invoke(app, ["train", "--weights", "none"])
    assert r.exit_code == 1, r.output
    lines = _error_lines(r)
    assert len(lines) == 1 and lines[0].startswith(f"internal error: {type(exc).__name__}: "), r.output
    assert "--debug" in lines[0] and "Traceback" not in r.output


def test_logging_is_info_when_stderr_is_not_a_terminal(monkeypatch):
    import logging
    import sys

    from edge_emulator.cli._app import log_level

    monkeypatch.setattr(sys.stderr, "isatty", lambda: False, raising=False)
    assert log_level(False) == logging.INFO
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    assert log_level(False) == logging.WARNING and log_level(True) == logging.INFO


def _documented_commands() -> list[tuple[str, str, list[str]]]:
    """(file, command, --flags) of every `edge-emu ...` command line in README, docs/ and deploy/."""
    cmds = _commands()
    found = []
    files = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "deploy" / "README.md"]
    for f in files:
        for line in re.findall(r"edge-emu [^`\n|]+", f.read_text()):
            words = line.split()[1:]
            name = " ".join(words[:2]) if " ".join(words[:2]) in cmds else (words[0] if words else "")
            if name in cmds:
                found.append((f.name, name, [w.split("=")[0] for w in words if w.startswith("--")]))
    return found


def test_every_documented_flag_exists():
    cmds = _commands()
    docs = _documented_commands()
    assert len(docs) > 10
    bad = [(f, c, flag) for f, c, flags in docs for flag in flags
           if flag not in _options(cmds[c]) and flag != "--help"]
    assert bad == []


def test_deploy_files_pass_only_existing_flags():
    cmds = _commands()
    role_of = {"adapter.env": "adapter", "device.env": "device", "device-0.env": "device", "server.env": "server",
               "router.env": "router"}
    bad = []
    for name, role in role_of.items():
        text = (ROOT / "deploy" / "config" / name).read_text()
        for value in re.findall(r"^EDGE_EMU_\w+_ARGS=(.*)$", text, re.M):
            bad += [(name, w) for w in value.split() if w.startswith("--") and w not in _options(cmds[role])]
    assert bad == []

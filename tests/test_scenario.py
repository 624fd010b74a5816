"""Scenarios (issue 11, section 3), fast parts: the file format and its checks, the shipped
scenarios by name, the domain translation on the built-in data, the link plan (SNR schedule and
domain timeline) and its signature, what a device applies per frame, the timeline driver against a
fake clock, and the report's windows, rounds, effects, outages and PNG."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest
import torch

from edge_emulator.emulator import scenario as S
from edge_emulator.emulator import scenario_report as SR
from edge_emulator.emulator.timeline import Sampler, Timeline, TimelineState
from edge_emulator.transport import WireError, encode

KEY = bytes(range(32))
BUILTIN = ["clutter", "render", "webcam"]
PACS = ["art_painting", "cartoon", "photo", "sketch"]

GOOD = """
name = "t"
[run]
target = "art_painting"
source = "photo"
duration = 60
link_snr = "5"
[builtin]
source = "render"
domains = { art_painting = "clutter", cartoon = "webcam" }
[[events]]
at = 10
kind = "snr"
link = 2
to = -15
ramp = 4
[[events]]
at = 20
kind = "domain"
domain = "cartoon"
[[events]]
at = 30
kind = "device_down"
device = 3
[[events]]
at = 40
kind = "device_up"
device = 3
"""


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


# --------------------------------------------------------------------------- the file
def test_shipped_scenarios_load_by_name():
    found = S.shipped()
    assert {"drift", "fade", "outage"} <= set(found)
    for name in found:
        s = S.load(name)
        assert s.name == name and s.events, name
        s.for_domains(BUILTIN)  # every shipped scenario runs on the built-in data too
        s.for_domains(PACS)
    d = S.load("drift")
    kinds = [S.event_kind(e) for e in d.events]
    assert kinds == ["snr", "domain", "device_down", "device_up"]
    snr = d.events[0]
    assert (snr.link, snr.to) == (2, -15) and d.run.link_snr == "5"
    assert d.run.source == "photo" and d.domains() == ["art_painting", "cartoon"]
    assert (d.events[2].device, d.events[3].device) == (3, 3) and d.events[2].at < d.events[3].at


def test_a_path_and_an_unknown_name(tmp_path):
    p = write(tmp_path, GOOD)
    assert S.load(str(p)).name == "t"
    with pytest.raises(S.ScenarioError, match="unknown scenario 'nope'.*drift"):
        S.load("nope")
    with pytest.raises(S.ScenarioError, match="not found"):
        S.load(str(tmp_path / "missing.toml"))


@pytest.mark.parametrize("edit,field", [
    (("duration = 60", "duration = \"long\""), "run.duration"),
    (("link = 2", "link = 5"), "events[0].link"),
    (("link = 2", "link = 0"), "events[0].link"),
    (("ramp = 4", "ramp = -1"), "events[0].ramp"),
    (("to = -15", "to = -99"), "events[0].to"),
    (("at = 20", "at = 61"), "events[1].at"),
    (("kind = \"domain\"", "kind = \"earthquake\""), "events[1]"),
    (("domain = \"cartoon\"", "domian = \"cartoon\""), "events[1]"),
    (("device = 3\n[[events]]\nat = 40\nkind = \"device_up\"\ndevice = 3", "device = 3\n[[events]]\nat = 40\nkind = \"device_up\"\ndevice = 2"), "events[3].device"),
    (("target = \"art_painting\"\n", ""), "run"),
    (("name = \"t\"", "name = \"t\"\ncolour = \"red\""), "colour"),
    (("link_snr = \"5\"", "link_snr = \"5,5\""), "run.link_snr"),
    (("[[events]]\nat = 20", "[[events]]\nat = 12\nkind = \"snr\"\nlink = 2\nto = 0\n[[events]]\nat = 20"), "events[1].at"),
])
def test_bad_files_name_the_field_in_one_line(tmp_path, edit, field):
    old, new = edit
    assert old in GOOD
    p = write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(S.ScenarioError) as ei:
        S.load(p)
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith("scenario s.toml: ") and field in msg, msg


def test_not_toml_and_every_device_down(tmp_path):
    with pytest.raises(S.ScenarioError, match="not valid TOML"):
        S.load(write(tmp_path, "[run\n"))
    downs = "".join(f"\n[[events]]\nat = {5 + k}\nkind = \"device_down\"\ndevice = {k}\n" for k in (1, 2, 3, 4))
    with pytest.raises(S.ScenarioError, match=r"events\[3\].device: every device would be down"):
        S.load(write(tmp_path, "[run]\ntarget = \"a\"\nduration = 30\n" + downs))


def test_domains_on_the_builtin_data_and_elsewhere(tmp_path):
    s = S.load(write(tmp_path, GOOD))
    b = s.for_domains(BUILTIN)
    assert (b.run.source, b.run.target) == ("render", "clutter")
    assert b.domains() == ["clutter", "webcam"]
    assert s.for_domains(PACS) is s  # names used as they are
    with pytest.raises(S.ScenarioError, match="run.target: unknown domain 'art_painting'"):
        s.for_domains(["a", "b"])
    nob = S.load(write(tmp_path, GOOD.split("[builtin]")[0] + GOOD.split("domains = { art_painting = \"clutter\", cartoon = \"webcam\" }")[1], "n.toml"))
    with pytest.raises(S.ScenarioError, match="builtin: .*no \\[builtin\\] table"):
        nob.for_domains(BUILTIN)


# --------------------------------------------------------------------------- the link plan
def test_link_plan_step_ramp_and_domains(tmp_path):
    text = GOOD.replace("[[events]]\nat = 20", "[[events]]\nat = 25\nkind = \"snr\"\nlink = 4\nto = 0\n[[events]]\nat = 20")
    plan = S.load(write(tmp_path, text)).link_plan([5.0, 5.0, 5.0, 10.0])
    at = plan.snr_at
    assert at(0) == [5, 5, 5, 10] and at(9.99) == [5, 5, 5, 10]
    assert at(12)[1] == pytest.approx(5 - 20 * 2 / 4)  # linear in dB over the 4 s ramp
    assert at(14)[1] == pytest.approx(-15) and at(59)[1] == pytest.approx(-15)
    assert at(24.99)[3] == pytest.approx(10, abs=0.1) and at(25)[3] == pytest.approx(0)  # a step
    assert [at(t)[0] for t in (0, 30, 60)] == [5, 5, 5]
    assert [plan.domain_at(t) for t in (0, 19.9, 20, 55)] == ["art_painting", "art_painting", "cartoon", "cartoon"]


def test_plan_message_is_signed_and_followed_per_frame(tmp_path):
    from edge_emulator.device.plan import PlanFollower

    plan = S.load(write(tmp_path, GOOD)).link_plan([5.0] * 4)
    origin = 1_000.0
    msg = plan.to_message(origin)
    msg["sig"] = S.plan_signature(KEY, msg, "lab")
    payload = encode("link_plan", **msg)
    f = PlanFollower(KEY, "lab", domains=["art_painting", "cartoon"])
    assert f.at(origin + 12) is None  # no plan yet: the device keeps its own link and domain
    f.on_message(payload)
    snr, dom = f.at(origin + 12)
    assert snr[1] == pytest.approx(-5) and dom == "art_painting"
    assert f.at(origin + 21)[1] == "cartoon"
    for who, why in [(PlanFollower(bytes(32), "lab"), "bad_signature"), (PlanFollower(KEY, "other"), "bad_signature"),
                     (PlanFollower(KEY, "lab", domains=["art_painting"]), "unknown_domain")]:
        with pytest.raises(WireError) as ei:
            who.on_message(payload)
        assert ei.value.reason == why
        assert who.at(origin + 12) is None
    unsigned = dict(msg, sig=None)
    with pytest.raises(WireError) as ei:
        PlanFollower(KEY, "lab").on_message(encode("link_plan", **unsigned))
    assert ei.value.reason == "no_signature"


def test_device_core_applies_a_new_snr():
    """The device's channel output power is 1 + 10^(-SNR/10) (unit-power compressor output), at the
    SNR set at run time."""
    from edge_emulator.config import SystemConfig
    from edge_emulator.device.core import DeviceCore
    from edge_emulator.models import EdgeInferenceSystem
    from edge_emulator.transport import RejectCounter

    torch.manual_seed(0)
    cfg = SystemConfig(num_classes=3, classes=["a", "b", "c"], num_devices=2, backbone="resnet18", feature_dim=256,
                       cr=0.5, snr_db=[20.0, 20.0])
    core = DeviceCore(EdgeInferenceSystem(cfg, None).eval(), 1, key=KEY, rejects=RejectCounter(), backbone=False)

    def power() -> float:
        f = torch.randn(400, 256)
        return float(torch.stack([core.encode_feature(x) for x in f]).pow(2).mean())

    p20 = power()
    core.set_snr(-10.0)
    p_10 = power()
    assert core.snr_db == -10.0 and core.status()["info"]["snr_db"] == -10.0
    assert p20 == pytest.approx(1 + 10 ** -2, rel=0.1)
    assert p_10 == pytest.approx(1 + 10 ** 1, rel=0.1)


def test_domain_switch_and_follow():
    from edge_emulator.device.main import DomainSwitch, follow

    class Src:
        backbone = False

        def __init__(self, name):
            self.name = name

        def envelopes(self, core, frame, t):
            return self.name, frame

    class Agent:  # what follow() touches of a DeviceAgent
        def __init__(self, k):
            self.k, self.domain, self.snr = k, None, None

        def set_snr(self, v):
            self.snr = v

    sw = DomainSwitch({"a": Src("a"), "b": Src("b")}, "a")
    agents = [Agent(2), Agent(3)]
    assert sw.envelopes(None, 7, 0.0) == ("a", 7)
    follow(None, agents, sw)
    assert sw.domain == "a" and agents[0].snr is None
    follow(([1.0, 2.0, 3.0, 4.0], "b"), agents, sw)
    assert sw.envelopes(None, 8, 0.0) == ("b", 8)
    assert [(a.snr, a.domain) for a in agents] == [(3.0, "b"), (4.0, "b")]


# --------------------------------------------------------------------------- the timeline
class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class Recorder:
    def __init__(self):
        self.calls = []

    def device_down(self, k):
        self.calls.append(("down", k))
        return {"process": f"device-{k}"}

    def device_up(self, k):
        self.calls.append(("up", k))
        return {"process": f"device-{k}"}


def test_timeline_fires_events_at_their_times(tmp_path):
    s = S.load(write(tmp_path, GOOD))
    clock, act = FakeClock(), Recorder()
    tl = Timeline(s.events, act, clock)
    assert tl.state is TimelineState.READY
    tl.start()
    assert tl.state is TimelineState.RUNNING
    seen = []
    for t in [0, 5, 9.99, 10, 15, 29.9, 30.0, 31, 45, 50]:
        clock.t = 100.0 + t
        seen += [(t, f.kind, f.at) for f in tl.poll()]
    assert seen == [(10, "snr", 10.0), (29.9, "domain", 20.0), (30.0, "device_down", 30.0), (45, "device_up", 40.0)]
    assert act.calls == [("down", 2), ("up", 2)]  # device 3 is index 2
    assert tl.state is TimelineState.DONE and tl.poll() == []
    assert [f.t for f in tl.fired] == [10, 29.9, 30.0, 45]
    assert tl.fired[2].detail == {"process": "device-2"}


def test_timeline_fires_late_events_in_order(tmp_path):
    """A loop that wakes up late fires everything due, in time order."""
    s = S.load(write(tmp_path, GOOD))
    clock, act = FakeClock(0.0), Recorder()
    tl = Timeline(s.events, act, clock)
    tl.start(0.0)
    clock.t = 100.0
    assert [f.kind for f in tl.poll()] == ["snr", "domain", "device_down", "device_up"]


def test_sampler(tmp_path):
    plan = S.load(write(tmp_path, GOOD)).link_plan([5.0] * 4)
    snaps = iter([{"version": 0, "snr": [5.1, 4.9, None, 5.0], "adapter": {"state": "collecting", "version": 0},
                   "devices_up": [0, 1, 2, 3]},
                  {"version": 1, "snr": [5.0, -10.0, 5.0, 5.0], "adapter": {"state": "committed", "version": 1},
                   "devices_up": [0, 1, 3]}])
    sm = Sampler(plan, lambda: next(snaps), period_s=1.0)
    assert sm.maybe(0.0) is not None and sm.maybe(0.5) is None
    s2 = sm.maybe(20.5)
    assert s2.snr_set[1] == pytest.approx(-15) and s2.snr_est[1] == -10.0 and s2.domain == "cartoon"
    ch = SR.adapter_changes(sm.to_list())
    assert [(c["state"], c["version"]) for c in ch] == [("collecting", 0), ("committed", 1)]


# --------------------------------------------------------------------------- the report
def _records(fps: float = 4.0, seconds: float = 40.0):
    """Frames at 4 fps from t = 0; correct before 10 s, wrong in [10, 20), correct after (v1 from 20 s);
    device index 2 missing in [25, 30)."""
    out = []
    for n in range(int(fps * seconds)):
        t = n / fps
        v = 1 if t >= 20 else 0
        pred = 1 if 10 <= t < 20 else 0
        missing = (2,) if 25 <= t < 30 else ()
        out.append((n, v, pred, 0, not missing, missing))
    return out


def test_windows_rounds_effects_and_outages():
    recs = _records()
    t_of = SR.frame_time(t0=500.0, fps=4.0, origin=500.0)
    w = SR.windows(recs, t_of, 10.0, 40.0, domain_at=lambda t: "a" if t < 20 else "b")
    assert [x["accuracy"] for x in w] == [1.0, 0.0, 1.0, 1.0]
    assert [x["version"] for x in w] == [0, 0, 1, 1] and [x["frames"] for x in w] == [40] * 4
    assert [x["domain"] for x in w] == ["a", "a", "b", "b"]
    assert w[2]["missing"] == {"2": 20} and w[2]["complete"] == 20
    rn = SR.rounds([{"version": 0}, {"version": 1, "switch_frame": 80, "adaptation": {"snr_target": [0.0]}}], {}, t_of)
    assert [(r["version"], r["switch_frame"], r["t_switch"], r["snr_target"], r["trigger"]) for r in rn] == \
        [(1, 80, 20.0, [0.0], None)]  # an adaptation service without round records: one per version
    fired = [{"at": 10.0, "t": 10.0, "kind": "snr", "text": "link 2 to -15 dB", "detail": {}},
             {"at": 25.0, "t": 25.0, "kind": "device_down", "text": "device 3 down", "detail": {"process": "device-2"}},
             {"at": 30.0, "t": 30.0, "kind": "device_up", "text": "device 3 up", "detail": {"process": "device-2"}}]
    eff = SR.event_effects(fired, rn, recs, t_of, 10.0, 40.0)
    assert len(eff) == 1
    e = eff[0]
    assert (e["accuracy_before"], e["accuracy_until_switch"], e["accuracy_after_switch"]) == (1.0, 0.0, 1.0)
    assert e["seconds_to_switch"] == 10.0 and e["switch_version"] == 1
    out = SR.outages(fired, recs, t_of)
    assert out == [{"device": 3, "index": 2, "down_at": 25.0, "up_at": 30.0, "views_stopped_at": 25.0,
                    "views_back_at": 30.0, "seconds_back_after_restart": 0.0, "frames_without_it": 20}]


def test_plot_timeline_writes_a_png(tmp_path):
    recs = _records()
    t_of = SR.frame_time(0.0, 4.0, 0.0)
    w = SR.windows(recs, t_of, 10.0, 40.0)
    samples = [{"t": float(t), "snr_set": [5.0, 5.0 if t < 10 else -15.0], "snr_est": [5.2, None if t < 2 else 4.0]}
               for t in range(40)]
    fired = [{"at": 10.0, "t": 10.0, "kind": "snr", "text": "link 2 to -15 dB", "detail": {}}]
    rn = [{"version": 1, "t_switch": 20.0, "trigger": "channel"}]
    p = SR.plot_timeline(tmp_path / "t.png", w, samples, fired, rn, title="t")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000


def test_summary_lines_tell_the_scenario():
    from edge_emulator.emulator.summary import scenario_lines

    sc = {"name": "drift", "window_s": 10.0, "not_fired": [],
          "events": [{"t": 10.2, "text": "link 2 to -15 dB"}],
          "rounds": [{"number": 2, "version": 1, "t_switch": 20.0, "t_start": 12.0, "trigger": "channel", "step": "kd",
                      "snr_target": [5.0, -15.0], "failed": None, "outcome": "committed", "accuracy_before": 0.25,
                      "accuracy_after": 0.75}],
          "windows": [{"t0": 0.0, "accuracy": 0.5, "version": 0}, {"t0": 10.0, "accuracy": None, "version": None}],
          "event_effects": [], "device_outages": []}
    lines = scenario_lines(sc)
    assert lines[0].startswith("Scenario drift: 10 s link 2 to -15 dB")
    assert lines[1] == ("  round 2 (channel, step kd, target SNR 5 -15 dB): opened at 12 s, version 1 live at 20 s: "
                        "25.0 % before, 75.0 % after")
    assert "0s:50%(v0) 10s:-(v-)" in lines[2]


def test_set_curves_are_the_plans_breakpoints(tmp_path):
    plan = S.load(write(tmp_path, GOOD)).link_plan([5.0] * 4)
    c = SR.set_curves(plan, 60.0)
    assert c[0] == [[0.0, 5.0], [60.0, 5.0]]
    assert c[1] == [[0.0, 5.0], [10.0, 5.0], [14.0, -15.0], [60.0, -15.0]]
    for t, v in c[1]:
        assert plan.snr_at(t)[1] == pytest.approx(v)


def test_rounds_from_the_adapters_records():
    """The adaptation service's round records (trigger, inputs, outcome): times in scenario seconds,
    the switch from the version's switch frame, the accuracy around each."""
    recs = _records()
    t_of = SR.frame_time(t0=1000.0, fps=4.0, origin=1000.0)
    adapter_rounds = [
        {"number": 1, "trigger": "initial", "reason": "first samples in", "started_at": 1002.0, "ended_at": 1008.0,
         "outcome": "committed", "version": 1, "inputs": {"snr_db": [5.0, 5.0], "step": "dasein", "cr": 0.1,
                                                          "symbols_per_frame": 512, "n_target": 8}},
        {"number": 2, "trigger": "channel", "reason": "link 2 moved", "started_at": 1012.0, "training_at": 1012.0,
         "ended_at": None, "outcome": "running", "version": None, "inputs": {"snr_db": [5.0, -15.0], "step": "kd"}},
    ]
    rollouts = {1: {"switch_frame": 80, "cr": 0.1}}
    rn = SR.rounds([{"version": 0}, {"version": 1, "switch_frame": 80}], rollouts, t_of, adapter_rounds, 1000.0)
    assert [(r["number"], r["trigger"], r["t_start"], r["t_switch"], r["step"], r["outcome"]) for r in rn] == \
        [(1, "initial", 2.0, 20.0, "dasein", "committed"), (2, "channel", 12.0, None, "kd", "running")]
    assert rn[0]["symbols_per_frame"] == 512 and rn[1]["snr_target"] == [5.0, -15.0]
    SR.round_accuracy(rn, recs, t_of, 10.0, 40.0)
    assert (rn[0]["accuracy_before"], rn[0]["accuracy_after"]) == (1.0, 1.0)  # [-8, 2) and [20, 30)
    assert rn[1]["accuracy_before"] == pytest.approx(0.8) and "accuracy_after" not in rn[1]  # [2, 12): 8 s of 10 right


# --------------------------------------------------------------------------- up's options
def test_scenario_sets_ups_options_unless_given(tmp_path):
    from edge_emulator.emulator.up import UpOptions, scenario_for_data, scenario_options

    o = scenario_options(UpOptions(scenario="drift"))
    assert (o.devices, o.target, o.source, o.duration, o.link_snr) == (4, "art_painting", "photo", 600.0, "5")
    o = scenario_options(UpOptions(scenario="drift", duration=30.0, link_snr="8"))
    assert (o.duration, o.link_snr) == (30.0, "8")
    o = scenario_options(UpOptions(scenario="drift", duration=120.0), explicit={"duration"})  # given, = the default
    assert o.duration == 120.0 and scenario_options(o) is o  # resolved once
    data = tmp_path / "data"  # a dataset with the built-in domains: the [builtin] table applies
    for d in ("clutter", "render", "webcam"):
        (data / d / "circle").mkdir(parents=True)
        (data / d / "circle" / "a.png").write_bytes(b"")
    o = scenario_for_data(scenario_options(UpOptions(scenario="drift", data=str(data))))
    assert (o.target, o.source, o.scenario.domains()) == ("clutter", "render", ["clutter", "webcam"])


@pytest.mark.parametrize("args,message", [
    (["--scenario", "nope"], "unknown scenario 'nope'"),
    (["--scenario", "drift", "--devices", "3"], "written for 4 devices"),
    (["--scenario", "drift", "--target", "sketch"], "starts on art_painting"),
    (["--scenario", "drift", "--after-redeploy", "5"], "exclude each other"),
    (["--scenario", "drift", "--adapt-epochs", "0"], "epochs must be >= 1"),
])
def test_up_scenario_errors_are_one_line_exit_2(args, message, tmp_path):
    from typer.testing import CliRunner

    from edge_emulator.cli import app

    r = CliRunner().invoke(app, ["up", *args, "--out", str(tmp_path / "out")])
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], r.output
    assert not (tmp_path / "out").exists()


def test_up_scenario_bad_file_is_one_line_exit_2(tmp_path):
    from typer.testing import CliRunner

    from edge_emulator.cli import app

    p = write(tmp_path, GOOD.replace("link = 2", "link = 9"))
    r = CliRunner().invoke(app, ["up", "--scenario", str(p), "--out", str(tmp_path / "out")])
    assert r.exit_code == 2 and r.output.strip() == "error: scenario s.toml: events[0].link: 9 is outside 1..4", r.output


def test_an_event_is_credited_to_the_round_it_called_for():
    """A late initial round going live after a fade is not the fade's recovery: the channel round is."""
    recs = _records()
    t_of = SR.frame_time(0.0, 4.0, 0.0)
    rn = [{"version": 1, "t_switch": 12.0, "trigger": "initial"}, {"version": 2, "t_switch": 20.0, "trigger": "channel"}]
    fired = [{"at": 10.0, "t": 10.0, "kind": "snr", "text": "link 2 to -15 dB", "detail": {}}]
    (e,) = SR.event_effects(fired, rn, recs, t_of, 10.0, 40.0)
    assert (e["switch_version"], e["switch_trigger"], e["seconds_to_switch"]) == (2, "channel", 10.0)
    fired[0]["kind"] = "domain"  # no domain round: the first switch after it
    (e,) = SR.event_effects(fired, rn, recs, t_of, 10.0, 40.0)
    assert (e["switch_version"], e["switch_trigger"]) == (1, "initial")

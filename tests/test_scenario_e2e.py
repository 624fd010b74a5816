"""``up --scenario`` end to end (issue 11, section 3): real processes, real Zenoh on 127.0.0.1
(multicast scouting off), replayed devices on the built-in data, a 70 s timeline: device 3 is
killed and restarted, link 2 steps from 20 to -15 dB, the stream switches from render to clutter.
The restart comes first: a process that starts on a loaded machine takes tens of seconds (imports,
the checkpoint, the feature cache), and the run leaves it 56 s to be back.

Checked from the report: the windows (each with frames and the version live), every event fired,
the server's SNR estimate of the faded link dropped while the others stayed, the stream's domain
switched on the devices, device 3's views stopped and came back (its two incarnations' frames
both counted), nothing lost, nothing decoded across versions, the PNG written. No timed assertion:
every bound is generous (a loaded 2-core machine).
"""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

SCENARIO = """
name = "e2e"
description = "test timeline"
[run]
devices = 4
target = "render"
duration = 70
link_snr = "20"
window = 10
[[events]]
at = 8
kind = "device_down"
device = 3
[[events]]
at = 14
kind = "device_up"
device = 3
[[events]]
at = 20
kind = "snr"
link = 2
to = -15
[[events]]
at = 30
kind = "domain"
domain = "clutter"
"""


@pytest.fixture(scope="module")
def ckpt(builtin_small, tmp_path_factory) -> Path:
    """A small source model: resnet18 (random init), trained on 'render' at 20 dB."""
    from edge_emulator.config import TrainConfig
    from edge_emulator.training.run import run_train

    out = tmp_path_factory.mktemp("scn") / "source"
    run_train(data=str(builtin_small), source="render", out=out, backbone="resnet18", weights="none",
              snr_db=[20.0] * 4, train_cfg=TrainConfig(epochs=10, seed=0), show_progress=False)
    return out


def test_up_scenario_end_to_end(ckpt, builtin_small, tmp_path):
    from edge_emulator.emulator.up import UpOptions, run_up

    scn = tmp_path / "e2e.toml"
    scn.write_text(textwrap.dedent(SCENARIO))
    out = tmp_path / "up"
    lines: list[str] = []
    r = run_up(UpOptions(checkpoint=ckpt, data=str(builtin_small), scenario=str(scn), adapt_after=100_000,
                         out=out, live=False, startup_timeout=240, replay=True, replay_procs=1),
               say=lines.append)
    sc = r["scenario"]
    on_disk = json.loads(Path(r["report_path"]).read_text())
    assert on_disk["scenario"]["name"] == "e2e"
    # the run took the scenario's [run] table; device 3 (index 2) alone in its process
    assert r["devices"] == 4 and r["link_snr_db"] == [20.0] * 4 and r["device_processes"] == 2
    # every event fired, in order, at (or after) its time
    assert [(e["kind"], e["at"]) for e in sc["events"]] == [("device_down", 8.0), ("device_up", 14.0), ("snr", 20.0),
                                                             ("domain", 30.0)]
    assert all(e["t"] >= e["at"] for e in sc["events"]) and not sc["not_fired"]
    # windows: 7 of 10 s, each with frames and the version live in it
    w = sc["windows"]
    assert [x["t0"] for x in w] == [0, 10, 20, 30, 40, 50, 60]
    assert all(x["frames"] > 0 and x["accuracy"] is not None and x["version"] is not None for x in w), w
    assert [x["domain"] for x in w] == ["render"] * 3 + ["clutter"] * 4
    # the faded link: the plan set it, the server's estimate followed; the others stayed high
    late = [s for s in sc["samples"] if s["t"] >= 45 and s["snr_est"]]
    assert late, sc["samples"][-3:]
    assert all(s["snr_set"][1] == pytest.approx(-15) and s["snr_set"][0] == pytest.approx(20) for s in late)
    assert max(s["snr_est"][1] for s in late) < 0, [s["snr_est"] for s in late]
    assert min(s["snr_est"][0] for s in late) > 10, [s["snr_est"] for s in late]
    assert r["snr_estimate_db"][1] < 0 < 10 < r["snr_estimate_db"][3]
    # the stream switched domain on the devices (their last stats)
    for k in range(4):
        st = json.loads((out / "stats" / f"device-{k}.json").read_text())
        assert st["domain"] == "clutter", (k, st["domain"])
    # device 3 died and came back: its views stopped, then reached the server again
    (o,) = sc["device_outages"]
    assert o["device"] == 3 and o["views_stopped_at"] is not None and o["views_stopped_at"] >= 7.0
    assert o["views_back_at"] is not None and o["views_back_at"] >= 14.0, o
    assert o["frames_without_it"] > 0
    assert (out / "stats" / "device-2.inc1.json").is_file()  # the dead incarnation's stats are kept
    assert not r["crashed"], r["crashed"]
    assert r["frames_lost"] == 0 and r["mismatched_version_frames"] == 0
    assert r["rejected_messages"]["total"] == 0, r["rejected_messages"]
    # the PNG, its path in the report and printed
    png = Path(sc["png"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from edge_emulator.emulator.summary import summary_lines

    assert summary_lines(r)[-1] == f"Timeline plot: {png}"

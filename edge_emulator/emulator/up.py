"""`edge-emu up`: the whole emulated system on this machine, as separate OS processes.

1. a source model (trained first on the built-in data when no checkpoint is given);
2. the router, the edge server, the adaptation service and K devices, each its own process
   (and process group) talking over Zenoh on 127.0.0.1, with a fresh random signing key;
3. streaming of the target domain at ``fps``; the adaptation service collects the devices'
   unlabeled features, runs DASEIN after ``adapt_after`` samples and rolls the new version
   out live; a live table shows the stream;
4. after ``duration`` seconds (or ``after_redeploy`` seconds after the redeploy) the devices
   stop, the server finishes the last frames, everything stops, and the report is written.

With a scenario (``--scenario``, :mod:`.scenario`) its ``[run]`` table sets the options not given
explicitly; once streaming starts ``up`` publishes the scenario's signed link plan (each link's SNR
and the stream's domain over time, followed per frame by every device), fires the device failures
at their times (:mod:`.timeline`), samples the run every second, and the report adds accuracy per
time window, the rounds, each event's effect and a PNG of the timeline (:mod:`.scenario_report`).

Ctrl-C / SIGTERM stop every child (SIGTERM to its group, then SIGKILL), none is left behind.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import DEFAULT_ADAPT_AFTER, DEFAULT_SNR_SOURCE, DEFAULT_VIEW_DROPOUT, TrainConfig
from ..transport import KeySpace, ZenohConfig, free_port, open_session
from .common import FrameRanges, write_json_atomic
from .stages import merge as merge_stages
from .procs import Child, child_env, write_key_file, wait_port
from .scenario_run import ScenarioRun

log = logging.getLogger(__name__)

#: the demo's scenario: a source model trained at DEMO_SNR_SOURCE, devices on harsher links
DEMO_SNR_SOURCE = "10"
DEMO_LINK_SNR = "2,0,-2,0"


@dataclass
class UpOptions:
    devices: int = 4
    data: str | None = None
    source: str | None = None
    target: str | None = None
    checkpoint: Path | None = None
    fps: float = 4.0
    duration: float = 120.0
    adapt_after: int = DEFAULT_ADAPT_AFTER
    report: Path | None = None
    out: Path = Path("runs/up")
    link_snr: str | None = None  # the devices' actual links (None: the checkpoint's SNR)
    snr_target: str | None = None  # DASEIN step-2 SNR override (None: the server's estimate)
    after_redeploy: float | None = None  # stop this long after the redeploy (None: run the duration)
    # source training when no checkpoint is given (the defaults of `edge-emu train`)
    backbone: str = "mobilenet_v2"
    weights: str = "auto"  # auto | imagenet | none | PATH (models.extractor.resolve_weights)
    source_epochs: int = TrainConfig.epochs
    snr_source: str = f"{DEFAULT_SNR_SOURCE:g}"
    cr: float = 0.1
    view_dropout: float = DEFAULT_VIEW_DROPOUT  # source training and every adaptation round (config.py)
    builtin_per_class: int = 40
    max_per_class: int | None = None  # None: the checkpoint's (20 per class when training on built-in data)
    # adaptation (None: the preset's, as in `edge-emu adapt`)
    adapt_epochs: int | None = None
    finetune_epochs: int | None = None
    teacher_ensemble: int = 1  # the adapter's --teacher-ensemble (config.TEACHER_ENSEMBLE)
    # processes
    deadline_ms: float = 500.0
    offer_every: int = 1
    window: int = 100
    system: str = "default"
    port: int | None = None
    startup_timeout: float = 240.0
    live: bool | None = None  # None: a live table when stdout is a terminal
    seed: int = 0
    verbose: bool = False
    extra_device_args: list[str] = field(default_factory=list)
    # replayed devices (edge-emu device --replay): cached backbone features, many ids per process
    replay: bool = False
    replay_procs: int | None = None  # processes that host the K devices (None: one per 32 devices)
    # a scenario (emulator/scenario.py): a file, a shipped name, or a loaded Scenario (scenario_options)
    scenario: Any = None


def demo_options(out: Path, duration: float = 150.0, **overrides) -> UpOptions:
    """What ``make demo`` (``edge-emu demo``) runs: ``up --devices 4`` on the built-in data, the source
    model trained first on ``render`` at 10 dB for 30 epochs (MobileNetV2 ImageNet features when they
    resolve), the devices replaying ``clutter`` over harsher links, one live redeploy (30 + 10 epochs),
    stopped 40 s after it."""
    kw = dict(devices=4, out=Path(out), duration=duration, adapt_after=80, adapt_epochs=30, finetune_epochs=10,
              after_redeploy=40.0, link_snr=DEMO_LINK_SNR, snr_source=DEMO_SNR_SOURCE,
              source_epochs=30)
    kw.update(overrides)
    return UpOptions(**kw)


class Stopped(Exception):
    pass


def _train_source(o: UpOptions, out: Path, say, snr_source: list[float]) -> Path:
    from ..config import TrainConfig
    from ..training.run import run_train

    snr = ",".join(f"{s:g}" for s in sorted(set(snr_source)))
    say(f"no checkpoint given: training a source model ({o.backbone}, weights {o.weights}, {o.source_epochs} "
        f"epochs, SNR {snr} dB) on {'the built-in data' if o.data is None else o.data} ...")
    t0 = time.perf_counter()
    m = run_train(data=o.data, source=o.source, out=out, backbone=o.backbone, weights=o.weights, cr=o.cr,
                  snr_db=snr_source, num_devices=o.devices,
                  train_cfg=TrainConfig(epochs=o.source_epochs, seed=o.seed), view_dropout=o.view_dropout,
                  max_per_class=o.max_per_class if o.max_per_class is not None else (20 if o.data is None else None),
                  builtin_per_class=o.builtin_per_class, show_progress=False, say=say)
    tgt = ", ".join(f"{d} {a:.1%}" for d, a in m["target_accuracy"].items())
    say(f"source model: {m['source']} {m['source_accuracy']:.1%} (held out); other domains at {snr} dB: "
        f"{tgt} ({time.perf_counter() - t0:.0f} s)")
    return out


def _device_groups(K: int, o: UpOptions) -> list[list[int]]:
    """The device ids of each device process: one each (cameras), or contiguous ranges (replay);
    a device a scenario kills runs in a process of its own (its failure takes no other down)."""
    if not o.replay:
        return [[k] for k in range(K)]
    solo = sorted(_failing_devices(o))
    rest = [k for k in range(K) if k not in solo]
    n = o.replay_procs or max(1, -(-K // 32))
    n = max(1, min(n, len(rest))) if rest else 0
    groups = [rest[i * len(rest) // n:(i + 1) * len(rest) // n] for i in range(n)]
    return sorted([g for g in groups if g] + [[k] for k in solo])


def _ids_text(ids: list[int]) -> str:
    """``[0, 1, 3, 5, 6, 7]`` -> ``0-1,3,5-7`` (device --ids)."""
    out, i = [], 0
    while i < len(ids):
        j = i
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        out.append(f"{ids[i]}-{ids[j]}" if j > i else str(ids[i]))
        i = j + 1
    return ",".join(out)


def _failing_devices(o: UpOptions) -> set[int]:
    from .scenario import DeviceDown, Scenario

    if not isinstance(o.scenario, Scenario):
        return set()
    return {e.device - 1 for e in o.scenario.events if isinstance(e, DeviceDown)}


#: UpOptions fields a scenario's [run] table sets (when not given explicitly)
SCENARIO_FIELDS = {"devices": "devices", "source": "source", "target": "target", "duration": "duration",
                   "link_snr": "link_snr", "fps": "fps"}


def scenario_options(o: UpOptions, explicit: set[str] | None = None) -> UpOptions:
    """``o`` with its scenario loaded (a file or a shipped name) and checked, and its ``[run]``
    values set where the user gave none (``explicit``: the options given; default: those that
    differ from UpOptions'). Reads the scenario file only (no data: :func:`scenario_for_data`)."""
    from dataclasses import fields, replace

    from ..config import ConfigError
    from .scenario import Scenario, load

    if o.scenario is None or isinstance(o.scenario, Scenario):
        return o  # none, or resolved already
    if o.after_redeploy is not None:
        raise ConfigError("--after-redeploy and --scenario exclude each other (the scenario sets the duration)")
    scn = load(o.scenario)
    if explicit is None:
        defaults = {f.name: f.default for f in fields(UpOptions) if not callable(f.default_factory)}
        explicit = {n for n in SCENARIO_FIELDS if getattr(o, n) != defaults.get(n)}
    kw = {}
    for name, attr in SCENARIO_FIELDS.items():
        v = getattr(scn.run, attr)
        if name not in explicit and v is not None:
            kw[name] = f"{v:g}" if name == "link_snr" and isinstance(v, (int, float)) else \
                ",".join(f"{x:g}" for x in v) if name == "link_snr" and isinstance(v, list) else v
    out = replace(o, scenario=scn, **kw)
    if out.devices != scn.run.devices:
        raise ConfigError(f"--devices {out.devices}: scenario {scn.name} is written for {scn.run.devices} devices")
    if out.target != scn.run.target:
        raise ConfigError(f"--target {out.target}: scenario {scn.name} starts on {scn.run.target} (its run.target)")
    return out


def scenario_for_data(o: UpOptions) -> UpOptions:
    """The scenario's domains translated for the run's data (on the built-in data through its
    ``[builtin]`` table, :meth:`~.scenario.Scenario.for_domains`), and the stream's target (and
    the source, unless given otherwise) with them."""
    from dataclasses import replace

    scn = o.scenario
    if scn is None:
        return o
    t = scn.for_domains(_data_domains(o))
    if t is scn:
        return o
    return replace(o, scenario=t, target=t.run.target, source=t.run.source if o.source == scn.run.source else o.source)


def _data_domains(o: UpOptions) -> list[str]:
    from ..checkpoint import read_config
    from ..pipeline import open_dataset

    data = o.data
    if data is None and o.checkpoint:
        data = read_config(Path(o.checkpoint)).get("data")
    return list(open_dataset(data, per_class=o.builtin_per_class).domains)


def _replay_cache(ckpt: Path, o: UpOptions, max_per_class: int | None) -> None:
    """The target stream's backbone features (of every domain a scenario shows) in the user's
    cache, before the replay processes start."""
    from ..checkpoint import load_checkpoint
    from ..device.main import default_target
    from ..pipeline import Extractor, domain_features, open_dataset

    system, meta = load_checkpoint(ckpt, with_extractor=True)
    folder = open_dataset(o.data if o.data is not None else meta.get("data"), per_class=o.builtin_per_class)
    domain = o.target or default_target(folder, meta.get("source"))
    ex = Extractor(system.extractor, system.cfg.backbone, system.cfg.weights, meta.get("weights_identity", ""))
    domain_features(folder, _scenario_domains(o, domain), ex, system.cfg, max_per_class=max_per_class)


def _scenario_domains(o: UpOptions, domain: str) -> list[str]:
    return [domain] + [d for d in (o.scenario.domains() if o.scenario is not None else []) if d != domain]


def check_options(o: UpOptions) -> dict[str, list[float] | None]:
    """Every option, checked before any work (no source model is trained for a run that would fail);
    returns the parsed SNRs (link_snr, snr_target, snr_source; None: not given)."""
    from ..adapt.config import DEFAULT_PRESET, AdaptConfig
    from ..config import ConfigError, SystemConfig, TrainConfig, parse_snr
    from ..models.view_dropout import check_rate

    if o.devices < 1:
        raise ConfigError(f"--devices must be >= 1, got {o.devices}")
    if not 1 <= o.teacher_ensemble <= 8:
        raise ConfigError(f"--teacher-ensemble must be within 1..8, got {o.teacher_ensemble}")
    for name, v in (("--fps", o.fps), ("--duration", o.duration)):
        if not v > 0:
            raise ConfigError(f"{name} must be > 0, got {v}")
    if o.adapt_after < 1:
        raise ConfigError(f"--adapt-after must be >= 1, got {o.adapt_after}")
    if o.replay_procs is not None and not (o.replay and o.replay_procs >= 1):
        raise ConfigError("--replay-procs needs --replay and must be >= 1")
    snrs = {name: parse_snr(getattr(o, name), o.devices) if getattr(o, name) else None
            for name in ("link_snr", "snr_target", "snr_source")}
    AdaptConfig.from_preset(DEFAULT_PRESET, epochs=o.adapt_epochs, finetune_epochs=o.finetune_epochs).validate()
    if not o.checkpoint:
        TrainConfig(epochs=o.source_epochs, seed=o.seed).validate()
        SystemConfig(num_classes=2, num_devices=o.devices, backbone=o.backbone, feature_dim=1, cr=o.cr,
                     snr_db=snrs["snr_source"])
    check_rate(o.view_dropout)
    return snrs


def _live_table(snap: dict, K: int, elapsed: float, o: UpOptions, link_snr: list[float] | None):
    from rich.table import Table

    t = Table(title=f"edge-emu up: {K} devices, {o.fps:g} fps, {elapsed:.0f}/{o.duration:.0f} s", expand=False)
    for c in ("frames", "frames/s", "latency p50 / p99 ms", f"accuracy (last {o.window})", "version",
              "devices up", "SNR est. dB", "adaptation"):
        t.add_column(c)
    lat = "-" if snap["latency_p50"] is None else f"{snap['latency_p50']:.1f} / {snap['latency_p99']:.1f}"
    acc = "-" if snap["accuracy"] is None else f"{snap['accuracy']:.1%}"
    snr = _snr_text(snap["snr"])
    if link_snr:
        snr += f" (set {_snr_text(link_snr)})"
    a = snap["adapter"]
    ad = "-" if not a else f"{a['state']} {a.get('detail') or ''}" + (
        f" {a['progress']:.0%}" if a["state"] == "training" and a.get("progress") is not None else "")
    t.add_row(str(snap["frames"]), f"{snap['fps']:.1f}", lat, acc, str(snap["version"]),
              f"{len(snap['devices_up'])}/{K}" + (" +server" if snap["server_up"] else ""), snr, ad)
    return t


def _snr_text(snr: list | None, full_up_to: int = 8) -> str:
    """The SNR estimates: each of up to ``full_up_to`` devices, else min / median / max."""
    if not snr:
        return "-"
    if len(snr) <= full_up_to:
        return ",".join("-" if s is None else f"{s:.1f}" for s in snr)
    known = sorted(s for s in snr if s is not None)
    if not known:
        return "-"
    return f"{known[0]:.1f}..{known[-1]:.1f} (median {known[len(known) // 2]:.1f}, {len(known)}/{len(snr)})"


def _line(snap: dict, K: int, elapsed: float) -> str:
    acc = "-" if snap["accuracy"] is None else f"{snap['accuracy']:.1%}"
    lat = "-" if snap["latency_p50"] is None else f"{snap['latency_p50']:.0f}/{snap['latency_p99']:.0f} ms"
    a = snap["adapter"]
    snr = _snr_text(snap["snr"])
    return (f"[{elapsed:5.0f} s] frames {snap['frames']} ({snap['fps']:.1f}/s) latency {lat} acc {acc} "
            f"v{snap['version']} devices {len(snap['devices_up'])}/{K} snr {snr} "
            f"adapter {a['state'] + ' ' + (a.get('detail') or '') if a else '-'}")


def run_up(o: UpOptions, say=print, listener=None, rejects=None) -> dict[str, Any]:
    """Run the system (module docstring). ``listener`` / ``rejects``: handed to the
    :class:`~.monitor.Monitor` (the live dashboard's state and its refusal counter)."""
    from ..checkpoint import read_config
    from ..config import ConfigError
    from .monitor import Monitor

    o = scenario_options(o)  # a scenario's file read and its [run] values set (unless resolved already)
    snrs = check_options(o)
    o = scenario_for_data(o)  # its domains for this data (the built-in data: its [builtin] table)
    scn = o.scenario
    out = Path(o.out)
    out.mkdir(parents=True, exist_ok=True)
    logs, stats_dir, state_dir = out / "logs", out / "stats", out / "adapter-state"
    party_dir = out / "party-state"  # the version each device / the server accepted (replays refused)
    for d in (logs, stats_dir, state_dir, party_dir):  # a new run starts fresh
        shutil.rmtree(d, ignore_errors=True)
        d.mkdir(parents=True)

    stop_sig: list[int] = []

    def on_signal(signum, frame):  # noqa: ARG001
        stop_sig.append(signum)
        raise Stopped()

    old_handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    children: list[Child] = []
    session = monitor = None
    t_start = time.time()
    try:
        if o.checkpoint:
            ckpt = Path(o.checkpoint)
            if int(read_config(ckpt)["system"]["num_devices"]) != o.devices:
                raise ConfigError(f"the checkpoint has {read_config(ckpt)['system']['num_devices']} devices, "
                                  f"--devices is {o.devices}")
        else:
            ckpt = _train_source(o, out / "source", say, snrs["snr_source"])
        meta = read_config(ckpt)
        mpc = o.max_per_class if o.max_per_class is not None else meta.get("max_per_class")
        K = o.devices
        link_snr = snrs["link_snr"] or list(meta["system"]["snr_db"])
        snr_target = snrs["snr_target"]
        port = o.port or free_port()
        ep = f"tcp/127.0.0.1:{port}"
        # a fresh signing key, in a 0600 file (never in the children's environment)
        key = os.urandom(32)
        env = child_env(key_file=write_key_file(out / "key", key))
        ks = KeySpace(o.system)
        common = ["--connect", ep, "--system", o.system] + (["-v"] if o.verbose else [])
        t0 = float(int(time.time()))
        data_args = ["--data", o.data] if o.data else []

        def spawn(name: str, args: list[str]) -> Child:
            c = Child(name, args, logs / f"{name}.log", env).start()
            children.append(c)
            return c

        dev_args: dict[str, list[str]] = {}

        router = spawn("router", ["router", "--listen", ep, "--system", o.system])
        if not wait_port("127.0.0.1", port, 30, router.alive):
            raise RuntimeError(f"the router did not come up on {ep}:\n{router.tail()}")
        session = open_session(ZenohConfig(connect=[ep]))
        monitor = Monitor(session, ks, K, o.window, listener=listener, rejects=rejects)
        spawn("server", ["server", "--checkpoint", str(ckpt), "--deadline-ms", str(o.deadline_ms),
                         "--stats", str(stats_dir / "server.json"), "--state-file", str(party_dir / "server.json"),
                         *common])
        ad_args = ["adapter", "--checkpoint", str(ckpt), "--state-dir", str(state_dir),
                   "--adapt-after", str(o.adapt_after), "--seed", str(o.seed), "--view-dropout", f"{o.view_dropout:g}",
                   "--teacher-ensemble", str(o.teacher_ensemble),
                   "--stats", str(stats_dir / "adapter.json"), *data_args, *common]
        for flag, v in (("--adapt-epochs", o.adapt_epochs), ("--finetune-epochs", o.finetune_epochs)):
            ad_args += [flag, str(v)] if v is not None else []
        if snr_target:
            ad_args += ["--snr-target", ",".join(f"{s:g}" for s in snr_target)]
        spawn("adapter", ad_args)
        if o.replay:
            say(f"replayed devices: the target stream's backbone features for {K} views ...")
            _replay_cache(ckpt, o, mpc)  # extracted once here, not by every replay process
        for ids in _device_groups(K, o):
            a, b = ids[0], ids[-1]
            who = ["--index", str(a)] if not o.replay else ["--replay", "--ids", _ids_text(ids)]
            name = "{k}" if o.replay else str(a)
            args = ["device", "--checkpoint", str(ckpt), *who, "--fps", str(o.fps), "--t0", str(t0),
                    "--link-snr", ",".join(f"{link_snr[k]:g}" for k in ids), "--offer-every", str(o.offer_every),
                    "--seed", str(o.seed), "--stats", str(stats_dir / f"device-{name}.json"),
                    "--state-file", str(party_dir / f"device-{name}.json"), *data_args, *common]
            if o.target:
                args += ["--domain", o.target]
            if scn is not None:  # every domain the scenario shows, and its link plan
                more = [d for d in scn.domains() if d != o.target]
                args += (["--domains", ",".join(more)] if more else []) + ["--link-plan"]
            if mpc:
                args += ["--max-per-class", str(mpc)]
            if o.data is None:
                args += ["--builtin-per-class", str(o.builtin_per_class)]
            dname = f"device-{a}" if a == b else f"device-{a}-{b}"
            dev_args[dname] = args + list(o.extra_device_args)
            spawn(dname, dev_args[dname])

        say(f"started router ({ep}), server, adapter and {K} devices; waiting for them to come up ...")
        t_wait = time.monotonic()
        while True:
            for c in children:
                if not c.alive():
                    raise RuntimeError(f"{c.name} exited with status {c.returncode()} during start-up:\n{c.tail()}")
            snap = monitor.snapshot()
            if len(snap["devices_up"]) == K and snap["server_up"] and monitor.alive.ids("adapter"):
                break
            if time.monotonic() - t_wait > o.startup_timeout:
                raise RuntimeError(f"processes not up after {o.startup_timeout:.0f} s "
                                   f"(devices up: {snap['devices_up']}, server: {snap['server_up']})")
            time.sleep(0.2)
        say(f"all {K + 3} processes up after {time.monotonic() - t_wait:.1f} s; streaming the target domain")

        live = o.live if o.live is not None else os.isatty(1)
        t_stream = time.time()
        run_scn = None
        if scn is not None:
            run_scn = ScenarioRun(scn, link_snr, session, ks, key, o.system, monitor, children, spawn, dev_args,
                                  stats_dir)
            run_scn.start(t_stream)
            say(f"scenario {scn.name}: {len(scn.events)} events over {o.duration:g} s; link plan published")
        redeployed_at = None
        crashed: dict[str, int] = {}
        last_line = 0.0
        live_ctx = None
        if live:
            from rich.live import Live

            live_ctx = Live(_live_table(monitor.snapshot(), K, 0, o, link_snr), refresh_per_second=2)
            live_ctx.__enter__()
        try:
            while True:
                elapsed = time.time() - t_stream
                snap = monitor.snapshot()
                if live_ctx is not None:
                    live_ctx.update(_live_table(snap, K, elapsed, o, link_snr))
                elif time.time() - last_line >= 5.0:
                    last_line = time.time()
                    say(_line(snap, K, elapsed))
                a = snap["adapter"]
                if redeployed_at is None and a and a["state"] == "committed":
                    redeployed_at = time.time()
                    if live_ctx is None:
                        say(f"redeployed: version {a['version']} live on every party")
                if run_scn is not None:
                    for f in run_scn.step():
                        say(f"[{f.t:5.0f} s] scenario: {f.text}" + (f" ({f.detail})" if f.detail else ""))
                for c in children:
                    if not c.alive() and c.name not in crashed and not (run_scn and run_scn.expected_down(c)):
                        crashed[c.name] = c.returncode()
                        say(f"warning: {c.name} exited with status {c.returncode()}:\n{c.tail(5)}")
                if elapsed >= o.duration:
                    break
                if o.after_redeploy is not None and redeployed_at is not None and \
                        time.time() - redeployed_at >= o.after_redeploy:
                    break
                time.sleep(0.25)
        finally:
            if live_ctx is not None:
                live_ctx.__exit__(None, None, None)
        t_stream_end = time.time()
        # orderly shutdown: devices first, then let the server finish every frame sent
        devs = [c for c in children if c.name.startswith("device-")]
        for c in devs:
            c.signal(signal.SIGTERM)
        for c in devs:
            c.stop(15)
        sent = _sent_union(stats_dir, K)
        deadline = time.monotonic() + o.deadline_ms / 1000.0 + 5.0
        while time.monotonic() < deadline:
            if not (set(_iter_frames(sent)) - monitor.predicted()):
                break
            time.sleep(0.1)
        for name in ("server", "adapter"):
            for c in children:
                if c.name == name:
                    c.stop(15)
        report = _report(o, ckpt, meta, monitor, stats_dir, K, link_snr, t_start, t_stream, t_stream_end, crashed)
        try:
            report["rounds"] = _rounds(report, _read(stats_dir / "adapter.json"), monitor, float(t0), o.fps, t_stream,
                                       t_stream_end)
        except Exception as exc:  # noqa: BLE001 - the rest of the report stands
            log.exception("rounds")
            report["rounds_error"] = f"{type(exc).__name__}: {exc}"
        if run_scn is not None:
            run_scn.close()
            try:  # the run's report is written whatever happens to its scenario section
                report["scenario"] = run_scn.report(report, _read(stats_dir / "adapter.json"), float(t0), o.fps,
                                                    t_stream_end)
            except Exception as exc:  # noqa: BLE001
                log.exception("scenario report")
                report["scenario_error"] = f"{type(exc).__name__}: {exc}"
        for c in children:
            if c.name == "router":
                c.stop(10)
    except Stopped:
        say(f"stopping (signal {stop_sig[-1] if stop_sig else '?'}) ...")
        report = None
    finally:
        for c in children:
            if c.alive():
                c.signal(signal.SIGTERM)
        for c in children:
            c.stop(10)
        if monitor is not None:
            monitor.close()
        if session is not None:
            try:
                session.close()
            except Exception:  # noqa: BLE001
                pass
        for s, h in old_handlers.items():
            signal.signal(s, h)
    if report is None:
        raise KeyboardInterrupt
    path = Path(o.report) if o.report else out / "report.json"
    if report.get("scenario") is not None:
        from .scenario_report import plot_timeline

        sc = report["scenario"]
        png = path.with_name(path.stem + "-timeline.png")
        try:
            sc["png"] = str(plot_timeline(png, sc["windows"], sc["samples"], sc["events"], sc["rounds"],
                                          title=f"scenario {sc['name']}: {report.get('source_domain')} source, "
                                                f"{report['devices']} devices", set_db=sc.get("snr_set_db")))
        except Exception as exc:  # noqa: BLE001 - the JSON report is written all the same
            log.exception("timeline plot")
            sc["png_error"] = f"{type(exc).__name__}: {exc}"
    write_json_atomic(path, report)
    report["report_path"] = str(path)
    return report


def _rounds(r: dict, adapter: dict, monitor, t0: float, fps: float, t_stream: float, t_end: float) -> list[dict]:
    """Every adaptation round (trigger, inputs, outcome, version, when it opened and went live, in
    seconds from the start of streaming) with the accuracy in the 30 s before and after it."""
    from . import scenario_report as sr

    t_of = sr.frame_time(t0, fps, t_stream)
    rollouts = {int(v): x for v, x in (adapter.get("rollouts") or {}).items()}
    rnds = sr.rounds(r.get("versions") or [], rollouts, t_of, adapter.get("rounds"), t_stream)
    sr.round_accuracy(rnds, monitor.records(), t_of, 30.0, t_end - t_stream)
    return rnds


def _iter_frames(r: FrameRanges):
    for a, b in r.ranges:
        yield from range(a, b + 1)


def _read(p: Path) -> dict:
    try:
        return json.loads(p.read_text())
    except Exception:  # noqa: BLE001
        return {}


def _device_stats(stats_dir: Path, k: int) -> list[dict]:
    """Device k's stats: its live incarnation's, then those a scenario restarted (``.inc<n>``)."""
    return [_read(stats_dir / f"device-{k}.json")] + [_read(p) for p in sorted(stats_dir.glob(f"device-{k}.inc*.json"))]


def _sent_union(stats_dir: Path, K: int) -> FrameRanges:
    u = FrameRanges()
    for k in range(K):
        for st in _device_stats(stats_dir, k):
            u = u.union(FrameRanges(st.get("sent_ranges", [])))
    return u


def _report(o: UpOptions, ckpt: Path, meta: dict, monitor, stats_dir: Path, K: int, link_snr, t_start: float,
            t_stream: float, t_stream_end: float, crashed: dict) -> dict[str, Any]:
    summ = monitor.summary()
    dev = {k: _read(stats_dir / f"device-{k}.json") for k in range(K)}
    server = _read(stats_dir / "server.json")
    adapter = _read(stats_dir / "adapter.json")
    sent = _sent_union(stats_dir, K)
    predicted = monitor.predicted()
    lost = [f for f in _iter_frames(sent) if f not in predicted]
    versions = summ["versions"]
    rollouts = {int(v): r for v, r in (adapter.get("rollouts") or {}).items()}
    for v in versions:
        r = rollouts.get(v["version"])
        if r:
            v.update({k: r.get(k) for k in ("switch_frame", "trained_at", "committed_at", "switched_at",
                                            "redeploy_seconds")})
            v["adaptation"] = r.get("history")
    final = versions[-1] if versions else None
    before = next((v for v in versions if v["version"] == 0), None)
    last_rollout = rollouts[max(rollouts)] if rollouts else None
    rejected = {"monitor": monitor.rejects.snapshot()}
    for name, st in [("server", server), ("adapter", adapter)] + [(f"device/{k}", dev[k]) for k in range(K)]:
        if st.get("rejected"):
            rejected[name] = st["rejected"]
    m_source = _read(Path(ckpt) / "metrics.json")
    server_mism = (server.get("counters") or {}).get("mismatched", 0)
    return {
        "devices": K,
        "replay": o.replay,
        "device_processes": len(_device_groups(K, o)),
        "frames_sent": {str(k): sum(st.get("frames_sent", 0) for st in _device_stats(stats_dir, k)) for k in range(K)},
        "frames_decoded": summ["frames_decoded"],
        "frames_incomplete": summ["frames_incomplete"],
        "frames_lost": len(lost),
        "mismatched_version_frames": max(summ["mismatched_version_frames"], server_mism),
        "versions": versions,
        "accuracy_before": before["accuracy"] if before else None,
        "accuracy_after": final["accuracy"] if final and final["version"] > 0 else None,
        "accuracy_before_complete_frames": before["accuracy_complete"] if before else None,
        "accuracy_after_complete_frames": final["accuracy_complete"] if final and final["version"] > 0 else None,
        "redeploy_seconds": last_rollout.get("redeploy_seconds") if last_rollout else None,
        # every rollout the adaptation service made, with what went wrong (a failed one committed nothing)
        "rollouts": [{"version": v, "failed": r.get("failed"), "unconfirmed": r.get("unconfirmed"),
                      "redeploy_seconds": r.get("redeploy_seconds")} for v, r in sorted(rollouts.items())],
        "latency_ms_p50": summ["latency_ms_p50"],
        "latency_ms_p99": summ["latency_ms_p99"],
        "transport_ms_p50": summ["transport_ms_p50"],
        "transport_ms_p99": summ["transport_ms_p99"],
        # where a frame's time goes: p50 the median over parties, p99 the worst party (emulator/stages.py)
        "stage_latency_ms": merge_stages([dev[k].get("stage_ms") for k in range(K)] + [server.get("stage_ms")]),
        "throughput_fps": summ["throughput_fps"],
        "rejected_messages": {"total": sum(sum(v.values()) for v in rejected.values()), "by_process": rejected},
        "frames_skipped": {str(k): dev[k].get("skipped", 0) for k in range(K)},
        "offers_collected": adapter.get("offers"), "target_samples": adapter.get("samples"),
        "adapt_after": o.adapt_after,
        "link_snr_db": link_snr,
        "snr_estimate_db": server.get("snr_db"),
        "source_snr_db": meta["system"]["snr_db"],
        # view dropout of the source model's training / of the adaptation rounds (models/view_dropout.py)
        "view_dropout": {"source": meta["system"].get("view_dropout", 0.0), "adaptation": o.view_dropout},
        "fps": o.fps,
        "stream_seconds": t_stream_end - t_stream,
        "wall_seconds": time.time() - t_start,
        "checkpoint": str(ckpt),
        "backbone": meta["system"]["backbone"],
        "backbone_weights": meta["system"].get("weights"),
        # the model version every party ended on (its last stats): the redeploy reached them all?
        "party_versions": {**{f"device/{k}": dev[k].get("version") for k in range(K)}, "server": server.get("version")},
        "source_domain": meta.get("source"),
        "target_domain": o.target or dev[0].get("domain"),  # a scenario's: the stream's domain at t = 0
        "source_model": {k: m_source.get(k) for k in ("source_accuracy", "target_accuracy", "train_seconds")} if m_source else None,
        "crashed": crashed,
        "duplicate_predictions": summ["duplicate_predictions"],
    }

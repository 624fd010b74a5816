"""`edge-emu router | device | server | adapter | up` and the emulator demo (`edge-emu demo`)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated, Optional

import typer

from ..config import SERVICE_BATCH_SIZE, TEACHER_ENSEMBLE
from ._app import app, console, err_console, friendly, print_table, setup_logging
from .dashboard import DEFAULT_DASHBOARD_PORT, DashboardHostOpt, DashboardPortOpt, up_dashboard
from .options import (DEFAULT_ADAPT_AFTER, DEFAULT_BACKBONE, DEFAULT_SNR_SOURCE, DEFAULT_SOURCE_EPOCHS,
                      DEFAULT_VIEW_DROPOUT, DEFAULT_WEIGHTS, ViewDropoutOpt, AdaptAfterOpt, AdaptEpochsOpt,
                      BackboneOpt, DataOpt, FinetuneEpochsOpt, KOpt, LinkSnrOpt, Peer, Process,
                      SnrSourceOpt, SnrTargetOpt, SourceEpochsOpt, StateFileOpt, SystemOpt, VerboseOpt, WeightsOpt,
                      takes)

DATA_HELP = "Dataset folder DIR/<domain>/<class>/<image>; default: the data the checkpoint was trained on"
CLOCK_FPS_HELP = "The devices' frame clock: frames per second (with --t0); default: the clock a majority of the devices announce"
CLOCK_T0_HELP = "The devices' frame clock: unix time of frame 0 (with --fps)"
FRAME_WINDOW_HELP = "Refuse frame ids more than this many seconds from the frame clock (implausible_frame)"


def _setup(role: str, pid: str, proc: Process, peer: Peer | None = None, endpoints: list[str] | None = None) -> None:
    """The start of every emulator process: its Zenoh settings, logging, and the exposure check."""
    import os

    from ..config import ConfigError
    from ..emulator.common import setup_process_logging

    if proc.zenoh_config is not None:
        if not Path(proc.zenoh_config).is_file():
            raise ConfigError(f"zenoh config not found: {proc.zenoh_config}")
        os.environ["EDGE_EMU_ZENOH_CONFIG"] = str(Path(proc.zenoh_config).resolve())
    setup_process_logging(role, pid, proc.verbose)
    check_exposure(role, endpoints if peer is None else list(peer.connect or []), insecure=proc.insecure,
                   insecure_dev_key=peer is not None and peer.insecure_dev_key)


def _clock(fps: Optional[float], t0: Optional[float]) -> None:
    from ..config import ConfigError

    if (fps is None) != (t0 is None):
        raise ConfigError("give both --fps and --t0 (the devices' frame clock), or neither")
    if fps is not None and not fps > 0:
        raise ConfigError(f"--fps must be > 0, got {fps}")


def _is_loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.split("%")[0]).is_loopback
    except ValueError:
        return False  # a host name: anywhere


def check_exposure(role: str, endpoints: list[str], *, insecure: bool, insecure_dev_key: bool = False) -> None:
    """Refuse (``ConfigError``, one line) what would expose the system off loopback without
    ``--insecure``: a plain (tcp/udp) endpoint, a router listening without mutual TLS and access
    control (in its ``--zenoh-config``), the public built-in dev key. Loopback-only runs (``up``,
    the tests) need nothing."""
    from ..emulator.common import zenoh_extra_json5
    from ..transport import parse_endpoint

    eps = [parse_endpoint(e) for e in (endpoints or ["tcp/127.0.0.1:7447"])]
    exposed = [e for e in eps if not _is_loopback(e.host)]
    if not exposed:
        return
    problems = []
    plain = [str(e) for e in exposed if e.proto not in ("tls", "quic")]
    if plain:
        problems.append(f"plain endpoint {plain[0]} (use tls/...)")
    if role == "router" and not plain:
        import json

        import zenoh

        extra = zenoh_extra_json5()
        conf = json.loads(str(zenoh.Config.from_json5(extra))) if extra else {}
        mtls = ((conf.get("transport") or {}).get("link") or {}).get("tls", {}).get("enable_mtls") is True
        acl = (conf.get("access_control") or {}).get("enabled") is True
        if not (mtls and acl):
            problems.append("a router without mutual TLS and access control (--zenoh-config deploy/zenoh/router.json5)")
    if insecure_dev_key:
        problems.append("--insecure-dev-key (anyone can sign rollouts with it)")
    if not problems:
        return
    where = ", ".join(str(e) for e in exposed)
    if not insecure:
        from ..config import ConfigError

        raise ConfigError(f"{role} on {where} (off loopback) with {'; '.join(problems)}: refused; pass --insecure "
                         "to allow it on an isolated network")
    logging.getLogger(__name__).warning("INSECURE (--insecure): %s on %s with %s", role, where, "; ".join(problems))


@app.command()
@friendly
@takes(proc=Process)
def router(
    proc: Process,
    listen: str = typer.Option("tcp/127.0.0.1:7447", "--listen", help="Endpoint to listen on"),
) -> None:
    """Run the Zenoh router of the emulator (a Python session in router mode)."""
    from ..emulator.common import ProcessRuntime, zenoh_extra_json5
    from ..transport import KeySpace, parse_endpoint, run_router

    parse_endpoint(listen)
    _setup("router", "0", proc, endpoints=[listen])
    ks = KeySpace(proc.system)
    rt = ProcessRuntime("router", "0", ks, parent_pid=proc.parent_pid)
    rt.install_signals()
    keep: list = []

    def ready(session) -> None:
        keep.append(session.liveliness().declare_token(ks.alive("router", "0")))
        console.print(f"router listening on {listen}", highlight=False)

    run_router(listen, rt.stop, on_ready=ready, extra_json5=zenoh_extra_json5())


@app.command()
@friendly
@takes(proc=Process, peer=Peer)
def device(
    proc: Process,
    peer: Peer,
    checkpoint: Path = typer.Option(..., "--checkpoint", help="Checkpoint directory (from `train`)"),
    index: Optional[int] = typer.Option(None, "--index", "-k", help="Device index k (its view of each scene)"),
    replay: bool = typer.Option(False, "--replay", help="Send the stream's cached backbone features (no backbone at run time): one process emulates many devices"),
    ids: Optional[str] = typer.Option(None, "--ids", help="With --replay: the device ids this process hosts, e.g. 0-63 or 0,2,5-7"),
    data: Optional[str] = typer.Option(None, "--data", help=DATA_HELP),
    domain: Optional[str] = typer.Option(None, "--domain", help="Target domain to replay (default: one that is not the source)"),
    domains: Optional[str] = typer.Option(None, "--domains", help="Also hold these domains' scenes, comma-separated (a scenario's link plan switches the stream between them)"),
    link_plan: bool = typer.Option(False, "--link-plan", help="Follow the signed link plan `up --scenario` publishes: each link's SNR and the stream's domain, per frame"),
    fps: float = typer.Option(4.0, "--fps", help="Frames per second"),
    t0: float = typer.Option(0.0, "--t0", help="Unix time of frame 0 (all devices must agree)"),
    link_snr: LinkSnrOpt = None,
    offer_every: int = typer.Option(1, "--offer-every", help="Offer the backbone features of every N-th frame (0: never)"),
    max_per_class: Optional[int] = typer.Option(None, "--max-per-class", help="Replay only the first N images of each class"),
    builtin_per_class: int = typer.Option(60, "--builtin-per-class", hidden=True),
    seed: int = typer.Option(0, "--seed", help="Stream order and channel-noise seed"),
    wait_peers: float = typer.Option(60.0, "--wait-peers", help="Seconds to wait for all devices and the server before streaming"),
    duration: Optional[float] = typer.Option(None, "--duration", help="Stop after this many seconds of streaming"),
    state_file: StateFileOpt = None,
) -> None:
    """Run device k (or, with --replay --ids, many): replay the target stream, encode each view, send it over its link."""
    from ..device.main import DeviceOptions, parse_ids, run_device

    _clock(fps, t0)
    hosted = parse_ids(ids, index, replay)
    _setup("device", str(hosted[0]) if len(hosted) == 1 else f"{hosted[0]}-{hosted[-1]}", proc, peer)
    run_device(DeviceOptions(checkpoint=checkpoint, index=hosted[0], ids=hosted, replay=replay,
                             connect=list(peer.connect or []), system=proc.system,
                             key=peer.key, key_file=peer.key_file, data=data, domain=domain,
                             max_per_class=max_per_class, builtin_per_class=builtin_per_class, fps=fps, t0=t0,
                             snr=link_snr, offer_every=offer_every, seed=seed, parent_pid=proc.parent_pid,
                             stats=peer.stats, wait_peers=wait_peers, duration=duration,
                             insecure_dev_key=peer.insecure_dev_key, state_file=state_file,
                             domains=[d.strip() for d in domains.split(",") if d.strip()] if domains else None,
                             link_plan=link_plan))


@app.command()
@friendly
@takes(proc=Process, peer=Peer)
def server(
    proc: Process,
    peer: Peer,
    checkpoint: Path = typer.Option(..., "--checkpoint", help="Checkpoint directory (from `train`)"),
    deadline_ms: float = typer.Option(500.0, "--deadline-ms", help="Wait this long for a frame's missing views"),
    fps: Optional[float] = typer.Option(None, "--fps", help=CLOCK_FPS_HELP),
    t0: Optional[float] = typer.Option(None, "--t0", help=CLOCK_T0_HELP),
    frame_window: float = typer.Option(30.0, "--frame-window", help=FRAME_WINDOW_HELP),
    state_file: StateFileOpt = None,
    snr_window: int = typer.Option(16, "--snr-window", help="Views per link in the SNR estimate's sliding window"),
    health_window: int = typer.Option(64, "--health-window", help="Complete frames in the health window and in each version's reference (label-free drift signals)"),
) -> None:
    """Run the edge server: align the K views of each frame, decode, publish predictions, SNR estimates and health."""
    from ..config import ConfigError
    from ..server.main import ServerOptions, run_server

    _clock(fps, t0)
    if deadline_ms <= 0:
        raise ConfigError(f"--deadline-ms must be > 0, got {deadline_ms}")
    if snr_window < 4 or health_window < 8:
        raise ConfigError(f"--snr-window must be >= 4 and --health-window >= 8, got {snr_window}, {health_window}")
    _setup("server", "0", proc, peer)
    run_server(ServerOptions(checkpoint=checkpoint, connect=list(peer.connect or []), system=proc.system,
                             key=peer.key, key_file=peer.key_file, deadline_ms=deadline_ms,
                             parent_pid=proc.parent_pid, stats=peer.stats, insecure_dev_key=peer.insecure_dev_key,
                             fps=fps, t0=t0, frame_window_s=frame_window, state_file=state_file,
                             snr_window=snr_window, health_window=health_window))


@app.command()
@friendly
@takes(proc=Process, peer=Peer)
def adapter(
    proc: Process,
    peer: Peer,
    checkpoint: Path = typer.Option(..., "--checkpoint", help="Checkpoint directory (from `train`)"),
    state_dir: Path = typer.Option(Path("runs/adapter-state"), "--state-dir", help="Where collected samples and rollouts are kept (survives restarts)"),
    data: Optional[str] = typer.Option(None, "--data", help="Dataset of the labeled source domain (default: the checkpoint's)"),
    adapt_after: AdaptAfterOpt = DEFAULT_ADAPT_AFTER,
    snr_target: SnrTargetOpt = None,
    adapt_epochs: AdaptEpochsOpt = None,
    finetune_epochs: FinetuneEpochsOpt = None,
    batch_size: int = typer.Option(SERVICE_BATCH_SIZE, "--batch-size", help="n_b of the service's DASEIN (the paper's 16, not the dsan preset's 32: it adapts on tens of samples)"),
    seed: int = typer.Option(0, "--seed"),
    teacher_ensemble: int = typer.Option(TEACHER_ENSEMBLE, "--teacher-ensemble", help="Step-1 seeds whose DASEIN models all teach step 2 as one ensemble (1: the selected model alone; docs/adapter.md)"),
    view_dropout: ViewDropoutOpt = DEFAULT_VIEW_DROPOUT,
    margin: Optional[float] = typer.Option(None, "--margin", help="Commit the switch this many seconds ahead of the devices (plus their measured clock lead); default: 4 x the transport p90 the server measures, at least 0.1 s, 0.5 s until measured"),
    ack_timeout: float = typer.Option(60.0, "--ack-timeout", help="Fail a rollout that a party does not acknowledge within this many seconds"),
    fps: Optional[float] = typer.Option(None, "--fps", help=CLOCK_FPS_HELP),
    t0: Optional[float] = typer.Option(None, "--t0", help=CLOCK_T0_HELP),
    frame_window: float = typer.Option(30.0, "--frame-window", help=FRAME_WINDOW_HELP),
    no_fsync: bool = typer.Option(False, "--no-fsync", hidden=True),
    drift: bool = typer.Option(True, "--drift/--no-drift", help="Adapt again by itself on a channel or domain drift (docs/adapter.md)"),
    drift_snr_db: float = typer.Option(3.0, "--drift-snr-db", help="A link drifts when its SNR estimate moves more than this (dB; or z x its spread in the reference)"),
    drift_hold: float = typer.Option(8.0, "--drift-hold", help="... for longer than this many seconds (and has settled)"),
    drift_domain_hold: float = typer.Option(10.0, "--drift-domain-hold", help="Seconds the health signals must stay beyond their thresholds"),
    drift_z: float = typer.Option(4.0, "--drift-z", help="Thresholds at z standard errors of the reference's signals"),
    drift_alpha: float = typer.Option(0.01, "--drift-alpha", help="Level of the domain's feature test (the cameras' features against the live version's training samples)"),
    keep_samples: int = typer.Option(1024, "--keep-samples", help="With --drift, the collection never stops: the newest this many samples are kept, and every round trains on them"),
    refresh_growth: float = typer.Option(4.0, "--refresh-growth", help="With --drift, run DASEIN again once the store holds this many times the samples the live version learned from (0: never)"),
    cr_policy: bool = typer.Option(True, "--cr-policy/--no-cr-policy", help="A round at a very low SNR rolls out a larger CR (the paper, Sec. IV-C)"),
    cr_boost: float = typer.Option(0.25, "--cr-boost", help="The larger CR"),
    cr_boost_below: float = typer.Option(-16.0, "--cr-boost-below", help="... when a target SNR is below this (dB)"),
    cr_restore_above: float = typer.Option(-10.0, "--cr-restore-above", help="Back to the checkpoint's CR when every target SNR is above this (dB)"),
) -> None:
    """Run the adaptation service: collect unlabeled target features, run DASEIN (the dsan preset; default
    --snr-target: the server's estimate), roll the new weights out; then adapt again on drift."""
    from ..adapt.config import DEFAULT_PRESET, AdaptConfig
    from ..adapter.main import AdapterOptions, run_adapter
    from ..checkpoint import read_config
    from ..config import ConfigError, parse_snr
    from ..models.view_dropout import check_rate

    _clock(fps, t0)
    if adapt_after < 1:
        raise ConfigError(f"--adapt-after must be >= 1, got {adapt_after}")
    if not ack_timeout > 0:
        raise ConfigError(f"--ack-timeout must be > 0, got {ack_timeout}")
    if not 1 <= teacher_ensemble <= 8:
        raise ConfigError(f"--teacher-ensemble must be within 1..8, got {teacher_ensemble}")
    AdaptConfig.from_preset(DEFAULT_PRESET, epochs=adapt_epochs, finetune_epochs=finetune_epochs,
                            batch_size=batch_size).validate()
    if margin is not None and not 0 < margin <= 10:
        raise ConfigError(f"--margin must be within (0, 10] s, got {margin}")
    from ..adapter.drift import DriftConfig
    from ..adapter.rounds import CrPolicy

    drift_cfg = DriftConfig(enabled=drift, snr_threshold_db=drift_snr_db, snr_hold_s=drift_hold,
                            domain_hold_s=drift_domain_hold, z=drift_z, feature_alpha=drift_alpha,
                            keep_samples=keep_samples, refresh_growth=refresh_growth)
    policy = CrPolicy(enabled=cr_policy, boost_cr=cr_boost, boost_below_db=cr_boost_below,
                      restore_above_db=cr_restore_above)
    drift_cfg.validate()
    policy.validate()
    check_rate(view_dropout)
    _setup("adapter", "0", proc, peer)  # the network exposure is refused before the checkpoint is read
    k = int(read_config(checkpoint)["system"]["num_devices"])
    snr_t = parse_snr(snr_target, k) if snr_target else None
    run_adapter(AdapterOptions(checkpoint=checkpoint, connect=list(peer.connect or []), state_dir=state_dir,
                               system=proc.system, key=peer.key, key_file=peer.key_file, adapt_after=adapt_after,
                               snr_target=snr_t, epochs=adapt_epochs, finetune_epochs=finetune_epochs,
                               batch_size=batch_size, seed=seed, teacher_ensemble=teacher_ensemble, view_dropout=view_dropout,
                               margin_s=margin, parent_pid=proc.parent_pid,
                               stats=peer.stats, insecure_dev_key=peer.insecure_dev_key, data=data,
                               fsync=not no_fsync, fps=fps, t0=t0, frame_window_s=frame_window,
                               ack_timeout_s=ack_timeout, drift=drift_cfg, cr_policy=policy))


REPORT_ROWS = ("devices", "frames_decoded", "frames_incomplete", "frames_lost", "mismatched_version_frames",
               "accuracy_before", "accuracy_after", "redeploy_seconds", "latency_ms_p50", "latency_ms_p99",
               "throughput_fps")


def print_report(r: dict) -> None:
    rows = [{"metric": k, "value": r.get(k)} for k in REPORT_ROWS]
    rows.insert(1, {"metric": "frames_sent", "value": ", ".join(f"{k}:{v}" for k, v in r["frames_sent"].items())})
    rows.append({"metric": "versions", "value": ", ".join(
        f"v{v['version']} ({v['frames']} frames" + (f", from frame {v['switch_frame']}" if v.get("switch_frame") is not None else "") + ")"
        for v in r["versions"])})
    rows.append({"metric": "rejected_messages", "value": r["rejected_messages"]["total"]})
    if r.get("stage_latency_ms"):
        rows.append({"metric": "stage latency p50/p99 (ms)", "value": ", ".join(
            f"{st} {v['p50']:.2f}/{v['p99']:.2f}" for st, v in r["stage_latency_ms"].items())})
    rows.append({"metric": "link SNR set / estimated (dB)", "value": " ".join(f"{s:g}" for s in r["link_snr_db"]) + " / " + (
        " ".join("-" if s is None else f"{s:.2f}" for s in r["snr_estimate_db"]) if r.get("snr_estimate_db") else "-")})
    print_table(f"edge-emu up: {r['backbone']}, {r['source_domain']} -> {r['target_domain']}", rows)
    from ..emulator.summary import summary_lines

    console.print("\n[bold]What happened[/bold]")
    for line in summary_lines(r):
        console.print(line, highlight=False)


SCENARIO_HELP = ("Run a timeline: a scenario file (TOML) or a shipped name (drift, fade, outage); its [run] table "
                 "sets the options not given here (docs/usage.md#scenarios)")


def _explicit(ctx: typer.Context, names) -> set[str]:
    """The options of ``names`` given on the command line (not left at their defaults)."""
    # by name: typer may carry its own click, whose ParameterSource is another class
    return {n for n in names if getattr(ctx.get_parameter_source(n), "name", "DEFAULT") not in ("DEFAULT", "DEFAULT_MAP")}


@app.command()
@friendly
def up(
    ctx: typer.Context,
    devices: KOpt = 4,
    data: DataOpt = None,
    source: Optional[str] = typer.Option(None, "--source", help="Labeled source domain (when training a model first)"),
    target: Optional[str] = typer.Option(None, "--target", help="Target domain the devices replay (default: one that is not the source)"),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Source model; default: train one first"),
    fps: float = typer.Option(4.0, "--fps", help="Frames per second of the stream"),
    duration: float = typer.Option(120.0, "--duration", help="Seconds of streaming"),
    adapt_after: AdaptAfterOpt = DEFAULT_ADAPT_AFTER,
    report: Optional[Path] = typer.Option(None, "--report", help="Write the report JSON here (default OUT/report.json)"),
    out: Path = typer.Option(Path("runs/up"), "--out", help="Run directory (logs, stats, adapter state, source model)"),
    link_snr: LinkSnrOpt = None,
    snr_target: Annotated[Optional[str], typer.Option("--snr-target", help="Target SNR (dB) adaptation trains for, one or per device; default: the server's estimate")] = None,
    after_redeploy: Optional[float] = typer.Option(None, "--after-redeploy", help="Stop this many seconds after the redeploy"),
    backbone: BackboneOpt = DEFAULT_BACKBONE,
    weights: WeightsOpt = DEFAULT_WEIGHTS,
    source_epochs: SourceEpochsOpt = DEFAULT_SOURCE_EPOCHS,
    snr_source: SnrSourceOpt = DEFAULT_SNR_SOURCE,
    max_per_class: Optional[int] = typer.Option(None, "--max-per-class", help="Use only the first N images of each class (default: the checkpoint's; 20 when training on the built-in data)"),
    builtin_per_class: int = typer.Option(40, "--builtin-per-class", help="Size of the generated built-in data"),
    adapt_epochs: AdaptEpochsOpt = None,
    finetune_epochs: FinetuneEpochsOpt = None,
    deadline_ms: float = typer.Option(500.0, "--deadline-ms", help="Server deadline for a frame's missing views"),
    port: Optional[int] = typer.Option(None, "--port", help="Router port on 127.0.0.1 (default: a free one)"),
    system: SystemOpt = "default",
    live: Optional[bool] = typer.Option(None, "--live/--no-live", help="Live table (default: when stdout is a terminal)"),
    dashboard: bool = typer.Option(False, "--dashboard", help="Serve a live web page of the run (on 127.0.0.1 unless --dashboard-host)"),
    dashboard_host: DashboardHostOpt = "127.0.0.1",
    dashboard_port: DashboardPortOpt = DEFAULT_DASHBOARD_PORT,
    replay: bool = typer.Option(False, "--replay", help="Replayed devices: cached backbone features, many device ids per process (for large K)"),
    replay_procs: Optional[int] = typer.Option(None, "--replay-procs", help="With --replay: processes hosting the K devices (default: one per 32)"),
    scenario: Optional[str] = typer.Option(None, "--scenario", help=SCENARIO_HELP),
    seed: int = typer.Option(0, "--seed"),
    teacher_ensemble: int = typer.Option(TEACHER_ENSEMBLE, "--teacher-ensemble", help="The adapter's --teacher-ensemble"),
    view_dropout: ViewDropoutOpt = DEFAULT_VIEW_DROPOUT,
    verbose: VerboseOpt = False,
) -> None:
    """Start router, server, adaptation service and K devices; stream, adapt, redeploy live; report.
    Without --checkpoint it first trains a source model as `edge-emu train` would."""
    from ..emulator.up import SCENARIO_FIELDS, UpOptions, check_options, run_up, scenario_options

    setup_logging(verbose)
    opts = UpOptions(devices=devices, data=data, source=source, target=target, checkpoint=checkpoint, fps=fps,
                     duration=duration, adapt_after=adapt_after, report=report, out=out, link_snr=link_snr,
                     snr_target=snr_target, after_redeploy=after_redeploy, backbone=backbone, weights=weights,
                     source_epochs=source_epochs, snr_source=snr_source, max_per_class=max_per_class,
                     builtin_per_class=builtin_per_class, adapt_epochs=adapt_epochs, finetune_epochs=finetune_epochs,
                     deadline_ms=deadline_ms, port=port, system=system, live=live, seed=seed, verbose=verbose,
                     replay=replay, replay_procs=replay_procs, view_dropout=view_dropout, scenario=scenario,
                     teacher_ensemble=teacher_ensemble)
    opts = scenario_options(opts, _explicit(ctx, SCENARIO_FIELDS))
    check_options(opts)  # before the dashboard and any training
    say = lambda s: console.print(s, highlight=False)  # noqa: E731
    try:
        with up_dashboard(dashboard, dashboard_host, dashboard_port, system, opts.window, say) as watch:
            r = run_up(opts, say=say, **watch)
    except RuntimeError as exc:
        err_console.print(f"[red]error:[/red] {exc}", highlight=False)
        raise typer.Exit(1)
    print_report(r)


def run_demo(out: Path, duration: float = 150.0) -> dict:
    """`make demo`: `up --devices 4` on the built-in data, bounded in time; prints the summary."""
    from ..emulator.up import demo_options, run_up

    r = run_up(demo_options(out, duration), say=lambda s: console.print(s, highlight=False))
    print_report(r)
    return r

"""`edge-emu train`, `edge-emu eval`, `edge-emu demo`."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Optional

import typer

from ._app import app, console, friendly, note, print_table, setup_logging
from .options import Link, value
from .options import (DEFAULT_SNR_SOURCE, DEFAULT_SOURCE_EPOCHS, BitsOpt, CacheDirOpt, Channel, ChannelOpt, CrOpt, DataOpt,
                      Features, Interp, KOpt, LinkSnrOpt, MaxPerClassOpt, Modulation, SeedOpt, SnrSourceOpt,
                      SourceEpochsOpt, VerboseOpt, ViewDropoutOpt, takes)


@app.command()
@friendly
@takes(feat=Features, link=Link)
def train(
    feat: Features,
    link: Link,
    source: Optional[str] = typer.Option(None, "--source", help="Labeled source domain (default: render / photo / the first)"),
    out: Path = typer.Option(Path("runs/source"), "--out", help="Checkpoint directory"),
    cr: CrOpt = 0.1,
    snr_source: SnrSourceOpt = DEFAULT_SNR_SOURCE,
    channel: ChannelOpt = Channel.analog,
    bits: BitsOpt = 2,
    modulation: Modulation = typer.Option(Modulation.qpsk, "--modulation", help="Modulation of the digital link"),
    devices: KOpt = 4,
    source_epochs: SourceEpochsOpt = DEFAULT_SOURCE_EPOCHS,
    batch_size: int = typer.Option(16, "--batch-size", help="Samples per step of source training"),
    seed: SeedOpt = 0,
    finetune_backbone: bool = typer.Option(False, "--finetune-backbone", help="Train E_SRE end to end (GPU job)"),
    view_dropout: ViewDropoutOpt = 0.0,
    verbose: VerboseOpt = False,
) -> None:
    """Train the system on a labeled source domain; report accuracy on every other domain."""
    from ..config import TrainConfig, parse_snr
    from ..training.run import run_train

    setup_logging(verbose)
    snr_db = parse_snr(snr_source, devices)
    link_kw = link.overrides(channel)  # the link model trained over (checked before any work)
    feat.check()
    m = run_train(data=feat.data, source=source, out=out, backbone=feat.backbone, weights=feat.weights, cr=cr,
                  snr_db=snr_db, channel=channel, bits=bits, num_devices=devices,
                  train_cfg=TrainConfig(epochs=source_epochs, batch_size=batch_size, seed=seed, device=feat.compute,
                                        finetune_backbone=finetune_backbone),
                  max_per_class=feat.max_per_class, cache_dir=feat.cache_dir, modulation=modulation, link=link_kw,
                  view_dropout=view_dropout, say=note)
    rows = [{"domain": m["source"] + " (source, held out)", "accuracy": m["source_accuracy"]}]
    rows += [{"domain": d, "accuracy": a} for d, a in m["target_accuracy"].items()]
    fading = "" if m["link"]["kind"] == "none" else f", {m['link']['kind']} fading"
    print_table(f"{feat.backbone} CR {cr} {channel}{fading} SNR {snr_source} dB", rows)
    console.print(f"features {m['feature_seconds']:.1f} s (extraction {m['extract_seconds']:.1f} s), "
                  f"training {m['train_seconds']:.1f} s; checkpoint and metrics.json in {out}")


@app.command("eval")
@friendly
@takes(link=Link)
def eval_cmd(
    link: Link,
    checkpoint: Path = typer.Option(..., "--checkpoint", help="Checkpoint directory from `train` or `adapt`"),
    data: DataOpt = None,
    domain: str = typer.Option(..., "--domain", help="Domain to evaluate on"),
    link_snr: LinkSnrOpt = None,
    channel: Optional[Channel] = typer.Option(None, "--channel", help="Override the link: analog or digital"),
    bits: Optional[int] = typer.Option(None, "--bits", "--qb", help="Override q_b"),
    out: Optional[Path] = typer.Option(None, "--out", help="Where to write eval.json and the confusion matrix PNG (default: the checkpoint)"),
    max_per_class: MaxPerClassOpt = None,
    cache_dir: CacheDirOpt = None,
    seed: int = typer.Option(0, "--seed", help="Seed of the channel noise (and fading gains)"),
    snr_schedule: Optional[str] = typer.Option(None, "--snr-schedule", help="Per-link SNR over time, e.g. 1:0s=5,60s=-15 (links 1..K, ';' between links); frame i is at t = i/--fps"),
    interp: Interp = typer.Option(Interp.step, "--snr-interp", help="--snr-schedule between points: step or linear (in dB)"),
    fps: float = typer.Option(4.0, "--fps", help="Frames per second of the evaluated stream (for --snr-schedule)"),
    verbose: VerboseOpt = False,
) -> None:
    """Accuracy of a checkpoint on one domain, and its confusion matrix."""
    from ..evaluate import run_eval

    setup_logging(verbose)
    r = run_eval(checkpoint=checkpoint, data=data, domain=domain, snr=link_snr, channel=channel, bits=bits, out=out,
                 max_per_class=max_per_class, cache_dir=cache_dir, seed=seed,
                 **{k: value(v) for k, v in dataclasses.asdict(link).items()},  # None: the checkpoint's link
                 snr_schedule=snr_schedule, interp=interp, fps=fps)
    fd = r.get("fading")
    link = "awgn" if fd is None else fd["kind"] + (f" K={fd['k_factor']:g}" if fd["kind"] == "rician" else "") + f", {fd['csi']} CSI"
    print_table(f"eval {domain}", [{"domain": domain, "snr_db": ",".join(f"{s:g}" for s in r["snr_db"]),
                                    "channel": r["channel"], "link": link, "accuracy": r["accuracy"], "n": r["n"]}])
    if r.get("snr_schedule"):
        print_table(f"eval {domain}: SNR schedule {r['snr_schedule']['schedule']} ({r['snr_schedule']['interp']})",
                    [{"t_s": f"{g['t_start_s']:g}-{g['t_end_s']:g}", "frames": g["frames"],
                      "snr_db": ",".join(f"{v:.3g}" for v in g["snr_db"]), "accuracy": g["accuracy"]}
                     for g in r["snr_schedule"]["segments"]])
    console.print(f"confusion matrix: {r['confusion_png']}")


@app.command()
@friendly
def demo(
    out: Path = typer.Option(Path("runs/demo"), "--out", help="Where the demo writes its results"),
    duration: float = typer.Option(150.0, help="Seconds of live streaming (emulator demo)"),
) -> None:
    """The main job on the built-in data (what `make demo` runs): the live emulator, adaptation included."""
    from .emulator import run_demo

    run_demo(out=out, duration=duration)

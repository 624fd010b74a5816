"""`edge-emu experiment table | snr-sweep | cr-sweep | bits-sweep | view-dropout`: the paper's experiments, and
view dropout's (issue 11) (resumable)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from ._app import app, console, friendly, note, setup_logging
from .options import Link
from .options import (Adaptation, Channel, ChannelOpt, EpsilonOpt, EvalDrawsOpt, Features, FinetuneEpochsOpt, KDOpt,
                      AdaptEpochsOpt, Lambda1Opt, Lambda2Opt, Validator, VerboseOpt, takes)

experiment_app = typer.Typer(no_args_is_help=True, help="The paper's table and sweeps on a multi-domain dataset "
                                                         "(resumable: finished units are skipped when re-run).")
app.add_typer(experiment_app, name="experiment")

#: the sweeps reproduce the paper's figures: their preset is the paper's unless --preset says otherwise
SWEEP_PRESET = "paper"
SeedsOpt = typer.Option(1, "--seeds", help="Number of seeds (mean and std reported)")
TaskOpt = typer.Option("photo->art_painting", "--tasks", "--task", help="One SOURCE->TARGET task")
SnrSourceOpt = typer.Option(5.0, "--snr-source", help="SNR (dB) the source model is trained at (every link)")


def _floats(text: Optional[str], name: str) -> Optional[list[float]]:
    from ..config import ConfigError

    if text is None:
        return None
    try:
        vals = [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise ConfigError(f"{name} must be comma-separated numbers, got {text!r}") from None
    if not vals:
        raise ConfigError(f"{name} is empty")
    return vals


def _start(verbose: bool, seeds: int, feat: Features) -> str:
    """Logging, the checks every experiment makes before any work; returns the resolved weights."""
    from ..config import ConfigError

    setup_logging(verbose)
    if seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {seeds}")
    return feat.resolve(say=note)


def _sweep_args(verbose: bool, seeds: int, feat: Features, ad: Adaptation) -> dict:
    """What every sweep takes from the feature and adaptation blocks (checked before any work)."""
    ov = ad.overrides()
    weights = _start(verbose, seeds, feat)
    return dict(epochs=ov.pop("epochs", None), finetune_epochs=ov.pop("finetune_epochs", None), overrides=ov,
                preset=ad.preset or SWEEP_PRESET, data=feat.data, backbone=feat.backbone, weights=weights,
                cache_dir=feat.cache_dir, max_per_class=feat.max_per_class, device=feat.compute)


@experiment_app.command("table")
@friendly
@takes(feat=Features)
def table(
    feat: Features,
    out: Path = typer.Option(Path("runs/table"), "--out"),
    seeds: int = typer.Option(3, "--seeds", help="Number of seeds (mean and std reported)"),
    tasks: Optional[List[str]] = typer.Option(None, "--tasks", help="SOURCE->TARGET, repeatable or comma-separated (default: all ordered pairs)"),
    channels: str = typer.Option("analog,digital", "--channels", help="analog, digital or both (comma-separated)"),
    columns: Optional[str] = typer.Option(None, "--columns", "--methods", help="Subset of test-d,dann,dasein-s1-paper,dasein-s1-dsan,dasein-s1-auto,dasein,sc-da"),
    grid: str = typer.Option("lambda_uda=0,0.1,0.5,1", "--grid", help="Candidates of the auto column (over the dsan preset)"),
    validator: Validator = typer.Option(Validator.im, "--validator", help="Validator of the auto column"),
    scda_tasks: Optional[str] = typer.Option(None, "--scda-tasks", help="Tasks that also run SC-DA (slow), e.g. photo->art_painting"),
    cr: float = typer.Option(0.1, "--cr", help="Compression rate a_out / a_in, in (0, 1]"),
    snr_source: float = typer.Option(5.0, "--snr-source", help="SNR (dB) of every link, source and target alike (the table adapts the domain)"),
    bits: int = typer.Option(2, "--bits", "--qb", help="q_b of the digital link"),
    adapt_epochs: AdaptEpochsOpt = None,
    finetune_epochs: FinetuneEpochsOpt = None,
    lambda1: Lambda1Opt = None,
    lambda2: Lambda2Opt = None,
    epsilon: EpsilonOpt = None,
    eval_draws: EvalDrawsOpt = None,
    report_only: bool = typer.Option(False, "--report-only", help="Train nothing: summarise the stored results"),
    jobs: int = typer.Option(1, "--jobs", "-j", min=1, help="Units trained side by side in worker processes (one torch thread each; on a CPU, one per core)"),
    verbose: VerboseOpt = False,
) -> None:
    """All transfer tasks at CR 0.1, 5 dB: Test-d, DANN, DASEIN-S1 (paper, dsan, auto), DASEIN [, SC-DA]; mean ± std."""
    from ..config import ConfigError
    from ..experiments import run_table

    chans = [c.strip() for c in channels.split(",") if c.strip()]
    bad = [c for c in chans if c not in Channel.__members__]
    if bad or not chans:
        raise ConfigError(f"--channels takes analog, digital or both, got {channels!r}")
    ov = Adaptation(adapt_epochs=adapt_epochs, finetune_epochs=finetune_epochs, lambda1=lambda1, lambda2=lambda2,
                    epsilon=epsilon, eval_draws=eval_draws).overrides()
    weights = _start(verbose, seeds, feat)
    run_table(data=feat.data, out=out, seeds=seeds, tasks=tasks, channels=chans,
              columns=[m.strip() for m in columns.split(",")] if columns else None, grid=grid, validator=validator,
              scda_tasks=[scda_tasks] if scda_tasks else None, cr=cr, snr=snr_source, bits=bits,
              backbone=feat.backbone, weights=weights, cache_dir=feat.cache_dir, max_per_class=feat.max_per_class,
              device=feat.compute, report_only=report_only, overrides=ov, jobs=jobs)
    console.print((out / "table.md").read_text())


@experiment_app.command("snr-sweep")
@friendly
@takes(feat=Features, ad=Adaptation, link=Link)
def snr_sweep(
    feat: Features,
    ad: Adaptation,
    link: Link,
    out: Path = typer.Option(Path("runs/snr-sweep"), "--out"),
    seeds: int = SeedsOpt,
    tasks: str = TaskOpt,
    crs: str = typer.Option("0.1,0.25", "--crs", help="Compression rates"),
    snrs: str = typer.Option("-20,-15,-10,-5,0,5", "--snrs", help="Target SNRs (dB)"),
    ideal_snrs: Optional[str] = typer.Option(None, "--ideal-snrs", help="SNRs of the ideal reference (default: all; 'none' skips it)"),
    snr_source: float = SnrSourceOpt,
    channel: ChannelOpt = Channel.analog,
    bits: int = typer.Option(2, "--bits", "--qb", help="q_b of the digital link"),
    kd_directions: str = typer.Option("hinton,paper", "--kd-directions", help="KD terms to compare: hinton, paper or both"),
    verbose: VerboseOpt = False,
) -> None:
    """Accuracy vs target SNR: Test-d, DANN, DASEIN-S1, DASEIN (both KD directions) and the ideal reference."""
    from ..experiments import run_snr_sweep

    crs_v, snrs_v = _floats(crs, "--crs"), _floats(snrs, "--snrs")
    ideal = None if ideal_snrs in (None, "none") else _floats(ideal_snrs, "--ideal-snrs")
    methods = ("test-d", "dann", "dasein-s1", "dasein") + (() if ideal_snrs == "none" else ("ideal",))
    link_kw = link.overrides(channel)  # every model trained and evaluated over this link model
    kw = _sweep_args(verbose, seeds, feat, ad)
    run_snr_sweep(out=out, seeds=seeds, task=tasks, crs=crs_v, snrs=snrs_v, snr_source=snr_source, channel=channel,
                  link=link_kw,
                  bits=bits, kd_directions=[d.strip() for d in kd_directions.split(",") if d.strip()], methods=methods,
                  ideal_snrs=ideal, **kw)
    console.print((out / "snr-sweep.md").read_text())


@experiment_app.command("cr-sweep")
@friendly
@takes(feat=Features, ad=Adaptation)
def cr_sweep(
    feat: Features,
    ad: Adaptation,
    out: Path = typer.Option(Path("runs/cr-sweep"), "--out"),
    seeds: int = SeedsOpt,
    tasks: str = TaskOpt,
    crs: str = typer.Option("0.05,0.1,0.25,0.55,1", "--crs", help="Compression rates"),
    snrs: str = typer.Option("-20,-10,5", "--snrs", help="Target SNRs (dB)"),
    snr_source: float = SnrSourceOpt,
    channel: ChannelOpt = Channel.analog,
    kd_direction: KDOpt = None,
    verbose: VerboseOpt = False,
) -> None:
    """Bandwidth-accuracy trade-off: DASEIN accuracy vs CR at several target SNRs."""
    from ..experiments import run_cr_sweep

    crs_v, snrs_v = _floats(crs, "--crs"), _floats(snrs, "--snrs")
    kw = _sweep_args(verbose, seeds, feat, ad)
    run_cr_sweep(out=out, task=tasks, crs=crs_v, snrs=snrs_v, seeds=seeds, snr_source=snr_source, channel=channel,
                 kd_direction=kd_direction, **kw)
    console.print((out / "cr-sweep.md").read_text())


@experiment_app.command("bits-sweep")
@friendly
@takes(feat=Features, ad=Adaptation)
def bits_sweep(
    feat: Features,
    ad: Adaptation,
    out: Path = typer.Option(Path("runs/bits-sweep"), "--out"),
    seeds: int = SeedsOpt,
    tasks: str = TaskOpt,
    bits: str = typer.Option("1,2,3,4,5,6,7,8", "--bits", help="q_b values"),
    snrs: str = typer.Option("-18,-10,5", "--snrs", help="Target SNRs (dB)"),
    snr_source: float = SnrSourceOpt,
    cr: float = typer.Option(0.1, "--cr", help="Compression rate a_out / a_in, in (0, 1]"),
    kd_direction: KDOpt = None,
    verbose: VerboseOpt = False,
) -> None:
    """Digital link: DASEIN accuracy vs quantiser bits q_b at several target SNRs."""
    from ..config import ConfigError
    from ..experiments import run_bits_sweep

    qb, snrs_v = _floats(bits, "--bits"), _floats(snrs, "--snrs")
    if any(b != int(b) for b in qb):
        raise ConfigError(f"--bits must be integers, got {bits!r}")
    kw = _sweep_args(verbose, seeds, feat, ad)
    run_bits_sweep(out=out, task=tasks, bits_list=[int(b) for b in qb], snrs=snrs_v, seeds=seeds,
                   snr_source=snr_source, cr=cr, kd_direction=kd_direction, **kw)
    console.print((out / "bits-sweep.md").read_text())


@experiment_app.command("view-dropout")
@friendly
@takes(feat=Features, ad=Adaptation)
def view_dropout(
    feat: Features,
    ad: Adaptation,
    out: Path = typer.Option(Path("runs/view-dropout"), "--out"),
    seeds: int = typer.Option(3, "--seeds", help="Number of seeds (mean and std reported)"),
    tasks: str = TaskOpt,
    rates: str = typer.Option("0,0.25", "--rates", help="View-dropout rates to train with (0: today's decoder)"),
    max_missing: int = typer.Option(2, "--max-missing", help="Report 0 .. N of the K views missing"),
    cr: float = typer.Option(0.1, "--cr", help="Compression rate a_out / a_in, in (0, 1]"),
    snr_source: float = SnrSourceOpt,
    verbose: VerboseOpt = False,
) -> None:
    """Source-only models trained with and without view dropout: accuracy with 0..N of 4 views missing
    (every set of missing devices averaged), on the held-out source split and the target domain."""
    from ..experiments.view_dropout import run_view_dropout

    rates_v = _floats(rates, "--rates")
    kw = _sweep_args(verbose, seeds, feat, ad)
    epochs, _ = kw.pop("epochs"), kw.pop("finetune_epochs")  # Test-d has one stage: --adapt-epochs is its E
    if epochs is not None:
        kw["overrides"]["epochs"] = epochs
    run_view_dropout(out=out, task=tasks, rates=rates_v, seeds=seeds, cr=cr, snr=snr_source, max_missing=max_missing,
                     **kw)
    console.print((out / "view-dropout.md").read_text())

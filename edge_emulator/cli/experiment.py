"""`edge-emu experiment table | snr-sweep | cr-sweep | bits-sweep`: the paper's experiments (resumable)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from ._app import app, console, friendly, setup_logging
from .options import (BatchSizeOpt, EpochsOpt, EpsilonOpt, EvalDrawsOpt, FinetuneEpochsOpt, KDOpt, Lambda1Opt,
                      Lambda2Opt, LambdaUdaOpt, LrOpt, PresetOpt, StepsOpt, ValFractionOpt)

experiment_app = typer.Typer(no_args_is_help=True, help="The paper's table and sweeps on a multi-domain dataset "
                                                         "(resumable: finished units are skipped when re-run).")
app.add_typer(experiment_app, name="experiment")

DATA_HELP = "Dataset folder DIR/<domain>/<class>/<image> (e.g. a PACS download); default: the built-in dataset"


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


def _common(seeds: int, epochs: Optional[int] = None) -> None:
    from ..config import ConfigError

    if seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {seeds}")
    if epochs is not None and epochs < 1:
        raise ConfigError(f"--epochs must be >= 1, got {epochs}")


def _overrides(**flags) -> dict:
    """The adaptation flags given on the command line (None = not given), as AdaptConfig fields."""
    from enum import Enum

    from ..adapt.config import AdaptConfig

    out = {k: (v.value if isinstance(v, Enum) else v) for k, v in flags.items() if v is not None}
    if "lr" in out:
        out["lr_head"] = out.pop("lr")
    AdaptConfig(**out).validate()  # refuse a bad value before any work
    return out


@experiment_app.command("table")
@friendly
def table(
    data: Optional[str] = typer.Option(None, "--data", help=DATA_HELP),
    out: Path = typer.Option(Path("runs/table"), "--out"),
    seeds: int = typer.Option(3, "--seeds"),
    tasks: Optional[List[str]] = typer.Option(None, "--tasks", help="SOURCE->TARGET, repeatable or comma-separated (default: all ordered pairs)"),
    channels: str = typer.Option("analog,digital", "--channels", help="analog, digital or both"),
    columns: Optional[str] = typer.Option(None, "--columns", "--methods", help="Subset of test-d,dann,dasein-s1-paper,dasein-s1-dsan,dasein-s1-auto,dasein,sc-da"),
    grid: str = typer.Option("lambda_uda=0,0.1,0.5,1", "--grid", help="Candidates of the auto column (over the dsan preset)"),
    validator: str = typer.Option("im", "--validator", help="Validator of the auto column: im, snd, dev, src-acc"),
    scda_tasks: Optional[str] = typer.Option(None, "--scda-tasks", help="Tasks that also run SC-DA (slow), e.g. photo->art_painting"),
    cr: float = typer.Option(0.1, "--cr"),
    snr: float = typer.Option(5.0, "--snr"),
    bits: int = typer.Option(2, "--bits", "--qb"),
    backbone: str = typer.Option("mobilenet_v2", "--backbone"),
    weights: str = typer.Option("imagenet", "--weights"),
    max_per_class: Optional[int] = typer.Option(None, "--max-per-class"),
    cache_dir: Optional[Path] = typer.Option(None, "--cache-dir"),
    device: str = typer.Option("cpu", "--torch-device"),
    epochs: EpochsOpt = None,
    lambda1: Lambda1Opt = None,
    lambda2: Lambda2Opt = None,
    epsilon: EpsilonOpt = None,
    eval_draws: EvalDrawsOpt = None,
    finetune_epochs: FinetuneEpochsOpt = None,
    report_only: bool = typer.Option(False, "--report-only", help="Train nothing: summarise the stored results"),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """All transfer tasks at CR 0.1, 5 dB: Test-d, DANN, DASEIN-S1 (paper, dsan, auto), DASEIN [, SC-DA]; mean ± std."""
    from ..experiments import run_table

    setup_logging(verbose)
    _common(seeds, epochs)
    ov = _overrides(epochs=epochs, lambda1=lambda1, lambda2=lambda2, epsilon=epsilon, eval_draws=eval_draws,
                    finetune_epochs=finetune_epochs)
    run_table(data=data, out=out, seeds=seeds, tasks=tasks, channels=[c.strip() for c in channels.split(",") if c.strip()],
              columns=[m.strip() for m in columns.split(",")] if columns else None, grid=grid, validator=validator,
              scda_tasks=[scda_tasks] if scda_tasks else None, cr=cr, snr=snr, bits=bits, backbone=backbone,
              weights=weights, cache_dir=cache_dir, max_per_class=max_per_class, device=device,
              report_only=report_only, overrides=ov)
    console.print((out / "table.md").read_text())


@experiment_app.command("snr-sweep")
@friendly
def snr_sweep(
    data: Optional[str] = typer.Option(None, "--data", help=DATA_HELP),
    out: Path = typer.Option(Path("runs/snr-sweep"), "--out"),
    seeds: int = typer.Option(1, "--seeds"),
    tasks: Optional[str] = typer.Option("photo->art_painting", "--tasks", "--task", help="One SOURCE->TARGET task"),
    epochs: EpochsOpt = None,
    finetune_epochs: FinetuneEpochsOpt = None,
    crs: str = typer.Option("0.1,0.25", "--crs"),
    snrs: str = typer.Option("-20,-15,-10,-5,0,5", "--snrs", help="Target SNRs (dB)"),
    ideal_snrs: Optional[str] = typer.Option(None, "--ideal-snrs", help="SNRs of the ideal reference (default: all; 'none' skips it)"),
    snr_source: float = typer.Option(5.0, "--snr-source"),
    channel: str = typer.Option("analog", "--channel"),
    bits: int = typer.Option(2, "--bits", "--qb"),
    kd_directions: str = typer.Option("hinton,paper", "--kd-directions"),
    backbone: str = typer.Option("mobilenet_v2", "--backbone"),
    weights: str = typer.Option("imagenet", "--weights"),
    max_per_class: Optional[int] = typer.Option(None, "--max-per-class"),
    cache_dir: Optional[Path] = typer.Option(None, "--cache-dir"),
    device: str = typer.Option("cpu", "--torch-device"),
    preset: PresetOpt = None,
    lambda_uda: LambdaUdaOpt = None,
    lambda1: Lambda1Opt = None,
    lambda2: Lambda2Opt = None,
    epsilon: EpsilonOpt = None,
    batch_size: BatchSizeOpt = None,
    steps_per_epoch: StepsOpt = None,
    val_fraction: ValFractionOpt = None,
    lr: LrOpt = None,
    eval_draws: EvalDrawsOpt = None,
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Accuracy vs target SNR: Test-d, DANN, DASEIN-S1, DASEIN (both KD directions) and the ideal reference."""
    from ..config import ConfigError
    from ..experiments import run_snr_sweep

    setup_logging(verbose)
    _common(seeds, epochs)
    if channel not in ("analog", "digital"):
        raise ConfigError(f"unknown channel {channel!r}; choose analog or digital")
    methods = ("test-d", "dann", "dasein-s1", "dasein") + (() if ideal_snrs == "none" else ("ideal",))
    ov = _overrides(lambda_uda=lambda_uda, lambda1=lambda1, lambda2=lambda2, epsilon=epsilon, batch_size=batch_size,
                    steps_per_epoch=steps_per_epoch, val_fraction=val_fraction, lr=lr, eval_draws=eval_draws)
    pr = preset.value if preset else "paper"
    run_snr_sweep(data=data, out=out, seeds=seeds, task=tasks, epochs=epochs, finetune_epochs=finetune_epochs,
                  crs=_floats(crs, "--crs"), snrs=_floats(snrs, "--snrs"), snr_source=snr_source, channel=channel,
                  bits=bits, kd_directions=[d.strip() for d in kd_directions.split(",") if d.strip()], methods=methods,
                  ideal_snrs=None if ideal_snrs in (None, "none") else _floats(ideal_snrs, "--ideal-snrs"),
                  backbone=backbone, weights=weights, cache_dir=cache_dir, max_per_class=max_per_class, device=device,
                  preset=pr, overrides=ov)
    console.print((out / "snr-sweep.md").read_text())


@experiment_app.command("cr-sweep")
@friendly
def cr_sweep(
    data: Optional[str] = typer.Option(None, "--data", help=DATA_HELP),
    out: Path = typer.Option(Path("runs/cr-sweep"), "--out"),
    seeds: int = typer.Option(1, "--seeds"),
    tasks: Optional[str] = typer.Option("photo->art_painting", "--tasks", "--task"),
    epochs: EpochsOpt = None,
    finetune_epochs: FinetuneEpochsOpt = None,
    crs: str = typer.Option("0.05,0.1,0.25,0.55,1", "--crs"),
    snrs: str = typer.Option("-20,-10,5", "--snrs"),
    snr_source: float = typer.Option(5.0, "--snr-source"),
    channel: str = typer.Option("analog", "--channel"),
    kd_direction: KDOpt = None,
    backbone: str = typer.Option("mobilenet_v2", "--backbone"),
    weights: str = typer.Option("imagenet", "--weights"),
    max_per_class: Optional[int] = typer.Option(None, "--max-per-class"),
    cache_dir: Optional[Path] = typer.Option(None, "--cache-dir"),
    device: str = typer.Option("cpu", "--torch-device"),
    preset: PresetOpt = None,
    lambda_uda: LambdaUdaOpt = None,
    lambda1: Lambda1Opt = None,
    lambda2: Lambda2Opt = None,
    epsilon: EpsilonOpt = None,
    batch_size: BatchSizeOpt = None,
    steps_per_epoch: StepsOpt = None,
    val_fraction: ValFractionOpt = None,
    lr: LrOpt = None,
    eval_draws: EvalDrawsOpt = None,
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Bandwidth-accuracy trade-off: DASEIN accuracy vs CR at several target SNRs."""
    from ..experiments import run_cr_sweep

    setup_logging(verbose)
    _common(seeds, epochs)
    ov = _overrides(lambda_uda=lambda_uda, lambda1=lambda1, lambda2=lambda2, epsilon=epsilon, batch_size=batch_size,
                    steps_per_epoch=steps_per_epoch, val_fraction=val_fraction, lr=lr, eval_draws=eval_draws)
    run_cr_sweep(preset=preset.value if preset else "paper", overrides=ov, data=data, out=out, task=tasks, crs=_floats(crs, "--crs"), snrs=_floats(snrs, "--snrs"), seeds=seeds,
                 epochs=epochs, finetune_epochs=finetune_epochs, snr_source=snr_source, channel=channel,
                 kd_direction=kd_direction.value if kd_direction else None, backbone=backbone, weights=weights, cache_dir=cache_dir,
                 max_per_class=max_per_class, device=device)
    console.print((out / "cr-sweep.md").read_text())


@experiment_app.command("bits-sweep")
@friendly
def bits_sweep(
    data: Optional[str] = typer.Option(None, "--data", help=DATA_HELP),
    out: Path = typer.Option(Path("runs/bits-sweep"), "--out"),
    seeds: int = typer.Option(1, "--seeds"),
    tasks: Optional[str] = typer.Option("photo->art_painting", "--tasks", "--task"),
    epochs: EpochsOpt = None,
    finetune_epochs: FinetuneEpochsOpt = None,
    bits: str = typer.Option("1,2,3,4,5,6,7,8", "--bits", help="q_b values"),
    snrs: str = typer.Option("-18,-10,5", "--snrs"),
    snr_source: float = typer.Option(5.0, "--snr-source"),
    cr: float = typer.Option(0.1, "--cr"),
    kd_direction: KDOpt = None,
    backbone: str = typer.Option("mobilenet_v2", "--backbone"),
    weights: str = typer.Option("imagenet", "--weights"),
    max_per_class: Optional[int] = typer.Option(None, "--max-per-class"),
    cache_dir: Optional[Path] = typer.Option(None, "--cache-dir"),
    device: str = typer.Option("cpu", "--torch-device"),
    preset: PresetOpt = None,
    lambda_uda: LambdaUdaOpt = None,
    lambda1: Lambda1Opt = None,
    lambda2: Lambda2Opt = None,
    epsilon: EpsilonOpt = None,
    batch_size: BatchSizeOpt = None,
    steps_per_epoch: StepsOpt = None,
    val_fraction: ValFractionOpt = None,
    lr: LrOpt = None,
    eval_draws: EvalDrawsOpt = None,
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Digital link: DASEIN accuracy vs quantiser bits q_b at several target SNRs."""
    from ..config import ConfigError
    from ..experiments import run_bits_sweep

    setup_logging(verbose)
    _common(seeds, epochs)
    qb = _floats(bits, "--bits")
    if any(b != int(b) for b in qb):
        raise ConfigError(f"--bits must be integers, got {bits!r}")
    ov = _overrides(lambda_uda=lambda_uda, lambda1=lambda1, lambda2=lambda2, epsilon=epsilon, batch_size=batch_size,
                    steps_per_epoch=steps_per_epoch, val_fraction=val_fraction, lr=lr, eval_draws=eval_draws)
    run_bits_sweep(preset=preset.value if preset else "paper", overrides=ov, data=data, out=out, task=tasks, bits_list=[int(b) for b in qb], snrs=_floats(snrs, "--snrs"),
                   seeds=seeds, epochs=epochs, finetune_epochs=finetune_epochs, snr_source=snr_source, cr=cr,
                   kd_direction=kd_direction.value if kd_direction else None, backbone=backbone, weights=weights, cache_dir=cache_dir,
                   max_per_class=max_per_class, device=device)
    console.print((out / "bits-sweep.md").read_text())

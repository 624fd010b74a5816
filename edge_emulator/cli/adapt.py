"""`edge-emu adapt`: adapt a system to an unlabeled target domain (and target SNR) with one method."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ._app import app, console, friendly, print_table, setup_logging

DATA_HELP = "Dataset folder DIR/<domain>/<class>/<image> (e.g. a PACS download); default: the built-in dataset"


@app.command()
@friendly
def adapt(
    method: str = typer.Option("dasein", "--method", help="test-d, dann, sc-da, dasein-s1 or dasein"),
    data: Optional[str] = typer.Option(None, "--data", help=DATA_HELP),
    source: str = typer.Option(..., "--source", help="Labeled source domain"),
    target: str = typer.Option(..., "--target", help="Unlabeled target domain (labels only for reporting)"),
    out: Path = typer.Option(Path("runs/adapt"), "--out", help="Checkpoint + metrics.json directory"),
    snr_source: str = typer.Option("5", "--snr-source", help="Source link SNR (dB): one value or one per device"),
    snr_target: Optional[str] = typer.Option(None, "--snr-target", help="Target link SNR (dB), one or per device; default: the source SNR"),
    channel: str = typer.Option("analog", "--channel", help="analog (AWGN) or digital (q_b-bit ADC + QPSK)"),
    bits: int = typer.Option(2, "--bits", "--qb", help="q_b of the digital link"),
    cr: float = typer.Option(0.1, "--cr", help="Compression rate a_out / a_in, in (0, 1]"),
    epochs: int = typer.Option(100, "--epochs", help="E, epochs of source training / step 1"),
    finetune_epochs: Optional[int] = typer.Option(None, "--finetune-epochs", help="E_f of step 2 (default 20 analog, 10 digital)"),
    seed: int = typer.Option(0, "--seed", help="First seed"),
    seeds: int = typer.Option(1, "--seeds", help="Number of seeds (mean and std reported)"),
    backbone: str = typer.Option("mobilenet_v2", "--backbone", help="E_SRE: mobilenet_v2, resnet18/34/50"),
    weights: str = typer.Option("imagenet", "--weights", help="imagenet | none | PATH"),
    finetune_backbone: bool = typer.Option(False, "--finetune-backbone", help="Train E_SRE end to end on images (GPU job)"),
    max_per_class: Optional[int] = typer.Option(None, "--max-per-class", help="Use only the first N images of each class"),
    kd_direction: str = typer.Option("hinton", "--kd-direction", help="KD term: hinton (-sum p_tc log p_st) or paper (-sum p_st log p_tc)"),
    cache_dir: Optional[Path] = typer.Option(None, "--cache-dir", help="Feature cache directory"),
    device: str = typer.Option("cpu", "--torch-device", help="cpu or cuda"),
    no_curves: bool = typer.Option(False, "--no-curves", help="Skip the per-epoch target accuracy curve (reporting only)"),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Adapt to an unlabeled target domain; write a checkpoint and metrics.json (last epoch, never the best)."""
    from ..adapt import run_adapt_job
    from ..config import ConfigError

    setup_logging(verbose)
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ConfigError("--torch-device cuda requested but no CUDA device is available")
    m = run_adapt_job(method=method, data=data, source=source, target=target, out=out, snr_source=snr_source,
                      snr_target=snr_target, channel=channel, bits=bits, cr=cr, epochs=epochs,
                      finetune_epochs=finetune_epochs, seed=seed, seeds=seeds, backbone=backbone, weights=weights,
                      finetune_backbone=finetune_backbone, max_per_class=max_per_class, kd_direction=kd_direction,
                      cache_dir=cache_dir, device=device, curves=not no_curves)
    rows = [{"seed": r["seed"], "target_accuracy": r["target_accuracy"], "source_accuracy": r["source_accuracy"],
             "train_s": r["train_seconds"]} for r in m["per_seed"]]
    if seeds > 1:
        rows.append({"seed": "mean ± std", "target_accuracy": f"{m['target_accuracy']:.4f} ± {m['target_accuracy_std']:.4f}",
                     "source_accuracy": f"{m['source_accuracy']:.4f} ± {m['source_accuracy_std']:.4f}",
                     "train_s": sum(r["train_seconds"] for r in m["per_seed"])})
    snr_t = ",".join(f"{s:g}" for s in m["snr_db_target"])
    snr_s = ",".join(f"{s:g}" for s in m["snr_db_source"])
    print_table(f"{method} {source}->{target}, {channel}, CR {cr}, SNR {snr_s} -> {snr_t} dB", rows)
    console.print(f"wall time {m['wall_seconds']:.1f} s; checkpoint and metrics.json in {out}")

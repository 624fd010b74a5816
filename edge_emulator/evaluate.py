"""`edge-emu eval` as a function: accuracy and confusion matrix of a checkpoint on one domain, over
the AWGN link it was trained on or over a fading link (channels/fading.py)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch

from .checkpoint import load_checkpoint
from .config import ConfigError, SystemConfig, parse_snr, write_json
from .data import DatasetError
from .metrics import confusion_matrix, plot_confusion
from .models.system import make_channel
from .pipeline import Extractor, check_domain, configure_torch, domain_features, domain_views, open_dataset
from .training.loop import predict

log = logging.getLogger(__name__)


def fading_link(cfg: SystemConfig, model, csi: str = "perfect", pilots: int = 4):
    """The stateless fading block of ``cfg``'s link kind for ``model`` (a FadingModel), or None for the
    plain AWGN link."""
    from .channels import FadingAnalogLink, FadingDigitalLink

    if model.is_awgn and csi == "perfect":
        return None
    if cfg.channel == "analog":
        return FadingAnalogLink(model, csi, pilots)
    return FadingDigitalLink(model, csi, pilots, cfg.bits, cfg.modulation, cfg.mapping, cfg.rsin_r)


@torch.no_grad()
def predict_over_link(system, data, link, snr_db, generator: torch.Generator,
                      batch_size: int = 256, device: str = "cpu") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(logits [N, C], labels [N], gains [N, K]) of ``system`` over the fading block ``link``.

    The frames are the data set's samples in order; the gains of all N frames are drawn at once from
    ``generator`` (so coherence blocks run across batches), then each batch's channel noise.
    """
    from .channels import draw_gains

    was_training = system.training
    system.eval()
    link.eval()
    n, k = len(data), system.cfg.num_devices
    gains = draw_gains(link.model, (n,), k, generator=generator)
    snr = torch.as_tensor(snr_db, dtype=torch.float64)  # [K], or [N, K] per frame (a schedule)
    outs, ys = [], []
    system.to(device)
    for i in range(0, n, batch_size):
        idx = torch.arange(i, min(n, i + batch_size))
        x, y = data.batch(idx)
        x = x.to(device)
        f = x if x.dim() == 3 else system.extract(x)
        z = system.encode_features(f)
        z_hat = link(z, snr_db=snr[idx] if snr.dim() == 2 else snr, generator=generator, gains=gains[idx])
        outs.append(system.server_decode(z_hat).cpu())
        ys.append(y)
    system.train(was_training)
    return torch.cat(outs), torch.cat(ys), gains


def run_eval(*, checkpoint: Path, data: str | None, domain: str, snr: str | None = None, channel: str | None = None,
             bits: int | None = None, out: Path | None = None, max_per_class: int | None = None,
             cache_dir: Path | None = None, seed: int = 0, device: str = "cpu", fading: str = "none",
             rician_k: float = 0.0, coherence: int = 1, csi: str = "perfect", pilots: int = 4,
             shadowing_db: float = 0.0, snr_schedule: str | None = None, interp: str = "step",
             fps: float = 4.0) -> dict[str, Any]:
    """``fading`` / ``rician_k`` / ``coherence`` (frames) / ``csi`` / ``pilots`` / ``shadowing_db``:
    evaluate over that fading link (channels/fading.py; the data set's samples are the frames, in
    order) with the noise and gains from ``torch.Generator().manual_seed(seed)``; the defaults keep
    the plain AWGN link (and its global-RNG noise, as before). ``snr_schedule`` (channels/schedule.py,
    ``interp`` step or linear): frame i is sent at t = i / ``fps`` s at the schedule's SNRs, with the
    checkpoint's (or ``snr``'s) SNRs as the base; the result adds the accuracy of each SNR segment."""
    from .channels import FadingModel
    from .channels.fading import _check_csi

    # every option is checked before any work
    model = FadingModel(fading, k_factor=float(rician_k), coherence=int(coherence), shadowing_db=float(shadowing_db))
    _check_csi(csi, pilots)
    if not fps > 0:
        raise ConfigError(f"--fps must be > 0, got {fps}")
    configure_torch()
    system, meta = load_checkpoint(checkpoint, with_extractor=True)
    folder = open_dataset(data)
    check_domain(folder, domain)
    if folder.classes != system.cfg.classes:
        raise DatasetError(f"dataset classes {folder.classes} differ from the checkpoint's {system.cfg.classes}")
    cfg = system.cfg
    if channel is not None or bits is not None:
        if channel == "digital" and cfg.channel == "analog":
            log.warning("evaluating an analog-trained system on the digital link: features are clipped to [-1, 1]")
        d = cfg.to_dict()
        d.update({k: v for k, v in {"channel": channel, "bits": bits}.items() if v is not None})
        cfg = SystemConfig.from_dict(d)
        system.cfg = cfg
        system.channel = make_channel(cfg)
    if snr is not None:
        system.set_snr(parse_snr(snr, cfg.num_devices))
        cfg.snr_db = parse_snr(snr, cfg.num_devices)
    link = fading_link(cfg, model, csi, pilots)
    schedule = None
    if snr_schedule is not None:
        from .channels import FadingAnalogLink, FadingDigitalLink, FadingModel, SnrSchedule

        schedule = SnrSchedule.parse(snr_schedule, cfg.snr_db, cfg.num_devices, interp=interp)
        if link is None:  # per-frame SNRs need the stateless block; without fading it is the AWGN link
            link = (FadingAnalogLink(FadingModel("none")) if cfg.channel == "analog" else
                    FadingDigitalLink(FadingModel("none"), bits=cfg.bits, modulation=cfg.modulation,
                                      mapping=cfg.mapping, r=cfg.rsin_r))
    torch.manual_seed(seed)
    if meta.get("extractor_file"):
        sets = domain_views(folder, [domain], cfg, max_per_class)
    else:
        ex = Extractor(system.extractor, cfg.backbone, cfg.weights, meta.get("weights_identity", ""))
        sets = domain_features(folder, [domain], ex, cfg, cache_dir=cache_dir, max_per_class=max_per_class)
        system.extractor = None
    extra: dict[str, Any] = {}
    if link is None:
        logits, y = predict(system, sets[domain], device=device)
    else:
        n = len(sets[domain])
        snr_frames = (torch.tensor(cfg.snr_db, dtype=torch.float64).expand(n, -1) if schedule is None
                      else schedule.at(torch.arange(n, dtype=torch.float64) / fps))
        logits, y, gains = predict_over_link(system, sets[domain], link, snr_frames,
                                             torch.Generator().manual_seed(seed), device=device)
        inst_db = 10 * torch.log10(gains.abs().pow(2).clamp_min(1e-30)) + snr_frames
        extra = {"fading": {**link.model.to_dict(), "csi": link.csi, "pilots": link.pilots if link.csi == "estimated" else None},
                 "instantaneous_snr_db": {"mean": inst_db.mean(0).tolist(), "p10": inst_db.quantile(0.1, dim=0).tolist(),
                                          "p50": inst_db.quantile(0.5, dim=0).tolist()}}
        if schedule is not None:
            correct = logits.argmax(1) == y
            segments, start = [], 0
            for i in range(1, n + 1):
                if i == n or not torch.equal(snr_frames[i], snr_frames[start]):
                    segments.append({"t_start_s": start / fps, "t_end_s": i / fps, "frames": i - start,
                                     "snr_db": snr_frames[start].tolist(),
                                     "accuracy": float(correct[start:i].float().mean())})
                    start = i
            extra["snr_schedule"] = {"schedule": str(schedule), "interp": interp, "fps": fps,
                                     "segments": segments if len(segments) <= 100 else segments[:100]}
    pred = logits.argmax(1)
    cm = confusion_matrix(pred, y, cfg.num_classes)
    out = Path(out or checkpoint)
    png = plot_confusion(cm, cfg.classes, out / f"confusion-{domain}.png",
                         title=f"{domain}: {float((pred == y).float().mean()):.1%} ({cfg.channel}"
                               f"{', ' + link.model.kind + ' fading' if link is not None and link.model.kind != 'none' else ''}, SNR {cfg.snr_db[0]:g} dB)")
    result = {"checkpoint": str(checkpoint), "domain": domain, "accuracy": float((pred == y).float().mean()),
              "n": int(len(y)), "channel": cfg.channel, "bits": cfg.bits, "snr_db": cfg.snr_db,
              "confusion_matrix": cm.tolist(), "classes": cfg.classes, "confusion_png": str(png),
              "fading": None, **extra}
    write_json(out / f"eval-{domain}.json", result)
    return result

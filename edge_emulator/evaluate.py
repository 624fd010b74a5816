"""`edge-emu eval` as a function: accuracy and confusion matrix of a checkpoint on one domain, over
the link it was trained on (AWGN, digital, fading) or another one, at its SNR or another one. The
SNR is an argument of every link call here: evaluating never changes the loaded system."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch

from .checkpoint import load_checkpoint
from .config import ConfigError, SystemConfig, parse_snr, write_json
from .data import DatasetError
from .metrics import confusion_matrix, plot_confusion
from .channels.link import is_fading, link_overrides, link_record
from .models.system import make_channel
from .pipeline import Extractor, check_domain, configure_torch, domain_features, domain_views, open_dataset

log = logging.getLogger(__name__)


@torch.no_grad()
def predict_over_link(system, data, link, snr_db, generator: torch.Generator,
                      batch_size: int = 256, device: str = "cpu") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """(logits [N, C], labels [N], gains [N, K] or None) of ``system`` over the stateless link block
    ``link`` (channels/: AWGN, digital, or fading) at ``snr_db`` ([K], or [N, K] per frame).

    The frames are the data set's samples in order; a fading block's gains of all N frames are drawn
    at once from ``generator`` (so coherence blocks run across batches), then each batch's noise.
    ``system`` is not changed (its train/eval mode is restored).
    """
    from .channels import draw_gains

    was_training = system.training
    system.eval()
    link.eval()
    n, k = len(data), system.cfg.num_devices
    model = getattr(link, "model", None)  # a fading block's FadingModel; AWGN blocks have none
    gains = draw_gains(model, (n,), k, generator=generator) if model is not None else None
    snr = torch.as_tensor(snr_db, dtype=torch.float64)
    outs, ys = [], []
    system.to(device)
    for i in range(0, n, batch_size):
        idx = torch.arange(i, min(n, i + batch_size))
        x, y = data.batch(idx)
        x = x.to(device)
        f = x if x.dim() == 3 else system.extract(x)
        z = system.encode_features(f)
        s_b = snr[idx] if snr.dim() == 2 else snr
        z_hat = link(z, s_b, generator) if gains is None else link(z, s_b, generator, gains[idx])
        outs.append(system.server_decode(z_hat).cpu())
        ys.append(y)
    system.train(was_training)
    return torch.cat(outs), torch.cat(ys), gains


def run_eval(*, checkpoint: Path, data: str | None, domain: str, snr: str | None = None, channel: str | None = None,
             bits: int | None = None, out: Path | None = None, max_per_class: int | None = None,
             cache_dir: Path | None = None, seed: int = 0, device: str = "cpu", fading: str | None = None,
             rician_k: float | None = None, coherence: int | None = None, csi: str | None = None,
             pilots: int | None = None, shadowing_db: float | None = None, equalizer: str | None = None,
             snr_schedule: str | None = None,
             interp: str = "step", fps: float = 4.0) -> dict[str, Any]:
    """Accuracy of the checkpoint on ``domain`` over its link at ``snr`` (default: the checkpoint's SNR).

    The SNR goes from here into every call of the link block (``predict_over_link``); nothing in the
    loaded system is changed. ``channel`` / ``bits`` and the link model (``fading``, ``rician_k``,
    ``coherence`` in frames, ``csi``, ``pilots``, ``shadowing_db``, ``equalizer``; channels/fading.py) override the
    checkpoint's link where given (None: the checkpoint's, an AWGN link for checkpoints older than
    fading). The data set's samples are the frames, in order; the noise and gains come from
    ``torch.Generator().manual_seed(seed)``. ``snr_schedule`` (channels/schedule.py, ``interp`` step
    or linear): frame i is sent at t = i / ``fps`` s at the schedule's SNRs, with the checkpoint's
    (or ``snr``'s) SNRs as the base; the result adds the accuracy of each SNR segment."""
    from .channels import SnrSchedule

    # every option is checked before any work
    link_kw = link_overrides(channel or "analog", fading=fading, rician_k=rician_k, coherence=coherence, csi=csi,
                             pilots=pilots, shadowing_db=shadowing_db, equalizer=equalizer)
    if not fps > 0:
        raise ConfigError(f"--fps must be > 0, got {fps}")
    configure_torch()
    system, meta = load_checkpoint(checkpoint, with_extractor=True)
    folder = open_dataset(data)
    check_domain(folder, domain)
    if folder.classes != system.cfg.classes:
        raise DatasetError(f"dataset classes {folder.classes} differ from the checkpoint's {system.cfg.classes}")
    d = system.cfg.to_dict()
    d.update({k: v for k, v in {"channel": channel, "bits": bits, **link_kw}.items() if v is not None})
    cfg = SystemConfig.from_dict(d)  # the link evaluated over (the system keeps its own config)
    if cfg.channel == "digital" and system.cfg.channel == "analog":
        log.warning("evaluating an analog-trained system on the digital link: features are clipped to [-1, 1]")
    link = make_channel(cfg)
    snr_db = parse_snr(snr, cfg.num_devices) if snr is not None else list(system.cfg.snr_db)
    schedule = (SnrSchedule.parse(snr_schedule, snr_db, cfg.num_devices, interp=interp)
                if snr_schedule is not None else None)
    if meta.get("extractor_file"):
        sets = domain_views(folder, [domain], cfg, max_per_class)
    else:
        ex = Extractor(system.extractor, cfg.backbone, cfg.weights, meta.get("weights_identity", ""))
        sets = domain_features(folder, [domain], ex, cfg, cache_dir=cache_dir, max_per_class=max_per_class)
        system.extractor = None
    n = len(sets[domain])
    snr_frames = (torch.tensor(snr_db, dtype=torch.float64).expand(n, -1) if schedule is None
                  else schedule.at(torch.arange(n, dtype=torch.float64) / fps))
    logits, y, gains = predict_over_link(system, sets[domain], link, snr_frames, torch.Generator().manual_seed(seed),
                                         device=device)
    fading_on = is_fading(cfg)
    extra: dict[str, Any] = {"fading": link_record(cfg) if fading_on or schedule is not None else None}
    if gains is not None:
        inst_db = 10 * torch.log10(gains.abs().pow(2).clamp_min(1e-30)) + snr_frames
        extra["instantaneous_snr_db"] = {"mean": inst_db.mean(0).tolist(), "p10": inst_db.quantile(0.1, dim=0).tolist(),
                                         "p50": inst_db.quantile(0.5, dim=0).tolist()}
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
    acc = float((pred == y).float().mean())
    kind = f", {cfg.fading} fading" if cfg.fading != "none" else ""
    png = plot_confusion(cm, cfg.classes, out / f"confusion-{domain}.png",
                         title=f"{domain}: {acc:.1%} ({cfg.channel}{kind}, SNR {snr_db[0]:g} dB)")
    result = {"checkpoint": str(checkpoint), "domain": domain, "accuracy": acc,
              "n": int(len(y)), "channel": cfg.channel, "bits": cfg.bits, "snr_db": snr_db,
              "snr_db_trained": list(system.cfg.snr_db),
              "confusion_matrix": cm.tolist(), "classes": cfg.classes, "confusion_png": str(png), **extra}
    write_json(out / f"eval-{domain}.json", result)
    return result

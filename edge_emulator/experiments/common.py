"""What every experiment shares: a resumable result store, the data, training and evaluating one model.

Resumability: each unit of work (a task, method, seed, channel, ...) is saved as its own JSON
file under ``OUT/results/`` the moment it finishes and is skipped when the experiment is run
again, so an interrupted table continues where it stopped. Models that later steps reuse (the
DASEIN-S1 teacher of the SNR sweep, the models plotted) are saved under ``OUT/models/``.
"""

from __future__ import annotations

import copy
import json
import logging
import platform
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from ..adapt.job import logits_of
from ..config import SystemConfig, write_json
from ..models import EdgeInferenceSystem
from ..models.extractor import FEATURE_DIMS

log = logging.getLogger(__name__)

PACS_DOMAINS = ("art_painting", "cartoon", "photo", "sketch")


class ResultStore:
    def __init__(self, out: Path) -> None:
        self.out = Path(out)
        self.dir = self.out / "results"
        self.models = self.out / "models"

    def _path(self, key: str) -> Path:
        return self.dir / (key.replace("/", "__") + ".json")

    def get(self, key: str) -> dict | None:
        p = self._path(key)
        if not p.is_file():
            return None
        try:
            return json.loads(p.read_text())
        except Exception:
            return None

    def put(self, key: str, value: dict) -> dict:
        write_json(self._path(key), {"key": key, **value})
        return value

    def all(self) -> list[dict]:
        if not self.dir.is_dir():
            return []
        return [json.loads(p.read_text()) for p in sorted(self.dir.glob("*.json"))]

    def save_model(self, key: str, system: EdgeInferenceSystem) -> None:
        from safetensors.torch import save_file

        self.models.mkdir(parents=True, exist_ok=True)
        name = key.replace("/", "__")
        save_file({k: v.detach().cpu().contiguous() for k, v in system.head_state_dict().items()},
                  str(self.models / f"{name}.safetensors"))
        write_json(self.models / f"{name}.json", system.cfg.to_dict())

    def load_model(self, key: str) -> EdgeInferenceSystem | None:
        from safetensors.torch import load_file

        name = key.replace("/", "__")
        w, c = self.models / f"{name}.safetensors", self.models / f"{name}.json"
        if not (w.is_file() and c.is_file()):
            return None
        system = EdgeInferenceSystem(SystemConfig.from_dict(json.loads(c.read_text())))
        system.load_state_dict(load_file(str(w)), strict=False)
        return system.eval()


def machine_info() -> dict[str, Any]:
    try:
        cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")), "")
    except OSError:
        cpu = platform.processor()
    import os

    return {"cpu": cpu, "cores": os.cpu_count(), "threads": torch.get_num_threads(), "gpu": torch.cuda.is_available(),
            "torch": torch.__version__, "python": sys.version.split()[0], "platform": platform.platform()}


def load_domains(data: str | None, domains: Sequence[str] | None, *, backbone: str, weights: str,
                 cache_dir: Path | None = None, max_per_class: int | None = None, num_devices: int = 4,
                 device: str = "cpu", show_progress: bool | None = None):
    """(folder, {domain: FeatureSet}) from the feature cache (extracted once if absent)."""
    from ..pipeline import build_system, domain_features, make_extractor, open_dataset

    folder = open_dataset(data)
    domains = list(domains or folder.domains)
    for d in domains:
        if d not in folder.domains:
            from ..data import DatasetError

            raise DatasetError(f"unknown domain {d!r}; available: {', '.join(folder.domains)}")
    ex = make_extractor(backbone, weights)
    probe = build_system(folder, ex, backbone=backbone, weights=weights, cr=0.1, channel="analog",
                         snr_db=[5.0] * num_devices, bits=2, num_devices=num_devices)
    sets = domain_features(folder, domains, ex, probe.cfg, cache_dir=cache_dir, max_per_class=max_per_class,
                           device=device, show_progress=show_progress)
    load_domains.last_extractor = ex  # for methods that need the backbone again (SC-DA)
    return folder, sets, ex.identity


def system_config(classes: list[str], *, backbone: str, weights: str, cr: float, channel: str, bits: int,
                  snr_db: float | Sequence[float], num_devices: int = 4, **link: Any) -> SystemConfig:
    """``link``: the link model's fields (fading, csi, ...; channels/link.py), default AWGN."""
    snr = [float(snr_db)] * num_devices if isinstance(snr_db, (int, float)) else [float(s) for s in snr_db]
    return SystemConfig(num_classes=len(classes), classes=list(classes), num_devices=num_devices, backbone=backbone,
                        weights=weights, feature_dim=FEATURE_DIMS[backbone], cr=cr, channel=channel, snr_db=snr,
                        bits=bits, **link)


def fit(method: str, system_cfg: SystemConfig, source, target, cfg, snr_target=None):
    """Train one model (``cfg.seed``) through the adaptation job; returns (system, history, seconds)."""
    from ..adapt import AdaptJob, run_job

    res = run_job(AdaptJob(method, system_cfg, copy.deepcopy(cfg), seeds=1, snr_target=snr_target), source, target)
    c = res.candidates[0]
    return c.system, c.history, res.train_seconds


def distil(teacher, source, target, cfg, snr_target):
    """DASEIN step 2 of one saved step-1 model; returns (student, history rows, seconds)."""
    from ..adapt.job import _split
    from ..adapt.methods import Member, step2

    t0 = time.perf_counter()
    pool, _ = _split(source, cfg.val_fraction, cfg.seed)
    students, hists = step2([copy.deepcopy(teacher)], source, target, [Member(copy.deepcopy(cfg), pool)],
                            list(snr_target))
    return students[0].eval(), hists[0], time.perf_counter() - t0


def accuracy_at(system, data, snr_db, seed: int, draws: int = 3) -> tuple[float, np.ndarray]:
    """Accuracy (0..1, mean over ``draws`` noise draws) and predictions of ``system`` at ``snr_db``."""
    from ..adapt.job import EVAL_SEED, accuracy_draws

    k = system.cfg.num_devices
    snr = [float(snr_db)] * k if isinstance(snr_db, (int, float)) else list(snr_db)
    acc, pred = accuracy_draws(system, data, snr, seed + EVAL_SEED, draws)
    return acc, pred.numpy()


@torch.no_grad()
def received_features(system, data, snr_db, seed: int, n_max: int = 700) -> tuple[np.ndarray, np.ndarray]:
    """z_hat (flattened [N, K*a_out]) of a class-balanced subsample of ``data`` at ``snr_db`` (for t-SNE)."""
    gen = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(data), generator=gen)[:n_max].sort().values
    k = system.cfg.num_devices
    snr = [float(snr_db)] * k if isinstance(snr_db, (int, float)) else list(snr_db)
    _, z = logits_of(system, data.x[idx], snr, seed, return_received=True)
    return z.numpy(), data.y[idx].numpy()


def thin_history(hist: list[dict], keys=("stage", "epoch", "loss", "ce", "lmmd", "lmmd_estimate", "adv", "kd", "kd_kept",
                                        "train_accuracy", "target_accuracy", "seconds", "grad_norm")) -> list[dict]:
    return [{k: r[k] for k in keys if k in r} for r in hist]


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    a = np.asarray(values, dtype=np.float64)
    if not len(a):
        return float("nan"), float("nan")
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def fmt_pm(values: Sequence[float]) -> str:
    if not values:
        return "n/a"
    m, s = mean_std(values)
    return f"{100 * m:.2f} ± {100 * s:.2f}" if len(values) > 1 else f"{100 * m:.2f}"


def command_line() -> str:
    import shlex

    prog = sys.argv[0] if sys.argv else ""
    ours = "edge-emu" in prog or prog.replace("\\", "/").endswith("edge_emulator/__main__.py")  # python -m edge_emulator
    return " ".join(shlex.quote(a) for a in ["edge-emu", *sys.argv[1:]]) if ours else " ".join(sys.argv)


def log_line(out: Path, text: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "progress.log", "a") as fh:
        fh.write(time.strftime("%H:%M:%S ") + text + "\n")
    log.info(text)

"""Checkpoints: safetensors weights + a JSON config that rebuilds the system.

Layout of a checkpoint directory:
- ``config.json``: format tag, the SystemConfig, the TrainConfig, the data it was trained on and the
  identity of the backbone weights;
- ``model.safetensors``: the compressors and the decoder (what training changes on the CPU path);
- ``extractor.safetensors``: only when the backbone was fine-tuned end to end. Otherwise the
  backbone is rebuilt from its weights spec (``imagenet``, ``none`` + seed, or a file).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from .config import SystemConfig, TrainConfig, write_json
from .models import EdgeInferenceSystem, build_extractor

FORMAT = "edge_emulator.checkpoint/1"


class CheckpointError(ValueError):
    """Unreadable checkpoint or weights of another architecture (one-line message)."""


def save_checkpoint(out: Path, system: EdgeInferenceSystem, *, train_cfg: TrainConfig | None = None,
                    extra: dict[str, Any] | None = None, weights_identity: str = "", seed: int = 0) -> Path:
    from safetensors.torch import save_file

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    head = {k: v.detach().cpu().contiguous() for k, v in system.head_state_dict().items()}
    save_file(head, str(out / "model.safetensors"))
    extractor_file = None
    if train_cfg is not None and train_cfg.finetune_backbone and system.extractor is not None:
        save_file({k: v.detach().cpu().contiguous() for k, v in system.extractor.state_dict().items()},
                  str(out / "extractor.safetensors"))
        extractor_file = "extractor.safetensors"
    write_json(out / "config.json", {
        "format": FORMAT,
        "system": system.cfg.to_dict(),
        "train": train_cfg.to_dict() if train_cfg else None,
        "weights_identity": weights_identity,
        "extractor_seed": seed,
        "extractor_file": extractor_file,
        **(extra or {}),
    })
    return out


def read_config(path: Path) -> dict[str, Any]:
    path = Path(path)
    cfg_path = path / "config.json" if path.is_dir() else path
    if not cfg_path.is_file():
        raise CheckpointError(f"no checkpoint at {path} (config.json missing)")
    try:
        meta = json.loads(cfg_path.read_text())
    except Exception as exc:
        raise CheckpointError(f"unreadable checkpoint config {cfg_path}: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{cfg_path} is not an edge_emulator checkpoint (format {meta.get('format') if isinstance(meta, dict) else None!r})")
    return meta


def load_head(system: EdgeInferenceSystem, state: dict[str, torch.Tensor], source: str = "checkpoint") -> None:
    """Load the compressors and decoder of ``state``. Tensors of the link (``channel.*``: the SNR
    buffers that links once held) are the links' state, not weights: they are ignored."""
    state = {k: v for k, v in state.items() if not k.startswith("channel.")}
    own = system.head_state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = sorted(k for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape))
    if missing or unexpected or wrong:
        what = wrong[:1] or missing[:1] or unexpected[:1]
        raise CheckpointError(f"{source} does not fit this system ({len(missing)} missing, {len(unexpected)} "
                              f"unexpected, {len(wrong)} wrongly shaped tensors, e.g. {what[0]})")
    system.load_state_dict(state, strict=False)


def load_checkpoint(path: Path, with_extractor: bool = True) -> tuple[EdgeInferenceSystem, dict[str, Any]]:
    from safetensors.torch import load_file

    path = Path(path)
    meta = read_config(path)
    try:
        cfg = SystemConfig.from_dict(meta["system"])
    except Exception as exc:
        raise CheckpointError(f"checkpoint {path} has an invalid system config: {exc}") from None
    extractor = None
    if with_extractor:
        # the ImageNet variant the model was trained on, never another one
        variant = meta.get("weights_identity") if cfg.weights == "imagenet" else None
        extractor, _ = build_extractor(cfg.backbone, cfg.weights, seed=meta.get("extractor_seed", 0), variant=variant)
        if meta.get("extractor_file"):
            try:
                extractor.load_state_dict(load_file(str(path / meta["extractor_file"])))
            except Exception as exc:
                raise CheckpointError(f"checkpoint extractor {path / meta['extractor_file']} does not load: {exc}".splitlines()[0]) from None
    system = EdgeInferenceSystem(cfg, extractor)
    try:
        state = load_file(str(path / "model.safetensors"))
    except Exception as exc:
        raise CheckpointError(f"unreadable weights {path / 'model.safetensors'}: {exc}".splitlines()[0]) from None
    load_head(system, state, str(path / "model.safetensors"))
    system.eval()
    return system, meta

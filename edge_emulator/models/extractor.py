"""E_SRE, the semantic representation extractor (paper eq. 1, Sec. III-B1).

f^k = E_SRE(x^k; theta_SRE): a torchvision backbone with its classifier removed. The paper uses
ResNet-50 (a_in = 2048); resnet18/34 (512) and mobilenet_v2 (1280) are offered for CPUs.

Weights, following torchvision's weights API:
- ``imagenet``: torchvision's ImageNet-1k weights. They are read from the torch hub cache
  (``$TORCH_HOME/hub/checkpoints``) and downloaded by torchvision only when absent. When several
  variants exist (MobileNetV2 has V1 and V2) the one already cached is used, so the tool runs
  offline once any variant is cached.
- ``none``: random initialisation (seeded by the caller).
- ``PATH``: a state-dict file (``.pth``/``.pt`` via ``torch.load(weights_only=True)`` or
  ``.safetensors``) for the same architecture, with or without its classifier.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch
import torchvision
from torch import nn
from torchvision.models import get_model_weights

FEATURE_DIMS = {"resnet18": 512, "resnet34": 512, "resnet50": 2048, "mobilenet_v2": 1280}

# ImageNet normalisation used by every torchvision classification weight.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class WeightsError(ValueError):
    """Backbone weights missing, unreadable or of another architecture (one-line message)."""


@dataclass(frozen=True)
class ResolvedWeights:
    """What weights were actually loaded: recorded in checkpoints and in the feature-cache key."""

    spec: str  # imagenet | none | PATH
    identity: str  # e.g. 'MobileNet_V2_Weights.IMAGENET1K_V1' or 'file:<sha256-prefix>' or 'none'


def _hub_dir() -> Path:
    return Path(torch.hub.get_dir()) / "checkpoints"


def _imagenet_enum(backbone: str):
    enum = get_model_weights(backbone)
    variants = list(enum)
    cached = [w for w in variants if (_hub_dir() / os.path.basename(w.url)).is_file()]
    if enum.DEFAULT in cached:
        return enum.DEFAULT
    return cached[0] if cached else enum.DEFAULT


def _strip_classifier(model: nn.Module, backbone: str) -> nn.Module:
    if backbone.startswith("resnet"):
        model.fc = nn.Identity()
    else:
        model.classifier = nn.Identity()
    return model


def _file_identity(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return "file:" + h.hexdigest()[:16]


def _load_state_file(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise WeightsError(f"weights file not found: {path}")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:
            state = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # any parse failure is the user's file, not our bug
        raise WeightsError(f"cannot read weights file {path}: {type(exc).__name__}: {exc}".splitlines()[0]) from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsError(f"weights file {path} does not hold a state dict of tensors")
    return state


def build_extractor(backbone: str, weights: str = "none", seed: int | None = 0) -> tuple[nn.Module, ResolvedWeights]:
    """Build E_SRE: the backbone without classifier, mapping [B, 3, H, W] -> [B, a_in]."""
    if backbone not in FEATURE_DIMS:
        raise WeightsError(f"unknown backbone {backbone!r}; choose one of {', '.join(FEATURE_DIMS)}")
    builder = getattr(torchvision.models, backbone)
    if weights == "imagenet":
        enum = _imagenet_enum(backbone)
        try:
            model = builder(weights=enum)
        except Exception as exc:
            raise WeightsError(
                f"ImageNet weights {enum} for {backbone} are not in {_hub_dir()} and could not be downloaded "
                f"({type(exc).__name__}); put {os.path.basename(enum.url)} there or pass --weights PATH|none"
            ) from None
        return _strip_classifier(model, backbone), ResolvedWeights("imagenet", str(enum))
    if seed is not None:
        # Random init must be reproducible: the same seed gives the same extractor on every device.
        gen_state = torch.random.get_rng_state()
        torch.manual_seed(seed)
    model = _strip_classifier(builder(weights=None), backbone)
    if seed is not None:
        torch.random.set_rng_state(gen_state)
    if weights == "none":
        return model, ResolvedWeights("none", f"none:seed{seed}")
    path = Path(weights)
    state = _load_state_file(path)
    # Accept a full classifier checkpoint: drop the head we removed.
    state = {k: v for k, v in state.items() if not k.startswith(("fc.", "classifier."))}
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    wrong = [k for k, v in state.items() if k in own and own[k].shape != v.shape]
    if missing or unexpected or wrong:
        raise WeightsError(
            f"weights file {path} does not fit {backbone}: {len(missing)} missing, {len(unexpected)} unexpected, "
            f"{len(wrong)} wrongly shaped tensors"
        )
    model.load_state_dict(state)
    return model, ResolvedWeights(str(path), _file_identity(path))


def preprocess(images: torch.Tensor) -> torch.Tensor:
    """uint8 or [0, 1] float images [..., 3, H, W] -> ImageNet-normalised float32."""
    x = images.float()
    if images.dtype == torch.uint8:
        x = x / 255.0
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device).view(3, 1, 1)
    return (x - mean) / std

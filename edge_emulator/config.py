"""Typed configuration of the system and of training (the paper's Tables I and II).

Every config is a dataclass that round-trips through JSON, so a checkpoint holds everything
needed to rebuild the system it was trained with.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

BACKBONES = ("resnet18", "resnet34", "resnet50", "mobilenet_v2")
CHANNELS = ("analog", "digital")
#: complete target samples the adaptation service collects before it adapts (`adapter`, `up`)
DEFAULT_ADAPT_AFTER = 80
#: the adaptation service's n_b: the paper's (Table II: batch size 16);
#: the dsan preset's 32 would leave a few steps an epoch on tens of collected samples
SERVICE_BATCH_SIZE = 16
#: the adaptation service's step-1 seeds whose DASEIN step-1 models all teach step 2 as one
#: ensemble: 1, the paper's one model and the a priori choice (adapter/dasein.py: what 3 measured;
#: that measurement read target labels, so it does not set this default)
TEACHER_ENSEMBLE = 1
#: the SNR (dB) a source model is trained at unless told (`train`, `adapt`, `up`, the experiments)
DEFAULT_SNR_SOURCE = 5.0
#: view dropout of the emulator's models (`up`, `adapter`, `demo`; models/view_dropout.py): each
#: received view is zeroed with probability 1/4 during training, i.e. 1/K for the emulator's K = 4
#: devices (on average one dead device per sample). Fixed before any measurement, not tuned on any
#: accuracy; `train` and `adapt` (the paper's tables) default to 0.
DEFAULT_VIEW_DROPOUT = 0.25


class ConfigError(ValueError):
    """A configuration value outside its domain (one-line message)."""


def _snr_list(snr_db: float | Sequence[float], num_devices: int) -> list[float]:
    if isinstance(snr_db, (int, float)):
        return [float(snr_db)] * num_devices
    values = [float(s) for s in snr_db]
    if len(values) == 1:
        return values * num_devices
    if len(values) != num_devices:
        raise ConfigError(f"got {len(values)} SNR values for {num_devices} devices")
    return values


def parse_snr(text: str | float | Sequence[float], num_devices: int) -> list[float]:
    """Parse '5', '5,0,-3,2' or a list into one SNR (dB) per device."""
    if isinstance(text, str):
        try:
            parts = [float(p) for p in text.replace(" ", "").split(",") if p]
        except ValueError:
            raise ConfigError(f"SNR must be a number or comma-separated numbers in dB, got {text!r}") from None
        if not parts:
            raise ConfigError("empty SNR")
        return _snr_list(parts, num_devices)
    return _snr_list(text, num_devices)


@dataclass
class SystemConfig:
    """Structure of the semantic edge inference system (paper Table I, Sec. II, IV-A)."""

    num_classes: int
    classes: list[str] = field(default_factory=list)
    num_devices: int = 4  # K
    image_size: int = 224
    view_size: int = 150
    backbone: str = "resnet50"
    weights: str = "none"  # imagenet | none | PATH
    feature_dim: int = 0  # a_in, filled from the backbone
    cr: float = 0.1  # a_out / a_in
    channel: str = "analog"
    snr_db: list[float] = field(default_factory=lambda: [5.0] * 4)
    bits: int = 2  # q_b
    modulation: str = "qpsk"
    mapping: str = "gray"
    rsin_r: int = 3
    hidden: int = 256  # decoder width
    feature_norm: bool | None = None  # standardise backbone features (None: on for weights 'none')
    # the link model (channels/fading.py; checked where the link is built, models/system.make_channel):
    # block fading none | rayleigh | rician, its K-factor (linear), coherence (frames), receiver CSI
    # perfect | estimated (LS on `pilots` pilots), log-normal shadowing sigma (dB). Older checkpoints
    # lack these fields: they load as AWGN links. `snr_db` is the SNR the system is trained at (the
    # checkpoint's record); a call at another SNR passes it (forward_features(..., snr_db=...)).
    fading: str = "none"
    rician_k: float = 4.0
    coherence: int = 1
    csi: str = "perfect"
    pilots: int = 4
    shadowing_db: float = 0.0
    equalizer: str = "zf"  # the analog fading link's receiver: zf | mmse (channels/fading.py)
    view_dropout: float = 0.0  # training only: P(a received view is zeroed), models/view_dropout.py

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        if self.backbone not in BACKBONES:
            raise ConfigError(f"unknown backbone {self.backbone!r}; choose one of {', '.join(BACKBONES)}")
        if not (0.0 < float(self.cr) <= 1.0):
            raise ConfigError(f"CR must be in (0, 1], got {self.cr}")
        if self.channel not in CHANNELS:
            raise ConfigError(f"unknown channel {self.channel!r}; choose analog or digital")
        if int(self.bits) < 1:
            raise ConfigError(f"q_b (bits) must be >= 1, got {self.bits}")
        if self.num_devices < 1:
            raise ConfigError(f"number of devices must be >= 1, got {self.num_devices}")
        if self.view_size > self.image_size:
            raise ConfigError(f"view size {self.view_size} exceeds image size {self.image_size}")
        if self.num_classes < 2:
            raise ConfigError(f"need at least 2 classes, got {self.num_classes}")
        if not 0.0 <= float(self.view_dropout) < 1.0:
            raise ConfigError(f"view dropout must be in [0, 1), got {self.view_dropout}")
        self.view_dropout = float(self.view_dropout)
        self.snr_db = _snr_list(self.snr_db, self.num_devices)
        if self.feature_norm is None:
            self.feature_norm = self.weights == "none"

    @property
    def a_out(self) -> int:
        """Compressed feature size a_out = max(1, round(CR * a_in))."""
        return max(1, int(round(self.cr * self.feature_dim)))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SystemConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


@dataclass
class TrainConfig:
    """Training parameters (paper Table II: SGD, momentum 0.9, wd 5e-4, batch 16, E = 100)."""

    epochs: int = 100
    batch_size: int = 16
    lr_backbone: float = 1e-3
    lr_head: float = 1e-2  # E_CCE and D
    momentum: float = 0.9
    weight_decay: float = 5e-4
    seed: int = 0
    device: str = "cpu"
    finetune_backbone: bool = False
    val_fraction: float = 0.1  # held-out source split for reporting source accuracy
    num_workers: int = 0

    def validate(self) -> None:
        if self.epochs < 1:
            raise ConfigError(f"epochs must be >= 1, got {self.epochs}")
        if self.batch_size < 2:
            raise ConfigError(f"batch size must be >= 2, got {self.batch_size}")
        if not (0.0 <= self.val_fraction < 1.0):
            raise ConfigError(f"val fraction must be in [0, 1), got {self.val_fraction}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


def write_json(path: Path, obj: Any) -> None:
    """Write JSON atomically (a crash never leaves half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")
    tmp.replace(path)

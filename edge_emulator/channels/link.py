"""The link model of a :class:`~edge_emulator.config.SystemConfig`: which channel block its links are.

A configuration names its link by ``channel`` (analog | digital, with the modem settings) and the
fading fields ``fading`` (none | rayleigh | rician), ``rician_k`` (linear K-factor), ``coherence``
(frames per fading block), ``csi`` (perfect | estimated), ``pilots`` (LS pilots per frame) and
``shadowing_db`` (log-normal sigma), ``equalizer`` (zf | mmse, the analog fading link's receiver);
channels/fading.py defines each. The SNR is not part of the
link model: it is the links' state and goes into every call of the block.
"""

from __future__ import annotations

from typing import Any

from ..config import ConfigError, SystemConfig
from .fading import EQUALIZERS, FadingModel, _check_csi

#: the SystemConfig fields of the link model (the flags --fading, --rician-k, --coherence, --csi,
#: --pilots, --shadowing-db, --equalizer)
LINK_FIELDS = ("fading", "rician_k", "coherence", "csi", "pilots", "shadowing_db", "equalizer")


def link_model(cfg: SystemConfig) -> FadingModel:
    """The :class:`FadingModel` of ``cfg``'s links (checked: ConfigError, one line)."""
    return FadingModel(cfg.fading, k_factor=float(cfg.rician_k), coherence=int(cfg.coherence),
                       shadowing_db=float(cfg.shadowing_db))


def is_fading(cfg: SystemConfig) -> bool:
    """True when ``cfg``'s links are not plain AWGN (fading, shadowing or estimated CSI)."""
    return not link_model(cfg).is_awgn or cfg.csi != "perfect"


def check_link(cfg: SystemConfig) -> None:
    """ConfigError (one line) when ``cfg``'s link model is out of its domain."""
    link_model(cfg)
    _check_csi(cfg.csi, cfg.pilots)
    if cfg.equalizer not in EQUALIZERS:
        raise ConfigError(f"unknown equaliser {cfg.equalizer!r}: use one of {', '.join(EQUALIZERS)}")
    if cfg.channel == "digital" and cfg.equalizer != "zf":
        raise ConfigError("--equalizer mmse is the analog link's: the digital link demaps the zero-forced symbols")


def link_overrides(channel: str = "analog", **given: Any) -> dict[str, Any]:
    """The link fields that were given (None: not given), checked at once against the defaults of the
    others, for a ``channel`` (analog | digital) link: what a command puts into (or over) a SystemConfig."""
    out = {k: v for k, v in given.items() if v is not None}
    unknown = set(out) - set(LINK_FIELDS)
    if unknown:
        raise ValueError(f"not link fields: {sorted(unknown)}")
    check_link(SystemConfig(num_classes=2, feature_dim=1, channel=str(channel), **out))
    return out


def link_record(cfg: SystemConfig) -> dict[str, Any]:
    """What a result says of ``cfg``'s link model (kind, K-factor, coherence, shadowing, CSI)."""
    return {**link_model(cfg).to_dict(), "csi": cfg.csi, "pilots": cfg.pilots if cfg.csi == "estimated" else None,
            "equalizer": cfg.equalizer}

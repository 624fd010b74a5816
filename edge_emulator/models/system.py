"""EdgeInferenceSystem: K devices (E_SRE + E_CCE + link) and the edge server (D), eqs. 1-4.

The two sides can run separately, as the emulator's processes do:

- device side, device k: ``device_encode(k, view)`` = E_CCE^k(E_SRE(view)) (the channel input
  z^k), then ``device_link(k)(z, snr_db, generator)`` is that device's own link (AWGN, digital
  modem, or their fading versions: ``cfg.fading``);
- server side: ``server_decode(z_hat)`` concatenates the K received features in device order and
  applies D.

``forward`` composes exactly these pieces, so the same weights give the same prediction either
way. The backbone (theta_SRE) is shared by all devices; each device has its own compressor (and, for
random-init backbones, its own frozen feature standardisation, models/normalizer.py).
The extractor is optional: with a frozen backbone the CPU path works from cached features
(``forward_features``).
"""

from __future__ import annotations

import torch
from torch import nn

from ..channels import build_channel
from ..channels.link import check_link, is_fading, link_model  # noqa: F401 (is_fading: re-exported)
from ..config import SystemConfig
from .compressor import DeviceCompressors
from .decoder import Decoder
from .normalizer import FeatureNormalizer
from .view_dropout import ViewDropout, check_rate
from .extractor import FEATURE_DIMS, build_extractor, preprocess


def make_channel(cfg: SystemConfig, num_devices: int | None = None) -> nn.Module:
    """The stateless link block of ``cfg`` (AWGN, digital modem, or their fading versions:
    channels/link.py) for ``num_devices`` links (default K). It holds no SNR: callers pass
    ``snr_db`` to each call."""
    check_link(cfg)
    return build_channel(cfg.channel, cfg.num_devices if num_devices is None else num_devices, bits=cfg.bits,
                         modulation=cfg.modulation, mapping=cfg.mapping, r=cfg.rsin_r, fading=link_model(cfg),
                         csi=cfg.csi, pilots=cfg.pilots, equalizer=cfg.equalizer)


class EdgeInferenceSystem(nn.Module):
    def __init__(self, cfg: SystemConfig, extractor: nn.Module | None = None) -> None:
        super().__init__()
        if not cfg.feature_dim:
            cfg.feature_dim = FEATURE_DIMS[cfg.backbone]
        self.cfg = cfg
        self.extractor = extractor
        bounded = cfg.channel == "digital"
        self.normalizer = FeatureNormalizer(cfg.num_devices, cfg.feature_dim, enabled=cfg.feature_norm)
        self.compressors = DeviceCompressors(cfg.num_devices, cfg.feature_dim, cfg.a_out, bounded=bounded)
        self.channel = make_channel(cfg)
        self.view_dropout = ViewDropout(cfg.view_dropout)  # training only, between link and D
        self.decoder = Decoder(cfg.num_devices, cfg.a_out, cfg.num_classes, cfg.hidden)

    # -- construction -------------------------------------------------------------------
    @classmethod
    def build(cls, cfg: SystemConfig, with_extractor: bool = True, seed: int = 0) -> "EdgeInferenceSystem":
        extractor = None
        if with_extractor:
            extractor, resolved = build_extractor(cfg.backbone, cfg.weights, seed=seed)
        return cls(cfg, extractor)

    def head_state_dict(self) -> dict[str, torch.Tensor]:
        """Compressors + decoder: what adaptation changes when the backbone is frozen."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith(("extractor.", "channel."))}

    def set_view_dropout(self, p: float) -> None:
        """Train (and adapt) with views dropped at rate ``p`` from now on (kept in ``cfg``, so in checkpoints)."""
        self.view_dropout.p = check_rate(p)
        self.cfg.view_dropout = self.view_dropout.p

    # -- device side ----------------------------------------------------------------------
    def extract(self, views: torch.Tensor) -> torch.Tensor:
        """[B, K, 3, h, w] views (uint8 or normalised float) -> [B, K, a_in] semantic features f."""
        if self.extractor is None:
            raise RuntimeError("this system was built without an extractor; use cached features")
        b, k = views.shape[:2]
        x = preprocess(views.flatten(0, 1)) if views.dtype == torch.uint8 else views.flatten(0, 1)
        return self.extractor(x).view(b, k, -1)

    def device_encode(self, k: int, view: torch.Tensor) -> torch.Tensor:
        """Device k: [B, 3, h, w] view -> [B, a_out] channel input z^k."""
        x = preprocess(view) if view.dtype == torch.uint8 else view
        return self.device_compress(k, self.extractor(x))

    def device_compress(self, k: int, f: torch.Tensor) -> torch.Tensor:
        """Device k: [B, a_in] backbone features -> [B, a_out] channel input z^k."""
        return self.compressors.devices[k](self.normalizer(f, device=k))

    def device_link(self, k: int) -> nn.Module:
        """Device k's own link block (one link, the system's link model): call it with the device's
        SNR, ``link(z [B, 1, a], snr_db=..., generator=...)``."""
        return make_channel(self.cfg, 1)

    # -- server side ----------------------------------------------------------------------
    def server_decode(self, z_hat: torch.Tensor) -> torch.Tensor:
        """[B, K, a_out] received features -> [B, C] logits."""
        return self.decoder(z_hat)

    # -- joint ----------------------------------------------------------------------------
    def encode_features(self, f: torch.Tensor) -> torch.Tensor:
        return self.compressors(self.normalizer(f))

    def forward_features(self, f: torch.Tensor, return_received: bool = False,
                         generator: torch.Generator | None = None, *, snr_db, gains: torch.Tensor | None = None):
        """[B, K, a_in] features -> logits (and the received z_hat for alignment losses).

        ``snr_db``: the links' SNR of this call (one float, K floats or ``[B, K]``; the training
        loops pass ``cfg.snr_db``, evaluation the SNR it evaluates at); ``generator``: the channel
        noise (and fading gains) of this call (default: the global RNG); ``gains``: the fading gains
        ``[B, K]`` of a fading link (default: drawn from ``generator``). In training, the view dropout
        (rate ``cfg.view_dropout``) then draws from ``generator`` too.
        """
        z = self.encode_features(f)
        z_hat = self.channel(z, snr_db, generator) if gains is None else self.channel(z, snr_db, generator, gains)
        z_hat = self.view_dropout(z_hat, generator)  # training only: models/view_dropout.py
        logits = self.decoder(z_hat)
        return (logits, z_hat) if return_received else logits

    def forward(self, views: torch.Tensor, return_received: bool = False, generator: torch.Generator | None = None,
                *, snr_db, gains: torch.Tensor | None = None):
        return self.forward_features(self.extract(views), return_received, generator, snr_db=snr_db, gains=gains)

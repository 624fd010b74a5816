"""Device k of the emulator, without any networking (the process main wires it to Zenoh).

Per frame: view k of the scene -> E_SRE (the shared, frozen backbone) -> [the source feature
standardisation of random-init backbones, models/normalizer.py] -> E_CCE^k (this device's
compressor, of the frame's model version) -> the device's own link (analog AWGN at its SNR, or
the digital modem chain) -> a ``features`` envelope with the channel output ``z_hat`` as raw
float32 bytes, the frame id, device id, model version and timestamps. Every ``offer_every``-th
frame (by frame id, so all devices offer the same frames) it also makes an ``offer`` envelope
with the un-compressed backbone feature ``f`` (float16) for the adaptation service; offers carry
no label.

Weight updates arrive as signed bundles and commits (:class:`VersionManager`); the compressor of
a new version is used from its commit's switch frame on, exactly.

A *replay* device (``backbone=False``) skips E_SRE: it is given the frame's cached backbone
feature ``f`` (:meth:`DeviceCore.process_features`) and runs everything after it as a real
device does, so one process can emulate many cameras (``edge-emu device --replay --ids``).
"""

from __future__ import annotations

import logging
import time
from typing import Any

import torch

from ..channels.fading import draw_gains
from ..channels.pilots import received_pilots
from ..models import EdgeInferenceSystem
from ..models.extractor import preprocess
from ..transport import device_party, encode
from ..transport.weights import meta_a_out
from ..emulator.stages import DEVICE_STAGES, StageTimes
from ..emulator.versioning import VersionManager, base_digest

log = logging.getLogger(__name__)


def device_state(system: EdgeInferenceSystem, k: int) -> dict[str, torch.Tensor]:
    """What device k's rollout bundle carries: its compressor (``compressor.*``) and, when the
    system standardises backbone features, its slice of the statistics (``normalizer.mean`` /
    ``normalizer.std``, [a_in]) so a device never mixes one version's statistics with another's
    compressor."""
    out = {f"compressor.{n}": t.detach().cpu().clone().contiguous()
           for n, t in system.compressors.devices[k].state_dict().items()}
    if system.normalizer.enabled:
        out["normalizer.mean"] = system.normalizer.mean[k].detach().cpu().clone().contiguous()
        out["normalizer.std"] = system.normalizer.std[k].detach().cpu().clone().contiguous()
    return out


def compressor_shapes(base: dict, a_out: int) -> dict:
    """Device k's bundle shapes with a compressor of ``a_out`` outputs (the normalizer's stay)."""
    out = dict(base)
    a_in = base["compressor.linear.weight"][1]
    out["compressor.linear.weight"], out["compressor.linear.bias"] = (a_out, a_in), (a_out,)
    return out


class DeviceCore:
    def __init__(self, system: EdgeInferenceSystem, k: int, *, key: bytes, rejects, snr_db: float | None = None,
                 offer_every: int = 0, seed: int = 0, system_id: str | None = None, base: str | None = None,
                 state_path=None, backbone: bool = True) -> None:
        if backbone and system.extractor is None:
            raise ValueError("a device needs the backbone (load the checkpoint with its extractor)")
        if not 0 <= k < system.cfg.num_devices:
            raise ValueError(f"device index {k} outside 0..{system.cfg.num_devices - 1}")
        self.k = k
        self.cfg = system.cfg
        self.extractor = system.extractor.eval() if backbone else None
        self.compressor = system.compressors.devices[k].eval()
        self.snr_db = float(self.cfg.snr_db[k] if snr_db is None else snr_db)
        self.link = system.device_link(k).eval()  # stateless: the SNR goes into each call
        self.offer_every = int(offer_every)
        self.noise = torch.Generator().manual_seed(seed * 1009 + k)  # this device's channel-noise draws
        self._gain: tuple[int, torch.Tensor] | None = None  # (coherence block, its fading gain [1, 1])
        # the frozen source feature standardisation of this device (random-init backbones only)
        self.norm = bool(system.normalizer.enabled)
        self.mean = system.normalizer.mean[k].detach().clone()
        self.std = system.normalizer.std[k].detach().clone()
        state = device_state(system, k)
        if system_id is not None and base is None:
            base = base_digest(system)
        # bound to its deployment (system id, base checkpoint) when given one; persists what it accepted
        shapes = {n: tuple(t.shape) for n, t in state.items()}
        a_in, a0 = self.cfg.feature_dim, self.cfg.a_out
        # a version's compressor may have another a_out (a round's larger CR: its bundle's signed meta names it)
        self.vm = VersionManager(device_party(k), key, shapes, rejects,
                                 initial_state=state, on_activate=self._load, system=system_id,
                                 base=base if system_id is not None else None, state_path=state_path,
                                 shapes_for=lambda meta: compressor_shapes(shapes, meta_a_out(meta, a0, max(a0, a_in))),
                                 max_shapes=compressor_shapes(shapes, max(a0, a_in)))
        self.frames = 0
        self.offers = 0
        self.last_frame: int | None = None
        self.stages = StageTimes(DEVICE_STAGES)  # where a frame's time goes on this device

    def set_snr(self, snr_db: float) -> None:
        """This device's link SNR (dB) from the next frame on: a scenario's fade (device/plan.py)."""
        self.snr_db = float(snr_db)
        if hasattr(self.link, "set_snr"):  # a link block that holds its SNR (else it is passed per call)
            self.link.set_snr([self.snr_db])

    def _load(self, version: int, state: dict) -> None:
        w = state["compressor.linear.weight"]
        if tuple(w.shape) != tuple(self.compressor.linear.weight.shape):  # another CR: a new compressor's shape
            from ..models.compressor import Compressor

            self.compressor = Compressor(w.shape[1], w.shape[0], self.compressor.bounded).eval()
        self.compressor.load_state_dict({n[len("compressor."):]: t for n, t in state.items()
                                         if n.startswith("compressor.")})
        if self.norm:
            self.mean, self.std = state["normalizer.mean"].float(), state["normalizer.std"].float()

    @torch.inference_mode()
    def encode_view(self, view: torch.Tensor, frame: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """uint8 [3, v, v] view -> (f [a_in], z_hat [a_out]) with the active compressor."""
        t = time.perf_counter()
        f = self.extractor(preprocess(view.unsqueeze(0)))[0]  # [a_in]
        self.stages.add("backbone", time.perf_counter() - t)
        return f, self.encode_feature(f, frame)

    def block_gains(self, frame: int | None) -> torch.Tensor | None:
        """The fading gain ``[1, 1]`` of this device's link for ``frame``: held over ``coherence``
        consecutive frame ids (block ``frame // coherence``), drawn afresh from the device's noise
        generator when the block changes. None for an AWGN link or without a frame id (then the
        link draws a gain per call: one frame)."""
        model = getattr(self.link, "model", None)
        if model is None or model.is_awgn or frame is None:
            return None
        block = int(frame) // int(model.coherence)
        if self._gain is None or self._gain[0] != block:
            self._gain = (block, draw_gains(model, (1,), 1, self.noise))
        return self._gain[1]

    @torch.inference_mode()
    def encode_feature(self, f: torch.Tensor, frame: int | None = None) -> torch.Tensor:
        """Backbone feature f [a_in] -> channel output z_hat [a_out] (active compressor, own link;
        a fading link's gain held over its coherence block of ``frame``)."""
        t = time.perf_counter()
        f = f.float().unsqueeze(0)
        fn = (f - self.mean) / self.std if self.norm else f
        z = self.compressor(fn)  # [1, a_out], unit power (tanh-bounded for digital)
        g = self.block_gains(frame)
        kw = {} if g is None else {"gains": g}
        z_hat = self.link(z.unsqueeze(1), snr_db=self.snr_db, generator=self.noise, **kw)[0, 0]  # link expects [B, 1, a]
        self.stages.add("compressor", time.perf_counter() - t)
        return z_hat

    def link_pilots(self, frame: int | None) -> torch.Tensor | None:
        """The link's received pilots of this frame (``cfg.pilots`` of them, equalised with the
        frame's gain; :mod:`edge_emulator.channels.pilots`): how the server estimates the link's
        SNR, analog or digital."""
        return received_pilots(int(self.cfg.pilots), self.snr_db, self.noise, self.block_gains(frame))

    def process(self, frame: int, view: torch.Tensor, label: int | None = None,
                t_capture: float | None = None) -> tuple[bytes, bytes | None]:
        """One frame from the camera's view: (features envelope, offer envelope or None)."""
        t_capture = time.time() if t_capture is None else t_capture
        self.vm.advance(frame)  # switch exactly at the commit's frame
        f, z_hat = self.encode_view(view, frame)
        return self._envelopes(frame, f, z_hat, label, t_capture)

    def process_features(self, frame: int, f: torch.Tensor, label: int | None = None,
                         t_capture: float | None = None) -> tuple[bytes, bytes | None]:
        """One frame from its cached backbone feature f [a_in] (a replay device)."""
        t_capture = time.time() if t_capture is None else t_capture
        self.vm.advance(frame)
        return self._envelopes(frame, f, self.encode_feature(f, frame), label, t_capture)

    def _envelopes(self, frame: int, f: torch.Tensor, z_hat: torch.Tensor, label: int | None,
                   t_capture: float) -> tuple[bytes, bytes | None]:
        version = self.vm.active
        pilots = self.link_pilots(frame)
        extra = {} if pilots is None else {"pilots": pilots.numpy()}
        feat = encode("features", frame=int(frame), device=self.k, version=version, t_capture=t_capture,
                      t_send=time.time(), z=z_hat.float().contiguous().numpy(),
                      label=None if label is None else int(label), **extra)
        offer = None
        if self.offer_every > 0 and frame % self.offer_every == 0:
            offer = encode("offer", frame=int(frame), device=self.k, version=version,
                           f=f.half().contiguous().numpy(), t=time.time())
            self.offers += 1
        self.frames += 1
        self.last_frame = frame
        return feat, offer

    def status(self) -> dict[str, Any]:
        s = self.vm.status()
        s.update(frame=self.last_frame, counters={"frames": self.frames, "offers": self.offers})
        s["info"] = {"snr_db": self.snr_db, "channel": self.cfg.channel}
        return s

"""M independent copies of the trainable heads (E_CCE^1..K and D), trained in one pass.

On cached backbone features a model is tiny (K linear compressors and a two-layer decoder), so a
CPU spends its time in per-operation overhead, not arithmetic. Stacking M models along a leading
dimension runs one batched matrix product where M small ones ran, and trains several seeds or
grid candidates of one task for the cost of about one.

Nothing couples the models: each has its own parameters, its own batches (its own seeded index
streams), its own channel noise (its own ``torch.Generator``), and its own losses (the losses take
a leading ``M`` and return one value per model; the optimiser step is elementwise, and the summed
loss has per-model gradients). Training M models stacked therefore equals training them one by
one (``tests/test_adapt_engine.py`` checks it to 1e-5).

The forward pass is the system's own (``EdgeInferenceSystem.forward_features``, eqs. 2-4):
standardisation (if enabled) -> ReLU -> Linear per device -> unit power [-> tanh] -> link -> D.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from ..channels.awgn import snr_db_to_noise_var
from ..channels.digital import surrogate_link
from ..models import EdgeInferenceSystem
from ..models.compressor import normalize_power
from ..models.view_dropout import ViewDropout


class StackedLinear(nn.Module):
    """``G`` independent ``nn.Linear(a, b)``: ``x [G, n, a] -> [G, n, b]`` (one ``baddbmm``)."""

    def __init__(self, weight: Tensor, bias: Tensor) -> None:
        super().__init__()
        self.weight = nn.Parameter(weight.detach().clone())  # [G, a, b] (nn.Linear's weight transposed)
        self.bias = nn.Parameter(bias.detach().clone())  # [G, b]

    @classmethod
    def from_linears(cls, linears: Sequence[nn.Linear]) -> "StackedLinear":
        return cls(torch.stack([lin.weight.detach().t() for lin in linears]),
                   torch.stack([lin.bias.detach() for lin in linears]))

    @torch.no_grad()
    def write_back(self, g: int, linear: nn.Linear) -> None:
        linear.weight.copy_(self.weight[g].t())
        linear.bias.copy_(self.bias[g])

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias.unsqueeze(1), x, self.weight)


class StackedMLP(nn.Module):
    """M independent MLPs with ReLU (and dropout) between layers, e.g. M DANN domain discriminators.

    ``sizes = [d, h, h, 1]`` is ``Linear(d, h) - ReLU - Dropout - Linear(h, h) - ReLU - Dropout -
    Linear(h, 1)``, the layout of :class:`edge_emulator.losses.DomainDiscriminator`, initialised
    as ``nn.Linear`` is. ``forward(x [M, n, d]) -> [M, n, sizes[-1]]``.
    """

    def __init__(self, num_models: int, sizes: Sequence[int], dropout: float = 0.5) -> None:
        super().__init__()
        layers = []
        for a, b in zip(sizes[:-1], sizes[1:]):
            lins = [nn.Linear(a, b) for _ in range(num_models)]
            layers.append(StackedLinear.from_linears(lins))
        self.layers = nn.ModuleList(layers)
        self.dropout = float(dropout)

    def forward(self, x: Tensor) -> Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i + 1 < len(self.layers):
                x = torch.nn.functional.dropout(torch.relu(x), self.dropout, self.training)
        return x


class StackedHeads(nn.Module):
    """The compressors and decoders of ``M`` systems of one configuration, stacked.

    ``StackedHeads(systems)`` copies their (seeded) initial weights; :meth:`write_back` copies
    the trained weights into them again. The feature standardisation (frozen, fitted on each
    model's own source split) is carried along, not trained.
    """

    def __init__(self, systems: Sequence[EdgeInferenceSystem]) -> None:
        super().__init__()
        if not systems:
            raise ValueError("StackedHeads needs at least one system")
        cfg = systems[0].cfg
        for s in systems[1:]:
            if (s.cfg.num_devices, s.cfg.feature_dim, s.cfg.a_out, s.cfg.num_classes, s.cfg.channel,
                    s.cfg.hidden) != (cfg.num_devices, cfg.feature_dim, cfg.a_out, cfg.num_classes, cfg.channel,
                                      cfg.hidden):
                raise ValueError("stacked systems must share one architecture and channel kind")
        rates = {float(s.cfg.view_dropout) for s in systems}
        if len(rates) > 1:
            raise ValueError(f"stacked systems must share one view-dropout rate, got {sorted(rates)}")
        self.view_dropout = ViewDropout(rates.pop())  # training only: models/view_dropout.py
        self.num_models, self.k, self.a_out = len(systems), cfg.num_devices, cfg.a_out
        self.digital, self.bits, self.r = cfg.channel == "digital", int(cfg.bits), int(cfg.rsin_r)
        self.compress = StackedLinear.from_linears([c.linear for s in systems for c in s.compressors.devices])
        self.hidden = StackedLinear.from_linears([s.decoder.net[0] for s in systems])
        self.out = StackedLinear.from_linears([s.decoder.net[2] for s in systems])
        norm = [s.normalizer for s in systems]
        self.norm_enabled = bool(norm[0].enabled)
        self.register_buffer("f_mean", torch.stack([n.mean for n in norm]))  # [M, K, a_in]
        self.register_buffer("f_std", torch.stack([n.std for n in norm]))

    @torch.no_grad()
    def write_back(self, systems: Sequence[EdgeInferenceSystem]) -> None:
        for m, s in enumerate(systems):
            for k, c in enumerate(s.compressors.devices):
                self.compress.write_back(m * self.k + k, c.linear)
            self.hidden.write_back(m, s.decoder.net[0])
            self.out.write_back(m, s.decoder.net[2])

    def prepare(self, f: Tensor) -> Tensor:
        """What the compressors' ReLU sees, computed once for a whole cached set when it does not
        depend on the model (no per-model standardisation): ReLU(f) of eq. 2."""
        return f if self.norm_enabled else torch.relu(f)

    def encode(self, h: Tensor, prepared: bool = False) -> Tensor:
        """Device-major features ``h [M, K, n, a_in]`` -> channel inputs ``z [M, n, K, a_out]`` (eq. 2).

        Device-major because that is the layout of the compressors' batched product (one
        ``[n, a_in] x [a_in, a_out]`` per model and device): the engine gathers its batches into
        it directly. ``prepared``: ``h`` already went through :meth:`prepare`."""
        m, k, n, a = h.shape
        if self.norm_enabled:
            h = (h - self.f_mean.unsqueeze(2)) / self.f_std.unsqueeze(2)
        if not (prepared and not self.norm_enabled):
            h = torch.relu(h)
        z = self.compress(h.reshape(m * k, n, a)).view(m, k, n, self.a_out).transpose(1, 2)
        z = normalize_power(z)
        return torch.tanh(z) if self.digital else z

    def link(self, z: Tensor, noise_var: Tensor, generators: Sequence[torch.Generator]) -> Tensor:
        """The training link of each model: AWGN (eq. 3) or the digital surrogate (eqs. 23-24).

        ``noise_var [K]`` (the links' noise power, shared by the M models); model m's noise comes
        from ``generators[m]``. Over a fading link (``self.channel_block``, the systems' fading block
        that adapt.methods sets when ``cfg.fading`` / ``cfg.csi`` ask for one) model m's gains and
        noise come from ``generators[m]`` too (channels/fading.py, stacked models), the digital link
        through its surrogate with the post-equalisation noise power.
        """
        block = getattr(self, "channel_block", None)
        if block is not None:
            snr_db = -10.0 * torch.log10(noise_var.double().cpu())  # [K] dB, shared by the M models
            gens = list(generators)
            return block.surrogate(z, snr_db, gens) if self.digital else block(z, snr_db, gens)
        std = noise_var.to(z.dtype).sqrt().view(1, 1, -1, 1)
        noise = torch.stack([torch.randn(z.shape[1:], generator=g, dtype=z.dtype) for g in generators]).to(z.device)
        noise = std * noise
        return surrogate_link(z, noise, self.bits, self.r) if self.digital else z + noise

    def decode(self, z_hat: Tensor) -> Tensor:
        """``[M, B, K, a_out]`` -> logits ``[M, B, C]`` (eq. 4)."""
        return self.out(torch.relu(self.hidden(z_hat.flatten(2))))

    def forward(self, h: Tensor, noise_var: Tensor, generators: Sequence[torch.Generator],
                prepared: bool = False) -> tuple[Tensor, Tensor]:
        """Device-major features ``h [M, K, n, a_in]`` -> (logits ``[M, n, C]``, received ``z_hat [M, n, K, a_out]``)."""
        z_hat = self.link(self.encode(h, prepared), noise_var, generators)
        if self.view_dropout.training and self.view_dropout.p > 0:  # model m's draws: generators[m], after its noise
            z_hat = torch.stack([self.view_dropout(z, g) for z, g in zip(z_hat, generators)])
        return self.decode(z_hat), z_hat


def noise_power(snr_db: Sequence[float]) -> Tensor:
    """``[K]`` noise power of unit-power links at ``snr_db`` (float32)."""
    return snr_db_to_noise_var(torch.as_tensor([float(s) for s in snr_db], dtype=torch.float64)).float()

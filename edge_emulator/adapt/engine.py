"""The one training loop of every method: M stacked models, labeled source + unlabeled target.

Algorithms 1 and 2 of the paper: every step takes ``n_b`` labeled source samples and ``n_b``
unlabeled target samples per model ("get (x^S, y^S)_{i=1}^{n_b}, (x^T)_{j=1}^{n_b}"), runs them
through the system in one forward pass, and takes one SGD step on the method's loss. An epoch is
``steps_per_epoch`` steps:

* ``"source"``: one pass over the labeled source split (``n_s // n_b``; the paper, Table II);
* ``"max"``: ``max(n_s, n_t) // n_b`` (the DSAN reference: the longer domain sets the epoch).

Each model has its own index streams (endless shuffled passes, seeded from its seed), its own
channel noise, its own learning-rate annealing ``eta_0 / (1 + 10 e / E)^0.75`` per epoch, and,
where asked, its own gradient-norm clip. Source and target batches come from cached backbone
features ``[N, K, a_in]``, or, with ``--finetune-backbone``, from the images through the backbone
(then ``M = 1`` and the backbone trains at ``lr_backbone``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, NamedTuple, Sequence

import torch
from torch import Tensor, nn

from ..training.schedules import annealed_lr
from .data import UnlabeledSet
from .stacked import StackedHeads, noise_power

STEPS_PER_EPOCH = ("source", "max")


@dataclass(frozen=True)
class Schedule:
    """How long and how fast: E epochs of ``steps(n_s, n_t)`` SGD steps on batches of ``batch_size``."""

    epochs: int
    batch_size: int = 16
    steps_per_epoch: str = "source"
    lr: float = 1e-2
    lr_backbone: float = 1e-3
    momentum: float = 0.9
    weight_decay: float = 5e-4

    def steps(self, n_s: int, n_t: int) -> int:
        n = n_s if self.steps_per_epoch == "source" else max(n_s, n_t)
        return max(1, n // self.batch_size)


class Step(NamedTuple):
    """What a loss sees at one step (each tensor has the leading model dimension M)."""

    epoch: int  # 0-based
    logits_s: Tensor  # [M, B, C]
    logits_t: Tensor  # [M, B, C]
    z_s: Tensor  # [M, B, K, a_out] received source features
    z_t: Tensor
    y_s: Tensor  # [M, B]
    x_t: Tensor  # [M, K, B, a_in] target features, device-major (what a teacher sees: StackedHeads' layout)
    idx_t: Tensor | None = None  # [M, B] the target batch's indices into the target set


# loss(step) -> (per-model loss [M], {name: per-model detached value [M]})
LossFn = Callable[[Step], tuple[Tensor, dict[str, Tensor]]]


class IndexStream:
    """Endless shuffled passes over ``pool`` (a 1-D index tensor), drawn from a seeded generator."""

    def __init__(self, pool: Tensor, seed: int) -> None:
        self.pool = pool
        self.gen = torch.Generator().manual_seed(int(seed))
        self.buf = pool[:0]

    def take(self, count: int) -> Tensor:
        parts, have = [self.buf], self.buf.numel()
        while have < count:
            perm = self.pool[torch.randperm(self.pool.numel(), generator=self.gen)]
            parts.append(perm)
            have += perm.numel()
        allidx = torch.cat(parts)
        self.buf = allidx[count:]
        return allidx[:count]


class FeaturePool:
    """The cached source and target features of one training, device-major and gathered in one go.

    The compressors' batched product wants model m's batch for device k as one contiguous
    ``[2B, a_in]`` block (source rows, then target rows). The pool holds both sets as
    ``[K * (n_s + n_t), a_in]`` (device k's rows at ``k * (n_s + n_t)``), so a step's whole input
    ``[M, K, 2B, a_in]`` is one ``index_select``: no per-set gather, no concatenation, no transpose.
    """

    def __init__(self, src_x: Tensor, tgt_x: Tensor, device: str = "cpu") -> None:
        self.n_s, self.k = int(src_x.shape[0]), int(src_x.shape[1])
        both = torch.cat([src_x, tgt_x], 0).transpose(0, 1).contiguous()  # [K, N, a_in]
        self.n = int(both.shape[1])
        self.flat = both.view(self.k * self.n, -1).to(device)
        self.offsets = (torch.arange(self.k) * self.n).view(1, 1, self.k, 1).to(device)

    def rows(self, idx_s: Tensor, idx_t: Tensor) -> Tensor:
        """Row indices ``[steps, M, K, 2B]`` of the batches ``idx_s, idx_t [steps, M, B]``."""
        idx = torch.cat([idx_s, idx_t + self.n_s], -1).to(self.flat.device)
        return self.offsets + idx.unsqueeze(2)

    def take(self, rows: Tensor) -> Tensor:
        """``rows [M, K, 2B]`` -> features ``[M, K, 2B, a_in]``."""
        return self.flat.index_select(0, rows.reshape(-1)).view(*rows.shape, -1)


def _per_model_clip(params: Sequence[Tensor], m: int, max_norm: float) -> Tensor:
    """Clip each model's gradient norm (over all its parameters) to ``max_norm``; returns the norms [M].

    Stacked parameters are model-major (leading dim M or M*K), so ``grad.view(M, -1)`` is model m's
    part; the coefficient is ``torch.nn.utils.clip_grad_norm_``'s: min(1, max_norm / (norm + 1e-6)).
    """
    grads = [p.grad.view(m, -1) for p in params if p.grad is not None]
    norms = torch.sqrt(sum(g.pow(2).sum(1) for g in grads))
    coef = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(coef.unsqueeze(1))
    return norms


def train_stacked(heads: StackedHeads, source, target: UnlabeledSet, *, pools: Sequence[Tensor], seeds: Sequence[int],
                  snr_db: Sequence[float], schedule: Schedule, loss_fn: LossFn, extra: nn.Module | None = None,
                  grad_clip: float | None = None, stage: str = "", device: str = "cpu",
                  extractor: nn.Module | None = None,
                  on_epoch: Callable[[int, list[dict]], None] | None = None) -> list[list[dict]]:
    """Train the M models of ``heads``; returns one per-epoch history per model.

    ``pools[m]``: model m's labeled source indices (its train split) into ``source``; ``seeds[m]``
    seeds its batches and noise. ``extra``: stacked modules trained with the heads (DANN's
    discriminators). ``snr_db``: the links' SNR during this training (K values).
    """
    m = heads.num_models
    if len(pools) != m or len(seeds) != m:
        raise ValueError(f"need one source pool and one seed per model ({m}), got {len(pools)} and {len(seeds)}")
    if extractor is not None and m != 1:
        raise ValueError("training the backbone end to end stacks one model only")
    heads.to(device)
    params = list(heads.parameters()) + (list(extra.to(device).parameters()) if extra is not None else [])
    groups = [{"params": params, "lr": schedule.lr}]
    if extractor is not None:
        groups.append({"params": list(extractor.parameters()), "lr": schedule.lr_backbone})
    opt = torch.optim.SGD(groups, lr=schedule.lr, momentum=schedule.momentum, weight_decay=schedule.weight_decay,
                          fused=device == "cpu" or None)  # the fused kernel: same update, half the optimiser time
    base_lrs = [g["lr"] for g in groups]
    nv = noise_power(snr_db).to(device)
    bs = schedule.batch_size
    n_s = int(min(len(p) for p in pools))
    steps = schedule.steps(n_s, len(target))
    src_streams = [IndexStream(p, s) for p, s in zip(pools, seeds)]
    tgt_streams = [IndexStream(torch.arange(len(target)), s + 7919) for s in seeds]
    noise_gens = [torch.Generator().manual_seed(int(s) + 104729) for s in seeds]
    histories: list[list[dict]] = [[] for _ in range(m)]
    pool = FeaturePool(heads.prepare(source.x), heads.prepare(target.x), device) if extractor is None else None
    for e in range(schedule.epochs):
        for g, b in zip(opt.param_groups, base_lrs):
            g["lr"] = annealed_lr(b, e, schedule.epochs)
        heads.train()
        if extra is not None:
            extra.train()
        if extractor is not None:
            extractor.train()
        t0 = time.perf_counter()
        idx_s = torch.stack([st.take(steps * bs).view(steps, bs) for st in src_streams], 1)  # [steps, M, B]
        idx_t = torch.stack([st.take(steps * bs).view(steps, bs) for st in tgt_streams], 1)
        rows_all = pool.rows(idx_s, idx_t) if pool is not None else None
        ys = source.y[idx_s].to(device)
        sums: dict[str, Tensor] = {}
        correct = torch.zeros(m, dtype=torch.long)
        for t in range(steps):
            y_s = ys[t]
            if pool is not None:
                h = pool.take(rows_all[t])
            else:
                x_s = _extract(extractor, source.batch(idx_s[t, 0])[0].to(device))
                x_t = _extract(extractor, target.batch(idx_t[t, 0]).to(device))
                h = torch.cat([x_s, x_t], 1).transpose(1, 2)
            logits, z_hat = heads(h, nv, noise_gens, prepared=extractor is None)
            step = Step(e, logits[:, :bs], logits[:, bs:], z_hat[:, :bs], z_hat[:, bs:], y_s, h[:, :, bs:], idx_t[t])
            loss, parts = loss_fn(step)
            opt.zero_grad(set_to_none=True)
            loss.sum().backward()
            if grad_clip is not None:
                parts = {**parts, "grad_norm": _per_model_clip(params, m, grad_clip)}
            opt.step()
            with torch.no_grad():
                parts = {**parts, "loss": loss.detach()}
                for k, v in parts.items():
                    sums[k] = sums[k] + v.detach() if k in sums else v.detach().clone()
                correct += (step.logits_s.argmax(-1) == y_s).sum(1).cpu()
        secs = time.perf_counter() - t0
        rows = []
        for i in range(m):
            row = {"stage": stage, "epoch": e + 1}
            row.update({k: float(v[i]) / steps for k, v in sums.items()})
            row.update({"train_accuracy": int(correct[i]) / (steps * bs), "lr_head": opt.param_groups[0]["lr"],
                        "seconds": secs / m})
            histories[i].append(row)
            rows.append(row)
        if on_epoch:
            on_epoch(e + 1, rows)
    heads.eval()
    return histories


def _extract(extractor: nn.Module, views: Tensor) -> Tensor:
    """Views ``[B, K, 3, h, w]`` -> features ``[1, B, K, a_in]`` through the (trained) backbone."""
    from ..models.extractor import preprocess

    b, k = views.shape[:2]
    x = preprocess(views.flatten(0, 1)) if views.dtype == torch.uint8 else views.flatten(0, 1)
    return extractor(x).view(1, b, k, -1)


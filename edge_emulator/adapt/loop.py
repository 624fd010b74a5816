"""The joint source + target training loop shared by DANN, DASEIN step 1 and DASEIN step 2.

One epoch is one shuffled pass over the labeled source train split in batches of
``batch_size``; every source batch is paired with ``batch_size`` unlabeled target samples
drawn from an endless shuffled stream (Algorithms 1 and 2: "get (x^S, y^S)_{i=1}^{n_b},
(x^T)_{j=1}^{n_b}"). Source and target go through the system in one forward pass (one call
of each block for the 2 n_b samples: the per-sample power normalisation and the per-sample
channel noise make this identical to two passes, at half the Python overhead). The learning
rate is annealed per epoch (``schedules.apply_annealing``).
"""

from __future__ import annotations

import time
from typing import Callable

import torch
from torch import nn

from ..training.loop import batch_indices, forward, infinite_indices, make_optimizer, set_train_mode
from ..training.schedules import apply_annealing
from .config import AdaptConfig
from .data import UnlabeledSet

# loss_fn(epoch, logits_s, logits_t, z_s, z_t, y_s, x_t) -> (loss, {name: detached scalar})
LossFn = Callable[..., tuple[torch.Tensor, dict[str, torch.Tensor]]]


def joint_loop(system: nn.Module, source, target: UnlabeledSet, cfg: AdaptConfig, epochs: int, loss_fn: LossFn, *,
               extra_modules: list[nn.Module] | None = None, seed_offset: int = 0, stage: str = "",
               on_epoch: Callable[[int, dict], None] | None = None,
               evaluate: Callable[[nn.Module], dict] | None = None,
               grad_clip: float | None = None) -> list[dict]:
    """Train ``system`` (+ ``extra_modules``, e.g. a domain discriminator) on ``loss_fn``; per-epoch rows.

    ``grad_clip``: clip the global gradient norm of the trained parameters to this value (None: no
    clipping). Step 2 uses it: see ``AdaptConfig.grad_clip_s2``.
    """
    seed = cfg.seed + seed_offset
    gen_s = torch.Generator().manual_seed(seed)
    gen_t = torch.Generator().manual_seed(seed + 7919)
    torch.manual_seed(seed)  # channel noise draws
    dev = cfg.device
    system.to(dev)
    extra_modules = [m.to(dev) for m in (extra_modules or [])]
    opt, base_lrs = make_optimizer(system, cfg, extra_modules, fused=True)
    params = [p for g in opt.param_groups for p in g["params"]]
    bs = cfg.batch_size
    tgt_stream = infinite_indices(len(target), bs, gen_t)
    history = []
    for e in range(epochs):
        apply_annealing(opt, base_lrs, e, epochs)
        set_train_mode(system, cfg)
        for m in extra_modules:
            m.train()
        t0 = time.perf_counter()
        sums: dict[str, torch.Tensor] = {}
        correct = torch.zeros((), dtype=torch.long)
        seen = steps = 0
        for idx in batch_indices(len(source), bs, gen_s):
            x_s, y_s = source.batch(idx)
            x_t = target.batch(next(tgt_stream))
            x_s, y_s, x_t = x_s.to(dev), y_s.to(dev), x_t.to(dev)
            ns = x_s.shape[0]
            logits, z_hat = forward(system, torch.cat([x_s, x_t]), return_received=True)
            loss, parts = loss_fn(e, logits[:ns], logits[ns:], z_hat[:ns], z_hat[ns:], y_s, x_t)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if grad_clip is not None:
                gn = torch.nn.utils.clip_grad_norm_(params, grad_clip)
                sums["grad_norm"] = sums["grad_norm"] + gn.detach() if "grad_norm" in sums else gn.detach().clone()
            opt.step()
            with torch.no_grad():
                for k, v in parts.items():
                    sums[k] = sums[k] + v if k in sums else v.clone()
                sums["loss"] = sums["loss"] + loss.detach() if "loss" in sums else loss.detach().clone()
                correct += (logits[:ns].argmax(1) == y_s).sum().cpu()
            seen += ns
            steps += 1
        row = {"stage": stage, "epoch": e + 1}
        row.update({k: float(v) / max(steps, 1) for k, v in sums.items()})
        row.update({"train_accuracy": int(correct) / max(seen, 1), "lr_head": opt.param_groups[0]["lr"],
                    "seconds": time.perf_counter() - t0})
        if evaluate is not None and cfg.eval_every and ((e + 1) % cfg.eval_every == 0 or e + 1 == epochs):
            row.update(evaluate(system))  # reporting only: nothing reads it back
        history.append(row)
        if on_epoch:
            on_epoch(e + 1, row)
    system.eval()
    return history

"""Supervised training of the system on the labeled source domain (paper eq. 8, Table II).

L_CE = -sum_c y_oh,c log p_hat_c, SGD (momentum 0.9, weight decay 5e-4), batch 16, E = 100,
eta = eta_0 / (1 + 10 e/E)^0.75 with eta_0 = 1e-3 (backbone) and 1e-2 (E_CCE, D). The channel
noise is part of the forward pass, so the system learns at its link SNR (the R_sin surrogate
stands in for the modem on the digital link).
"""

from __future__ import annotations

import time
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from ..config import TrainConfig
from .loop import accuracy, batch_indices, forward, make_optimizer, set_train_mode
from .schedules import apply_annealing


def train_source(system: nn.Module, train, cfg: TrainConfig, val=None,
                 on_epoch: Callable[[int, dict], None] | None = None) -> list[dict]:
    """Train on (train.x | views, train.y); returns the per-epoch history."""
    cfg.validate()
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)  # channel noise and dropout draws
    if train.kind == "features":
        system.normalizer.fit(train.x)  # source statistics only (a no-op unless enabled)
    system.to(cfg.device)
    opt, base_lrs = make_optimizer(system, cfg)
    history = []
    for e in range(cfg.epochs):
        apply_annealing(opt, base_lrs, e, cfg.epochs)
        set_train_mode(system, cfg)
        t0, total, correct, seen = time.perf_counter(), 0.0, 0, 0
        for idx in batch_indices(len(train), cfg.batch_size, gen):
            x, y = train.batch(idx)
            x, y = x.to(cfg.device), y.to(cfg.device)
            logits = forward(system, x)
            loss = F.cross_entropy(logits, y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(y)
            correct += int((logits.argmax(1) == y).sum())
            seen += len(y)
        row = {"epoch": e + 1, "loss": total / max(seen, 1), "train_accuracy": correct / max(seen, 1),
               "lr_head": opt.param_groups[0]["lr"], "seconds": time.perf_counter() - t0}
        if val is not None and len(val):
            row["val_accuracy"] = accuracy(system, val, device=cfg.device)
        history.append(row)
        if on_epoch:
            on_epoch(e + 1, row)
    system.eval()
    return history

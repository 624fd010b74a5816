"""Pieces shared by every training loop: batching, optimiser groups, forward on either data kind."""

from __future__ import annotations

from typing import Iterator

import torch
from torch import nn

from ..config import TrainConfig


def batch_indices(n: int, batch_size: int, generator: torch.Generator, drop_last: bool = True) -> Iterator[torch.Tensor]:
    """A shuffled pass over range(n) (one epoch); the last short batch is dropped when asked."""
    perm = torch.randperm(n, generator=generator)
    stop = (n // batch_size) * batch_size if drop_last and n >= batch_size else n
    for i in range(0, stop, batch_size):
        yield perm[i : i + batch_size]


def infinite_indices(n: int, batch_size: int, generator: torch.Generator) -> Iterator[torch.Tensor]:
    """Endless shuffled batches (the unlabeled target stream of the adaptation loops)."""
    while True:
        yield from batch_indices(n, min(batch_size, n), generator, drop_last=True)


def forward(system: nn.Module, x: torch.Tensor, return_received: bool = False,
            generator: torch.Generator | None = None, snr_db=None):
    """Logits from features [B, K, a_in] or from views [B, K, 3, h, w] over links at ``snr_db``
    (None: ``system.cfg.snr_db``, the SNR the system is trained at); noise from ``generator``."""
    snr = system.cfg.snr_db if snr_db is None else snr_db
    if x.dim() == 3:
        return system.forward_features(x, return_received, generator, snr_db=snr)
    return system(x, return_received, generator, snr_db=snr)


def make_optimizer(system: nn.Module, cfg: TrainConfig, extra: list[nn.Module] | None = None,
                   fused: bool = False) -> tuple[torch.optim.Optimizer, list[float]]:
    """SGD with the paper's two learning rates (Table II): 1e-3 backbone, 1e-2 E_CCE and D.

    ``fused=True`` uses torch's fused SGD kernel (same update, about half the optimiser time on
    a CPU; the adaptation loops use it).
    """
    groups = [{"params": list(system.compressors.parameters()) + list(system.decoder.parameters()), "lr": cfg.lr_head}]
    for m in extra or []:
        groups[0]["params"] += list(m.parameters())
    if cfg.finetune_backbone and system.extractor is not None:
        groups.append({"params": list(system.extractor.parameters()), "lr": cfg.lr_backbone})
    opt = torch.optim.SGD(groups, lr=cfg.lr_head, momentum=cfg.momentum, weight_decay=cfg.weight_decay,
                          **({"fused": True} if fused else {}))
    return opt, [g["lr"] for g in groups]


def set_train_mode(system: nn.Module, cfg: TrainConfig) -> None:
    system.train()
    if system.extractor is not None and not cfg.finetune_backbone:
        system.extractor.eval()  # a frozen backbone keeps its BatchNorm statistics
        for p in system.extractor.parameters():
            p.requires_grad_(False)


@torch.no_grad()
def predict(system: nn.Module, data, batch_size: int = 256, device: str = "cpu",
            generator: torch.Generator | None = None, snr_db=None) -> tuple[torch.Tensor, torch.Tensor]:
    """(logits [N, C], labels [N]) for a whole FeatureSet / ViewSet, in eval mode (real modem).

    ``generator``: the channel noise (a CPU ``torch.Generator``; default the global RNG);
    ``snr_db``: the links' SNR (None: ``system.cfg.snr_db``, the SNR it is trained at).
    """
    was_training = system.training
    system.eval()
    outs, ys = [], []
    n = len(data)
    for i in range(0, n, batch_size):
        idx = torch.arange(i, min(n, i + batch_size))
        x, y = data.batch(idx)
        outs.append(forward(system, x.to(device), generator=generator, snr_db=snr_db).cpu())
        ys.append(y)
    system.train(was_training)
    return torch.cat(outs), torch.cat(ys)


def accuracy(system: nn.Module, data, batch_size: int = 256, device: str = "cpu", snr_db=None) -> float:
    """Accuracy at ``snr_db`` (None: the SNR the system is trained at), global-RNG noise."""
    logits, y = predict(system, data, batch_size, device, snr_db=snr_db)
    return float((logits.argmax(1) == y).float().mean())

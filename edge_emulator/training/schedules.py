"""Training schedules of DASEIN: the UDA warm-up ``delta`` (eq. of L_1) and LR annealing.

* ``delta(e) = 2 / (1 + exp(-10 e / E)) - 1`` (Section III-C1), from 0 at ``e = 0`` to
  ``tanh(5) ~ 0.9999`` at ``e = E``;
* ``eta(e) = eta0 / (1 + 10 e / E)^0.75`` (Section IV-A3, the annealing of Ganin & Lempitsky /
  DSAN), from ``eta0`` to ``eta0 / 11^0.75`` at ``e = E``.

``e`` may be fractional (e.g. ``epoch + batch / batches_per_epoch``) to anneal per iteration.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

from torch.optim import Optimizer

__all__ = ["warmup_delta", "annealed_lr", "apply_annealing"]


def _check(e: float, E: float) -> None:
    if not E > 0:
        raise ValueError(f"total epochs E must be > 0, got {E}")
    if e < 0:
        raise ValueError(f"epoch e must be >= 0, got {e}")


def warmup_delta(e: float, E: float) -> float:
    """``delta = 2 / (1 + exp(-10 e / E)) - 1``: the warm-up weight of the UDA loss in L_1."""
    _check(e, E)
    return 2.0 / (1.0 + math.exp(-10.0 * e / E)) - 1.0


def annealed_lr(eta0: float, e: float, E: float) -> float:
    """``eta = eta0 / (1 + 10 e / E)^0.75``."""
    _check(e, E)
    return eta0 / (1.0 + 10.0 * e / E) ** 0.75


def apply_annealing(
    optimizer: Optimizer, base_lrs: Optional[Sequence[float]], e: float, E: float
) -> list[float]:
    """Set every param group's ``lr`` to ``annealed_lr(base_lr, e, E)``; return the new lrs.

    ``base_lrs`` holds one ``eta0`` per param group (e.g. 1e-3 for E_SRE, 1e-2 for E_CCE and D).
    With ``None`` each group's ``initial_lr`` is used, recorded from its current ``lr`` on the
    first call (as ``torch.optim.lr_scheduler`` does).
    """
    groups = optimizer.param_groups
    if base_lrs is None:
        base = [g.setdefault("initial_lr", g["lr"]) for g in groups]
    else:
        base = [float(b) for b in base_lrs]
        if len(base) != len(groups):
            raise ValueError(f"base_lrs has {len(base)} entries but the optimizer has {len(groups)} param groups")
    lrs = [annealed_lr(b, e, E) for b in base]
    for g, lr in zip(groups, lrs):
        g["lr"] = lr
    return lrs

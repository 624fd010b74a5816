"""Label-free model selection: validators that score a trained candidate without any target label.

In a new place no target label exists, so ``--select`` trains every candidate of a grid and keeps
the one a validator scores best. Each validator reads the candidate's predictions on the
unlabeled target (at the deployment SNR) and, for ``dev`` and ``src-acc``, the labeled held-out
source split. Higher is better for every score returned here.

* ``im`` -- information maximisation (Shi & Sha, ICML 2012; the objective of SHOT, Liang et al.,
  ICML 2020; a validator in Musgrave et al., "Benchmarking Validation Methods for Unsupervised
  Domain Adaptation", 2021): ``H(mean_i p_i) - mean_i H(p_i)``, confident and diverse predictions.
* ``snd`` -- soft neighbourhood density (Saito et al., ICCV 2021): the mean entropy of the
  softmax (temperature 0.05) over each target sample's cosine similarities to the others, taken
  on the L2-normalised class probabilities; dense neighbourhoods score high.
* ``dev`` -- deep embedded validation (You et al., ICML 2019): the source validation loss
  weighted by the density ratio p_T(z) / p_S(z) from a domain classifier on the received
  features, with the control variate that reduces its variance; the score is ``-DEV``.
* ``src-acc`` -- accuracy on the held-out labeled source split (the classical baseline).

``choose(scores)`` returns the index of the best finite score (the first on ties).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

VALIDATORS = ("im", "snd", "dev", "src-acc")
#: ``--select auto``: information maximisation, chosen a priori (before any target accuracy was
#: seen) because it needs no source split, costs one pass, and penalises both uncertain and
#: collapsed predictions.
DEFAULT_VALIDATOR = "im"
NEEDS_SOURCE_VAL = ("dev", "src-acc")


def info_max(logits_t: Tensor) -> float:
    """``H(p_bar) - mean H(p_i)`` of the target predictions (nats)."""
    p = torch.softmax(logits_t.double(), 1)
    ent = -(p * torch.log(p.clamp_min(1e-12))).sum(1).mean()
    pbar = p.mean(0)
    div = -(pbar * torch.log(pbar.clamp_min(1e-12))).sum()
    return float(div - ent)


def soft_neighbourhood_density(logits_t: Tensor, temperature: float = 0.05, max_samples: int = 2000) -> float:
    """SND of Saito et al. (2021) on the target class probabilities (a deterministic subsample if large)."""
    p = torch.softmax(logits_t.double(), 1)
    if p.shape[0] > max_samples:
        idx = torch.linspace(0, p.shape[0] - 1, max_samples).round().long()
        p = p[idx]
    q = F.normalize(p, dim=1)
    s = q @ q.t()
    s.fill_diagonal_(-math.inf)
    a = torch.softmax(s / temperature, 1)
    return float(-(a * torch.log(a.clamp_min(1e-12))).sum(1).mean())


def domain_density_ratio(z_src: Tensor, z_tgt: Tensor, z_val: Tensor, steps: int = 200, seed: int = 0) -> Tensor:
    """``p_T(z) / p_S(z)`` at ``z_val`` from a logistic domain classifier (source = 0, target = 1).

    The classifier is fitted on standardised features of the source train split and the target;
    the ratio is ``(n_s / n_t) * P(t | z) / P(s | z)`` (You et al., 2019, Sec. 4).
    """
    g = torch.Generator().manual_seed(seed)
    mu, sd = z_src.mean(0), z_src.std(0).clamp_min(1e-6)
    xs, xt, xv = (z_src - mu) / sd, (z_tgt - mu) / sd, (z_val - mu) / sd
    x = torch.cat([xs, xt]).float()
    y = torch.cat([torch.zeros(len(xs)), torch.ones(len(xt))])
    w = (torch.randn(x.shape[1], generator=g) * 0.01).requires_grad_(True)
    b = torch.zeros((), requires_grad=True)
    opt = torch.optim.Adam([w, b], lr=0.05, weight_decay=1e-3)
    pos = len(xs) / max(len(xt), 1)  # balance the two domains
    for _ in range(steps):
        opt.zero_grad()
        loss = F.binary_cross_entropy_with_logits(x @ w + b, y, pos_weight=torch.tensor(pos))
        loss.backward()
        opt.step()
    with torch.no_grad():
        logit = xv.float() @ w + b
    return torch.exp(logit.clamp(-20, 20)).double()


def deep_embedded_validation(val_losses: Tensor, weights: Tensor) -> float:
    """DEV risk (You et al., 2019, Alg. 1): mean(w l) + eta mean(w) - eta, eta = -Cov(w l, w) / Var(w)."""
    w = weights.double()
    wl = w * val_losses.double()
    var = w.var(unbiased=True)
    eta = -((wl - wl.mean()) * (w - w.mean())).sum() / (len(w) - 1) / var if var > 0 else torch.zeros((), dtype=w.dtype)
    return float(wl.mean() + eta * w.mean() - eta)


def score(validator: str, *, logits_t: Tensor, z_t: Tensor | None = None, logits_val: Tensor | None = None,
          y_val: Tensor | None = None, z_val: Tensor | None = None, z_src: Tensor | None = None,
          seed: int = 0) -> float:
    """One validator's score of one candidate (higher is better); no target label anywhere."""
    if validator == "im":
        return info_max(logits_t)
    if validator == "snd":
        return soft_neighbourhood_density(logits_t)
    if validator not in VALIDATORS:
        raise ValueError(f"unknown validator {validator!r}; choose one of {', '.join(VALIDATORS)}")
    if logits_val is None or y_val is None or len(y_val) < 2:
        raise ValueError(f"validator {validator!r} needs a held-out labeled source split (--val-fraction > 0)")
    if validator == "src-acc":
        return float((logits_val.argmax(1) == y_val).double().mean())
    ratio = domain_density_ratio(z_src, z_t, z_val, seed=seed)
    losses = F.cross_entropy(logits_val.double(), y_val, reduction="none")
    return -deep_embedded_validation(losses, ratio)


def choose(scores: Sequence[float]) -> int:
    """Index of the highest finite score (the first on ties); 0 when none is finite."""
    best, best_i = -math.inf, 0
    for i, s in enumerate(scores):
        if s is not None and math.isfinite(s) and s > best:
            best, best_i = s, i
    return best_i


def parse_grid(text: str | None) -> dict[str, list]:
    """``"lambda_uda=0,0.1,0.5,1;epochs=30,100"`` -> ``{"lambda_uda": [0, 0.1, 0.5, 1], "epochs": [30, 100]}``."""
    from ..config import ConfigError

    grid: dict[str, list] = {}
    for part in (text or "").split(";"):
        part = part.strip()
        if not part:
            continue
        if "=" not in part:
            raise ConfigError(f"grid entry {part!r} is not name=v1,v2,...")
        name, values = (s.strip() for s in part.split("=", 1))
        conv: Callable[[str], object] = int if name in ("epochs", "batch_size", "finetune_epochs") else float
        try:
            grid[name] = [conv(v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise ConfigError(f"grid values of {name!r} must be numbers, got {values!r}") from None
        if not grid[name]:
            raise ConfigError(f"grid entry {name!r} has no values")
    return grid

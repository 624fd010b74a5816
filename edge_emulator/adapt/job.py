"""One typed adaptation job, the only way a method runs: configuration in, result out.

``run_job(AdaptJob(...), source, target)`` is what ``edge-emu adapt``, every ``edge-emu
experiment`` and the emulator's adaptation service call. It

1. splits the labeled source once per seed (``val_fraction`` held out, stratified, seeded);
2. builds the candidates: one per seed, or, with a ``grid``, one per seed and grid point
   (e.g. ``lambda_uda=0,0.1,0.5,1;epochs=30,100``: lambda 0 is Test-d);
3. trains every group of candidates that shares a schedule in one stacked pass (``engine.py``);
4. with ``select``, scores each candidate with a label-free validator (``select.py``) and keeps
   the best per seed; for ``dasein`` the step-1 candidates are selected, then step 2 distils the
   chosen one to the target SNR;
5. returns the systems, deployed at the target SNR, with their histories and scores.

Target labels enter only :func:`report`, which scores the finished systems (the accuracy of the
**last** epoch, mean over ``eval_draws`` channel-noise draws). Nothing in 1-5 can read them:
the target is wrapped in :class:`UnlabeledSet`. Evaluation noise comes from its own
``torch.Generator`` (CPU and CUDA alike), so evaluating never disturbs the training noise.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from ..config import ConfigError, SystemConfig
from ..metrics import confusion_matrix
from .config import AdaptConfig
from .data import unlabeled
from .methods import Member, step2
from .select import NEEDS_SOURCE_VAL, VALIDATORS, choose, score

DEFAULT_GRID = "lambda_uda=0,0.1,0.5,1"
EVAL_SEED = 424242  # offset of the reporting noise draws
SELECT_SEED = 616161  # offset of the validators' noise draw (never the reporting draws)


@dataclass
class AdaptJob:
    """What to run. ``system`` holds the structure and the **source** SNR; ``cfg`` the training
    settings (a preset plus flags) whose ``seed`` is the first of ``seeds`` seeds."""

    method: str
    system: SystemConfig
    cfg: AdaptConfig
    seeds: int = 1
    snr_target: list[float] | None = None
    select: str | None = None  # a validator of select.VALIDATORS; None keeps every candidate
    grid: dict[str, list] = field(default_factory=dict)

    def validate(self) -> None:
        from . import METHODS

        if self.method not in METHODS:
            raise ConfigError(f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        if self.seeds < 1:
            raise ConfigError(f"--seeds must be >= 1, got {self.seeds}")
        self.cfg.validate()
        if self.select is not None:
            if self.select not in VALIDATORS:
                raise ConfigError(f"unknown validator {self.select!r}; choose one of {', '.join(VALIDATORS)}")
            if self.method not in ("dasein-s1", "dasein"):
                raise ConfigError("--select chooses DASEIN's step-1 settings: use it with dasein-s1 or dasein")
            if self.select in NEEDS_SOURCE_VAL and self.cfg.val_fraction <= 0:
                raise ConfigError(f"validator {self.select!r} needs a held-out source split: set --val-fraction > 0")
        known = set(AdaptConfig.__dataclass_fields__)
        for name in self.grid:
            if name not in known or name in ("seed", "device", "snr_target", "extra"):
                raise ConfigError(f"grid entry {name!r} is not an adaptation setting")

    @property
    def target_snr(self) -> list[float]:
        return list(self.snr_target) if self.snr_target is not None else list(self.system.snr_db)


@dataclass
class Candidate:
    seed: int
    params: dict[str, Any]  # the grid point ({} without a grid)
    cfg: AdaptConfig
    pool: Tensor  # source train indices
    val: Tensor | None  # source validation indices
    system: nn.Module | None = None
    teacher: nn.Module | None = None  # dasein: the step-1 model
    history: dict = field(default_factory=dict)
    scores: dict[str, float] = field(default_factory=dict)
    chosen: bool = False


@dataclass
class AdaptResult:
    job: AdaptJob
    candidates: list[Candidate]
    train_seconds: float

    @property
    def chosen(self) -> list[Candidate]:
        """The candidate kept for each seed (all candidates when nothing was selected)."""
        picked = [c for c in self.candidates if c.chosen]
        return picked or self.candidates

    @property
    def system(self) -> nn.Module:
        return self.chosen[0].system


def _split(source, val_fraction: float, seed: int) -> tuple[Tensor, Tensor | None]:
    from ..data import stratified_split

    n = len(source)
    if val_fraction <= 0 or n < 10:
        return torch.arange(n), None
    tr, va = stratified_split(source.y.numpy(), 1.0 - val_fraction, seed)
    return torch.as_tensor(tr, dtype=torch.long), torch.as_tensor(va, dtype=torch.long)


def _candidates(job: AdaptJob, source) -> list[Candidate]:
    names = list(job.grid)
    points = [dict(zip(names, vals)) for vals in itertools.product(*(job.grid[n] for n in names))] or [{}]
    out = []
    for i in range(job.seeds):
        seed = job.cfg.seed + i
        pool, val = _split(source, job.cfg.val_fraction, seed)
        for pt in points:
            cfg = copy.deepcopy(job.cfg)
            cfg.seed = seed
            cfg.snr_target = job.target_snr
            for k, v in pt.items():
                setattr(cfg, k, v)
            cfg.validate()
            out.append(Candidate(seed, dict(pt), cfg, pool, val))
    return out


def _schedule_key(c: Candidate, epochs: int | None = None) -> tuple:
    from .methods import schedule_of

    return schedule_of(c.cfg, epochs), c.cfg.device


def _groups(cands: list[Candidate], key) -> list[list[Candidate]]:
    """Candidates that train together: those of one schedule, stacked; under ``--finetune-backbone``
    each alone (the engine stacks one model when the backbone trains with the heads)."""
    groups: dict[tuple, list[Candidate]] = {}
    for i, c in enumerate(cands):
        groups.setdefault(key(c) + ((i,) if c.cfg.finetune_backbone else ()), []).append(c)
    return list(groups.values())


def _own_backbone(context: dict, group: list[Candidate]) -> dict:
    """The context a group trains in: under ``--finetune-backbone`` with its own copy of the backbone,
    so that every candidate starts from the same pretrained weights, not from the previous one's."""
    if not group[0].cfg.finetune_backbone or context.get("extractor") is None:
        return context
    return {**context, "extractor": copy.deepcopy(context["extractor"])}


def _train(method: str, job: AdaptJob, source, target, cands: list[Candidate], context: dict) -> None:
    from . import METHODS

    for group in _groups(cands, _schedule_key):
        members = [Member(c.cfg, c.pool) for c in group]
        outs = METHODS[method](job.system, source, target, members, context=_own_backbone(context, group))
        for c, (system, hist) in zip(group, outs):
            c.system, c.history = system, hist


def _step2(job: AdaptJob, source, target, cands: list[Candidate], context: dict) -> None:
    for group in _groups(cands, lambda c: _schedule_key(c, c.cfg.e_f(job.system.channel))):
        members = [Member(c.cfg, c.pool) for c in group]
        students, hists = step2([c.system for c in group], source, target, members, job.target_snr, context=context)
        for c, s, h in zip(group, students, hists):
            c.teacher = c.system
            c.system = s
            c.history = {"epochs": c.history.get("epochs", []) + h}


def deploy(system: nn.Module, snr_db: Sequence[float]) -> nn.Module:
    """The finished model, its config recording the SNR it is deployed at (what a saved checkpoint and
    the emulator's links start from; every evaluation here passes its SNR explicitly)."""
    system.cfg = dataclasses.replace(system.cfg, snr_db=[float(s) for s in snr_db])
    return system.eval()


@torch.no_grad()
def logits_of(system: nn.Module, x: Tensor, snr_db: Sequence[float], seed: int, device: str = "cpu",
              return_received: bool = False, batch_size: int = 512):
    """Logits (and received features) of ``system`` on features ``x [N, K, a_in]`` at ``snr_db``.

    The noise (and fading gains) come from a CPU generator seeded with ``seed``; the system is not
    changed (its SNR is an argument of each call, not a state).
    """
    was = system.training
    system.eval()
    gen = torch.Generator().manual_seed(int(seed))
    outs, zs = [], []
    try:
        for i in range(0, x.shape[0], batch_size):
            lo, z = system.forward_features(x[i:i + batch_size].to(device), True, gen, snr_db=list(snr_db))
            outs.append(lo.cpu())
            zs.append(z.flatten(1).cpu())
    finally:
        system.train(was)
    logits = torch.cat(outs)
    return (logits, torch.cat(zs)) if return_received else logits


def _score(job: AdaptJob, source, target, c: Candidate, snr_db) -> None:
    """Every validator that this candidate's data allow (only ``job.select`` decides)."""
    seed = c.seed + SELECT_SEED
    logits_t, z_t = logits_of(c.system, target.x, snr_db, seed, c.cfg.device, True)
    extra: dict[str, Any] = {}
    if c.val is not None and len(c.val) >= 2:
        lv, zv = logits_of(c.system, source.x[c.val], snr_db, seed + 1, c.cfg.device, True)
        pool = c.pool[torch.linspace(0, len(c.pool) - 1, min(len(c.pool), 2000)).round().long()]
        _, zs = logits_of(c.system, source.x[pool], snr_db, seed + 2, c.cfg.device, True)
        extra = {"logits_val": lv, "y_val": source.y[c.val], "z_val": zv, "z_src": zs}
    for v in VALIDATORS:
        if v in NEEDS_SOURCE_VAL and not extra:
            continue
        c.scores[v] = score(v, logits_t=logits_t, z_t=z_t, seed=seed, **extra)


def run_job(job: AdaptJob, source, target, *, context: dict | None = None) -> AdaptResult:
    """Train (and select) as ``job`` says; ``target`` is only ever read as unlabeled features."""
    job.validate()
    target = unlabeled(target)
    ctx = dict(context or {})
    t0 = time.perf_counter()
    cands = _candidates(job, source)
    first = "dasein-s1" if job.method == "dasein" else job.method
    _train(first, job, source, target, cands, ctx)
    keep = cands
    if job.select is not None and getattr(target, "kind", "features") == "features":
        snr = list(job.system.snr_db) if job.method == "dasein" else job.target_snr  # where the model will serve
        for c in cands:
            _score(job, source, target, c, snr)
        keep = []
        for seed in sorted({c.seed for c in cands}):
            mine = [c for c in cands if c.seed == seed]
            best = mine[choose([c.scores.get(job.select, math.nan) for c in mine])]
            best.chosen = True
            keep.append(best)
    if job.method == "dasein":
        _step2(job, source, target, keep, ctx)
    for c in cands:
        deploy(c.system, job.target_snr)
    return AdaptResult(job, cands, time.perf_counter() - t0)


# ----------------------------------------------------------------------------- reporting only
def accuracy_draws(system: nn.Module, data, snr_db: Sequence[float], seed: int, draws: int,
                   device: str = "cpu") -> tuple[float, Tensor]:
    """Mean accuracy over ``draws`` channel-noise draws, and the predictions of the first draw."""
    accs, first = [], None
    for d in range(draws):
        if getattr(data, "kind", "features") == "features":
            logits = logits_of(system, data.x, snr_db, seed + 7 * d, device)
        else:  # images through the (fine-tuned) backbone
            logits = _view_logits(system, data, snr_db, seed + 7 * d, device)
        pred = logits.argmax(1)
        accs.append(float((pred == data.y).float().mean()))
        first = pred if first is None else first
    return float(np.mean(accs)), first


def _view_logits(system: nn.Module, data, snr_db, seed: int, device: str) -> Tensor:
    from ..training.loop import predict

    logits, _ = predict(system.to(device), data, device=device, generator=torch.Generator().manual_seed(seed),
                        snr_db=list(snr_db))
    return logits


def report(result: AdaptResult, source, target) -> list[dict[str, Any]]:
    """Per candidate: target accuracy (labels used here only), source accuracy, scores, history.

    Target accuracy is at the target SNR, source accuracy on the held-out source split (the
    train split when nothing is held out) at the source SNR.
    """
    job = result.job
    rows = []
    for c in result.candidates:
        draws = c.cfg.eval_draws
        hist_logits = c.history.get("target_logits")
        if hist_logits is not None:  # e.g. SC-DA classifies translated images itself
            pred_t = hist_logits.argmax(1)
            acc_t = float((pred_t == target.y).float().mean())
        else:
            acc_t, pred_t = accuracy_draws(c.system, target, job.target_snr, c.seed + EVAL_SEED, draws, c.cfg.device)
        step1 = {}
        if c.teacher is not None:  # dasein: the step-1 model deployed as it is, for comparison
            step1["step1_target_accuracy"], _ = accuracy_draws(c.teacher, target, job.target_snr,
                                                               c.seed + EVAL_SEED, draws, c.cfg.device)
        src_idx = c.val if c.val is not None else c.pool
        acc_s, _ = accuracy_draws(c.system, source.subset(src_idx), list(job.system.snr_db), c.seed + 515151, draws,
                                  c.cfg.device)
        rows.append({"seed": c.seed, "params": c.params, "chosen": c.chosen, "target_accuracy": acc_t,
                     "source_accuracy": acc_s, "scores": c.scores, **step1,
                     "confusion_matrix": confusion_matrix(pred_t, target.y, job.system.num_classes).tolist(),
                     "history": [dict(r) for r in c.history.get("epochs", [])]})
    return rows

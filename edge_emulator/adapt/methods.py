"""The methods: ``test-d``, ``dann``, ``dasein-s1`` (Algorithm 1) and ``dasein`` (Algorithms 1 + 2).

All of them train from scratch at the source SNR ``system_cfg.snr_db`` (the same seed gives the
same initial weights to every method); ``dasein`` then distils into a student at
``cfg.snr_target``. The others are deployed as they are at the target SNR by the harness.
"""

from __future__ import annotations

import copy
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from ..config import SystemConfig
from ..losses import (DomainAdversarialLoss, DomainDiscriminator, LMMDLoss, MaskedDistillationLoss,
                      WarmStartGradientReverseLayer)
from ..models import EdgeInferenceSystem
from ..training.loop import forward
from ..training.schedules import warmup_delta
from ..training.source import train_source
from . import register
from .config import AdaptConfig
from .data import unlabeled
from .loop import joint_loop


def new_system(system_cfg: SystemConfig, cfg: AdaptConfig, extractor: nn.Module | None = None,
               source=None) -> EdgeInferenceSystem:
    """A freshly initialised system (seeded: every method starts from the same weights).

    The optional feature standardisation (models/normalizer.py, on for random-init backbones)
    is fitted on the labeled source features only.
    """
    cfg_copy = SystemConfig.from_dict(copy.deepcopy(system_cfg.to_dict()))
    torch.manual_seed(cfg.seed)
    system = EdgeInferenceSystem(cfg_copy, extractor if cfg.finetune_backbone else None)
    if source is not None and getattr(source, "kind", "features") == "features" and hasattr(system, "normalizer"):
        system.normalizer.fit(source.x)
    return system


def _evaluator(context: dict | None) -> Callable | None:
    return (context or {}).get("evaluate_target")


def _iters_per_epoch(n: int, bs: int) -> int:
    return max(1, n // bs) if n >= bs else 1


@register("test-d")
def test_d(system_cfg: SystemConfig, source, target, cfg: AdaptConfig, *, extractor=None, context=None):
    """Test-d: supervised source training (eq. 8), deployed as it is."""
    system = new_system(system_cfg, cfg, extractor, source)
    ev = _evaluator(context)
    cb = (context or {}).get("on_epoch")

    def on_epoch(e: int, row: dict) -> None:
        row["stage"] = "source"
        if ev is not None and cfg.eval_every and (e % cfg.eval_every == 0 or e == cfg.epochs):
            row.update(ev(system))
            system.train()
        if cb:
            cb(e, row)

    hist = train_source(system, source, cfg, None, on_epoch=on_epoch)
    return system, {"epochs": hist}


@register("dann")
def dann(system_cfg: SystemConfig, source, target, cfg: AdaptConfig, *, extractor=None, context=None):
    """DANN: CE + adversarial loss on the received features z_hat (flattened [B, K*a_out]).

    The domain classifier sits behind a gradient reversal layer whose coefficient warms up as
    2 / (1 + exp(-10 p)) - 1 over the whole training (p = iteration / total iterations).
    """
    target = unlabeled(target)
    system = new_system(system_cfg, cfg, extractor, source)
    d = system_cfg.num_devices * system.cfg.a_out
    total = cfg.epochs * _iters_per_epoch(len(source), cfg.batch_size)
    adv = DomainAdversarialLoss(DomainDiscriminator(d, hidden=256),
                                WarmStartGradientReverseLayer(alpha=10.0, lo=0.0, hi=1.0, max_iters=total, auto_step=True))

    def loss_fn(e, logits_s, logits_t, z_s, z_t, y_s, x_t):
        ce = F.cross_entropy(logits_s, y_s)
        a = adv(z_s.flatten(1), z_t.flatten(1))
        return ce + cfg.dann_weight * a, {"ce": ce.detach(), "adv": a.detach()}

    hist = joint_loop(system, source, target, cfg, cfg.epochs, loss_fn, extra_modules=[adv], stage="dann",
                      on_epoch=(context or {}).get("on_epoch"), evaluate=_evaluator(context))
    return system, {"epochs": hist}


def step1(system_cfg: SystemConfig, source, target, cfg: AdaptConfig, *, extractor=None, context=None):
    """Algorithm 1: L_1 = CE + delta(e) lambda LMMD(z_hat_s, z_hat_t, y_s, softmax(logits_t))."""
    target = unlabeled(target)
    system = new_system(system_cfg, cfg, extractor, source)
    lmmd = LMMDLoss(system_cfg.num_classes)
    lam = cfg.lambda_uda

    def loss_fn(e, logits_s, logits_t, z_s, z_t, y_s, x_t):
        ce = F.cross_entropy(logits_s, y_s)
        delta = warmup_delta(e, cfg.epochs)
        u = lmmd(z_s.flatten(1), z_t.flatten(1), y_s, torch.softmax(logits_t, dim=1))
        return ce + delta * lam * u, {"ce": ce.detach(), "lmmd": u.detach()}

    hist = joint_loop(system, source, target, cfg, cfg.epochs, loss_fn, stage="s1",
                      on_epoch=(context or {}).get("on_epoch"), evaluate=_evaluator(context))
    return system, {"epochs": hist}


register("dasein-s1")(step1)


def step2(teacher: EdgeInferenceSystem, source, target, cfg: AdaptConfig, snr_target, *, context=None):
    """Algorithm 2: the student (initialised from the step-1 model, channel at the target SNR) learns
    L_2 = CE_src(student) + lambda_1 LMMD + lambda_2 masked-KD(student, teacher) on the target batch.

    The teacher is the step-1 model, frozen, its links at the source SNR; it labels the same
    target batch the student sees (softly, through the confidence mask epsilon). The gradient
    norm is clipped to ``cfg.grad_clip_s2`` (see AdaptConfig: step 2 diverges at very low SNR
    otherwise).
    """
    target = unlabeled(target)
    teacher = teacher.to(cfg.device).eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    student = copy.deepcopy(teacher)
    for n, p in student.named_parameters():
        if not n.startswith("extractor.") or cfg.finetune_backbone:
            p.requires_grad_(True)
    student.set_snr(snr_target)
    student.cfg.snr_db = [float(s) for s in snr_target]
    lmmd = LMMDLoss(student.cfg.num_classes)
    kd = MaskedDistillationLoss(cfg.epsilon, cfg.kd_direction)
    e_f = cfg.e_f(student.cfg.channel)

    def loss_fn(e, logits_s, logits_t, z_s, z_t, y_s, x_t):
        ce = F.cross_entropy(logits_s, y_s)
        u = lmmd(z_s.flatten(1), z_t.flatten(1), y_s, torch.softmax(logits_t, dim=1))
        with torch.no_grad():
            t_logits = forward(teacher, x_t)
        k = kd(logits_t, t_logits)
        return (ce + cfg.lambda1 * u + cfg.lambda2 * k,
                {"ce": ce.detach(), "lmmd": u.detach(), "kd": k.detach(), "kd_kept": torch.tensor(kd.kept_fraction)})

    hist = joint_loop(student, source, target, cfg, e_f, loss_fn, seed_offset=1000003, stage="s2",
                      on_epoch=(context or {}).get("on_epoch"), evaluate=_evaluator(context),
                      grad_clip=cfg.grad_clip_s2)
    return student, hist


@register("dasein")
def dasein(system_cfg: SystemConfig, source, target, cfg: AdaptConfig, *, extractor=None, context=None):
    """DASEIN: step 1 (UDA at the source SNR), then step 2 (KD to the target SNR)."""
    teacher, h1 = step1(system_cfg, source, target, cfg, extractor=extractor, context=context)
    snr_t = cfg.snr_target if cfg.snr_target is not None else list(system_cfg.snr_db)
    s1_acc = None
    ev = _evaluator(context)
    if ev is not None and cfg.eval_every:  # the step-1 model at the target SNR (reporting only)
        probe = copy.deepcopy(teacher)
        probe.set_snr(snr_t)
        s1_acc = ev(probe)
    student, h2 = step2(teacher, source, target, cfg, snr_t, context=context)
    out = {"epochs": h1["epochs"] + h2}
    if s1_acc is not None:
        out["step1_at_target_snr"] = s1_acc
    return student, out

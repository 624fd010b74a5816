"""The methods: ``test-d``, ``dann``, ``dasein-s1`` (Algorithm 1) and ``dasein`` (Algorithms 1 + 2).

A method trains a list of :class:`Member` s (one per seed or grid candidate) that share one
schedule, stacked in one pass of :func:`engine.train_stacked`, and returns one
``(system, history)`` per member. Every member starts from a fresh initialisation seeded by its
seed (the same seed gives the same initial weights to every method) and trains at the source SNR
``system_cfg.snr_db``; ``dasein`` then distils into a student at the member's ``snr_target``.
The others are deployed as they are at the target SNR by the job (``job.py``).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..config import SystemConfig
from ..losses import DomainAdversarialLoss, LMMDLoss, MaskedDistillationLoss, WarmStartGradientReverseLayer
from ..models import EdgeInferenceSystem
from ..training.schedules import warmup_delta
from . import register
from .config import AdaptConfig
from .data import unlabeled
from .engine import Schedule, Step, train_stacked
from .stacked import StackedHeads, StackedMLP


@dataclass
class Member:
    """One model to train: its configuration (seed, lambdas, ...) and its labeled source split."""

    cfg: AdaptConfig
    pool: Tensor  # indices of its source train split into the labeled source set


def schedule_of(cfg: AdaptConfig, epochs: int | None = None) -> Schedule:
    return Schedule(epochs=int(epochs or cfg.epochs), batch_size=cfg.batch_size, steps_per_epoch=cfg.steps_per_epoch,
                    lr=cfg.lr_head, lr_backbone=cfg.lr_backbone, momentum=cfg.momentum,
                    weight_decay=cfg.weight_decay)


def _check_shared(members: Sequence[Member], epochs: int | None = None) -> AdaptConfig:
    if not members:
        raise ValueError("a method needs at least one member to train")
    first = members[0].cfg
    for mb in members[1:]:
        if schedule_of(mb.cfg, epochs) != schedule_of(first, epochs) or mb.cfg.device != first.device:
            raise ValueError("members trained together must share one schedule (epochs, batch, steps, lr)")
    return first


def new_system(system_cfg: SystemConfig, cfg: AdaptConfig, extractor: nn.Module | None = None,
               source=None, pool: Tensor | None = None) -> EdgeInferenceSystem:
    """A freshly initialised system (seeded: every method starts from the same weights).

    The optional feature standardisation (models/normalizer.py, on for random-init backbones)
    is fitted on the member's labeled source features only.
    """
    cfg_copy = SystemConfig.from_dict(copy.deepcopy(system_cfg.to_dict()))
    torch.manual_seed(cfg.seed)
    system = EdgeInferenceSystem(cfg_copy, extractor if cfg.finetune_backbone else None)
    if source is not None and getattr(source, "kind", "features") == "features":
        system.normalizer.fit(source.x if pool is None else source.x[pool])
    return system


def source_ce(st: Step) -> Tensor:
    """Per-model cross-entropy of the labeled source batch (eq. 8), ``[M]``."""
    return F.cross_entropy(st.logits_s.flatten(0, 1), st.y_s.flatten(), reduction="none").view(st.y_s.shape).mean(1)


def _progress(context: dict | None) -> Callable | None:
    return (context or {}).get("on_epoch")


def _run(systems: list[EdgeInferenceSystem], source, target, members: Sequence[Member], loss_fn, *, epochs: int,
         snr_db, stage: str, context, extra: nn.Module | None = None, grad_clip=None, seed_offset: int = 0):
    cfg = members[0].cfg
    heads = with_link(StackedHeads(systems), systems[0].cfg)
    extractor = systems[0].extractor if cfg.finetune_backbone else None
    hists = train_stacked(heads, source, unlabeled(target), pools=[mb.pool for mb in members],
                          seeds=[mb.cfg.seed + seed_offset for mb in members], snr_db=snr_db,
                          schedule=schedule_of(cfg, epochs), loss_fn=loss_fn, extra=extra, grad_clip=grad_clip,
                          stage=stage, device=cfg.device, extractor=extractor, on_epoch=_progress(context))
    heads.cpu().write_back(systems)
    for s in systems:
        s.cpu().eval()
    return hists


def with_link(heads: StackedHeads, system_cfg: SystemConfig) -> StackedHeads:
    """``heads`` over the systems' link: their fading block when ``system_cfg`` asks for one
    (``heads.channel_block``, used by ``StackedHeads.link``), else the AWGN / surrogate link."""
    from ..models.system import is_fading, make_channel

    heads.channel_block = make_channel(system_cfg) if is_fading(system_cfg) else None
    return heads


def _lambdas(members: Sequence[Member], name: str) -> Tensor:
    return torch.tensor([float(getattr(mb.cfg, name)) for mb in members])


def train_uda(system_cfg: SystemConfig, source, target, members: Sequence[Member], *, context=None,
              stage: str = "s1", force_lambda: float | None = None):
    """Algorithm 1: L_1 = CE + delta(e) lambda LMMD(z_hat_s, z_hat_t, y_s, softmax(logits_t)).

    Each member has its own lambda (``cfg.lambda_uda``); lambda = 0 is source-only training
    (Test-d), so Test-d and DASEIN-S1 candidates of one schedule train together.
    """
    cfg = _check_shared(members)
    extractor = (context or {}).get("extractor")
    systems = [new_system(system_cfg, mb.cfg, extractor, source, mb.pool) for mb in members]
    lam = _lambdas(members, "lambda_uda") if force_lambda is None else torch.full((len(members),), force_lambda)
    lam = lam.to(cfg.device)
    lmmd = LMMDLoss(system_cfg.num_classes)
    epochs = cfg.epochs
    align = bool((lam > 0).any())

    def loss_fn(st: Step):
        ce = source_ce(st)
        if not align:
            return ce, {"ce": ce.detach()}
        u = lmmd(st.z_s.flatten(2), st.z_t.flatten(2), st.y_s, torch.softmax(st.logits_t, -1))
        loss = ce + warmup_delta(st.epoch, epochs) * lam * u
        return loss, {"ce": ce.detach(), "lmmd": u.detach(), "lmmd_estimate": lmmd.last_estimate}

    hists = _run(systems, source, target, members, loss_fn, epochs=epochs, snr_db=system_cfg.snr_db, stage=stage,
                 context=context)
    return [(s, {"epochs": h}) for s, h in zip(systems, hists)]


@register("test-d")
def test_d(system_cfg, source, target, members, *, context=None):
    """Test-d: supervised source training (eq. 8), deployed as it is."""
    return train_uda(system_cfg, source, target, members, context=context, stage="source", force_lambda=0.0)


@register("dasein-s1")
def dasein_s1(system_cfg, source, target, members, *, context=None):
    """DASEIN step 1 (Algorithm 1), deployed as it is at the target SNR."""
    return train_uda(system_cfg, source, target, members, context=context)


@register("dann")
def dann(system_cfg, source, target, members, *, context=None):
    """DANN: CE + adversarial loss on the received features z_hat (flattened [B, K*a_out]).

    Each member has its own domain discriminator (``Linear-ReLU-Dropout`` x2 ``-Linear``, 256
    wide) behind a gradient reversal layer whose coefficient warms up as 2 / (1 + exp(-10 p)) - 1
    over the whole training (p = iteration / total iterations).
    """
    cfg = _check_shared(members)
    extractor = (context or {}).get("extractor")  # trained with the heads under --finetune-backbone
    systems = [new_system(system_cfg, mb.cfg, extractor, source, mb.pool) for mb in members]
    d = system_cfg.num_devices * systems[0].cfg.a_out
    total = cfg.epochs * schedule_of(cfg).steps(min(len(mb.pool) for mb in members), len(target))
    torch.manual_seed(members[0].cfg.seed + 31337)
    disc = StackedMLP(len(members), [d, 256, 256, 1], dropout=0.5)
    adv = DomainAdversarialLoss(disc, WarmStartGradientReverseLayer(alpha=10.0, lo=0.0, hi=1.0, max_iters=total,
                                                                     auto_step=True))
    w = float(cfg.dann_weight)

    def loss_fn(st: Step):
        ce = source_ce(st)
        a = adv(st.z_s.flatten(2), st.z_t.flatten(2))
        return ce + w * a, {"ce": ce.detach(), "adv": a.detach()}

    hists = _run(systems, source, target, members, loss_fn, epochs=cfg.epochs, snr_db=system_cfg.snr_db,
                 stage="dann", context=context, extra=adv)
    return [(s, {"epochs": h}) for s, h in zip(systems, hists)]


def step2(teachers: Sequence[EdgeInferenceSystem], source, target, members: Sequence[Member],
          snr_target: Sequence[float], *, context=None, ensemble: bool = False):
    """Algorithm 2: the student (initialised from the step-1 model, links at the target SNR) learns
    L_2 = CE_src(student) + lambda_1 LMMD + lambda_2 masked-KD(student, teacher) on the target batch.

    The teacher is the step-1 model, frozen, its links at the source SNR; it labels the same
    target batch the student sees (softly, through the confidence mask epsilon). Each model's
    gradient norm is clipped to ``cfg.grad_clip_s2`` (see AdaptConfig: step 2 diverges at very
    low SNR otherwise). Member ``i`` learns from teacher ``i``.

    ``ensemble``: one member, and every teacher teaches it as one ensemble (Hinton et al. 2015
    distil an ensemble into one model): the teacher's prediction is the mean of the teachers'
    class probabilities, ``log p_tc = log mean_j softmax(logits_j)`` (log-probabilities are logits
    to the KD loss), and the mask reads its confidence. The student starts from the first teacher.
    The ensemble labels each target sample once, before training (one noise draw per teacher and
    sample, links at the source SNR), not per batch: T teachers per batch would make a channel
    round's KD take T times the teacher's share of the time.
    """
    if (len(members) != 1 if ensemble else len(members) != len(teachers)) or not teachers:
        raise ValueError("step 2: one member per teacher, or one member for an ensemble of teachers")
    if ensemble and getattr(target, "kind", "features") != "features":
        raise ValueError("step 2: an ensemble teacher labels cached features (not images through a backbone)")
    e_f = members[0].cfg.e_f(teachers[0].cfg.channel)
    cfg = _check_shared(members, e_f)
    students = [copy.deepcopy(t) for t in (teachers[:1] if ensemble else teachers)]
    for s in students:  # a new model, trained at the target SNR: its config records that SNR
        s.cfg = dataclasses.replace(s.cfg, snr_db=[float(v) for v in snr_target])
    teacher = with_link(StackedHeads(teachers), teachers[0].cfg).to(cfg.device).eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    t_noise = noise_of(teachers[0].cfg.snr_db, cfg.device)
    t_seeds = [members[0].cfg.seed + 7 * j for j in range(len(teachers))] if ensemble else [mb.cfg.seed for mb in members]
    t_gens = [torch.Generator().manual_seed(s + 2718281) for s in t_seeds]  # one per teacher
    soft = ensemble_labels(teacher, unlabeled(target).x.to(cfg.device), t_noise, t_gens) if ensemble else None
    lmmd = LMMDLoss(students[0].cfg.num_classes)
    kd = MaskedDistillationLoss(cfg.epsilon, cfg.kd_direction)
    lam1, lam2 = _lambdas(members, "lambda1").to(cfg.device), _lambdas(members, "lambda2").to(cfg.device)

    def loss_fn(st: Step):
        ce = source_ce(st)
        u = lmmd(st.z_s.flatten(2), st.z_t.flatten(2), st.y_s, torch.softmax(st.logits_t, -1))
        with torch.no_grad():
            if soft is not None:
                t_logits = soft[st.idx_t.to(soft.device)]
            else:
                t_logits, _ = teacher(st.x_t, t_noise, t_gens)
        k = kd(st.logits_t, t_logits)
        return (ce + lam1 * u + lam2 * k,
                {"ce": ce.detach(), "lmmd": u.detach(), "lmmd_estimate": lmmd.last_estimate, "kd": k.detach(),
                 "kd_kept": kd.kept_fraction.detach()})

    hists = _run(students, source, target, members, loss_fn, epochs=e_f, snr_db=snr_target, stage="s2",
                 context=context, grad_clip=cfg.grad_clip_s2, seed_offset=1000003)
    return students, hists


@torch.no_grad()
def ensemble_labels(teacher: StackedHeads, x: Tensor, noise_var: Tensor, gens, chunk: int = 256) -> Tensor:
    """The ensemble ``teacher``'s log-probabilities of every target sample ``x [N, K, a_in]``:
    ``[N, C]`` (:func:`ensemble_log_probs` of its T models, chunk by chunk)."""
    out = []
    for i in range(0, x.shape[0], chunk):
        h = x[i:i + chunk].transpose(0, 1).unsqueeze(0)  # device-major [1, K, n, a_in]
        logits, _ = teacher(h.expand(teacher.num_models, *h.shape[1:]), noise_var, gens)
        out.append(ensemble_log_probs(logits)[0])
    return torch.cat(out)


def ensemble_log_probs(logits: Tensor) -> Tensor:
    """``[T, n, C]`` logits of T models -> ``[1, n, C]``: the log of their mean class probabilities."""
    return torch.log(torch.softmax(logits.float(), -1).mean(0, keepdim=True).clamp_min(1e-12))


def noise_of(snr_db, device) -> Tensor:
    from .stacked import noise_power

    return noise_power(snr_db).to(device)


# ``dasein`` trains step 1 here; the job (job.py) then runs step 2 on the (selected) step-1 models.
register("dasein")(dasein_s1)

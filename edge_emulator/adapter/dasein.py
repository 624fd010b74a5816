"""DASEIN on in-memory features: the adaptation service's call into the adaptation code.

``adapt_system(system, source, target_x, snr_target=...)`` returns a new system whose
compressors and decoder are adapted to the unlabeled target features ``target_x`` ([N, K, a_in],
what the devices offered) and to the links' SNR ``snr_target`` (one dB value per device, as
the edge server estimated it). The labeled ``source`` FeatureSet is the checkpoint's source
domain (its cached backbone features). No target label exists anywhere in here.

It calls the project's DASEIN (``edge_emulator.adapt.run_adapt(..., method="dasein")``: step 1,
UDA at the source SNR from a seeded fresh initialisation, then step 2, KD into a student at
``snr_target``). Only if that package cannot be imported does it fall back to a minimal version
of the same two steps built from the project's pieces (``losses.LMMDLoss``,
``losses.MaskedDistillationLoss``, ``adapt.loop.joint_loop``), starting from the deployed heads:

* step 1 (Sec. III-C1, Algorithm 1), at the source SNR:
  ``L_1 = L_CE(source) + delta(e) * lambda * LMMD(z_hat_S, z_hat_T)``, delta the warm-up;
* step 2 (Sec. III-C2, Algorithm 2): the step-1 model is the teacher (kept at the source SNR),
  a copy of it the student, moved to ``snr_target``;
  ``L_2 = L_CE(source) + lambda_1 * LMMD + lambda_2 * KD_masked(p_st, p_tc)`` on the target
  samples the teacher is confident about (max p_tc > epsilon).
"""

from __future__ import annotations

import copy
import logging
import time
from typing import Any, Callable, Sequence

import torch
import torch.nn.functional as F

from ..cache import FeatureSet
from ..models import EdgeInferenceSystem

log = logging.getLogger(__name__)


def _target_set(target_x: torch.Tensor, classes: list[str]) -> Any:
    from ..adapt.data import unlabeled

    # The label tensor is a placeholder (-1): nothing in training can read a target label.
    fs = FeatureSet(target_x.float(), torch.full((target_x.shape[0],), -1, dtype=torch.long), "target", classes)
    return unlabeled(fs)


def _project_run_adapt() -> Callable | None:
    try:
        from ..adapt import run_adapt
    except Exception as exc:  # noqa: BLE001 - the adaptation package may be absent in a build
        log.warning("edge_emulator.adapt not importable (%s); using the built-in minimal DASEIN", exc)
        return None
    return run_adapt


def adapt_system(system: EdgeInferenceSystem, source: FeatureSet, target_x: torch.Tensor, *,
                 snr_target: Sequence[float], epochs: int = 30, finetune_epochs: int = 10, batch_size: int = 16,
                 seed: int = 0, lambda_uda: float = 0.1, lambda1: float = 0.1, lambda2: float = 0.5,
                 epsilon: float = 0.6, use_project_method: bool = True,
                 on_epoch: Callable[[str, int, int], None] | None = None) -> tuple[EdgeInferenceSystem, dict]:
    """DASEIN step 1 + step 2; returns (adapted system at ``snr_target``, history).

    ``system`` is the deployed system: its config (CR, channel, K, classes, the source SNR in
    ``cfg.snr_db``) defines the adapted one. The project's method trains from a seeded fresh
    initialisation (as in the paper); the minimal fallback starts from the deployed heads.
    """
    from ..adapt.config import AdaptConfig

    snr_target = [float(s) for s in snr_target]
    cfg = AdaptConfig(epochs=epochs, finetune_epochs=finetune_epochs, batch_size=batch_size, seed=seed,
                      lambda_uda=lambda_uda, lambda1=lambda1, lambda2=lambda2, epsilon=epsilon,
                      snr_target=snr_target, eval_every=0, val_fraction=0.0)
    cfg.validate()
    target = _target_set(target_x, list(system.cfg.classes))
    t0 = time.perf_counter()
    run_adapt = _project_run_adapt() if use_project_method else None
    total = epochs + cfg.e_f(system.cfg.channel)
    if run_adapt is not None:
        done = [0]

        def progress(e, row):
            done[0] += 1
            if on_epoch:
                on_epoch(str(row.get("stage", "")), done[0], total)

        out, history = run_adapt(source, target, method="dasein", system_cfg=copy.deepcopy(system.cfg), cfg=cfg,
                                 snr_target=snr_target, context={"on_epoch": progress})
        history = dict(history or {})
        history["implementation"] = "edge_emulator.adapt.run_adapt(method='dasein')"
    else:
        out, history = _minimal_dasein(system, source, target, cfg, on_epoch)
        history["implementation"] = "edge_emulator.adapter.dasein (minimal)"
    out.set_snr(snr_target)
    history["seconds"] = time.perf_counter() - t0
    out.eval()
    return out, history


def _minimal_dasein(system: EdgeInferenceSystem, source: FeatureSet, target, cfg, on_epoch) -> tuple[EdgeInferenceSystem, dict]:
    from ..adapt.loop import joint_loop
    from ..losses import LMMDLoss, MaskedDistillationLoss
    from ..training.schedules import warmup_delta

    C = system.cfg.num_classes
    lmmd = LMMDLoss(C)
    E, Ef = cfg.epochs, cfg.e_f(system.cfg.channel)

    # step 1: UDA at the (favourable) source SNR
    g = EdgeInferenceSystem(copy.deepcopy(system.cfg), None)
    g.load_state_dict(system.head_state_dict(), strict=False)
    g.set_snr(system.cfg.snr_db)

    def loss1(e, logits_s, logits_t, z_s, z_t, y_s, x_t):
        ce = F.cross_entropy(logits_s, y_s)
        uda = lmmd(z_s.flatten(1), z_t.flatten(1), y_s, F.softmax(logits_t, 1))
        loss = ce + warmup_delta(e, E) * cfg.lambda_uda * uda
        return loss, {"ce": ce.detach(), "lmmd": uda.detach()}

    h1 = joint_loop(g, source, target, cfg, E, loss1, stage="step1",
                    on_epoch=(lambda e, row: on_epoch("step1", e, E)) if on_epoch else None)

    # step 2: KD towards the step-1 teacher, student at the target SNR
    teacher = copy.deepcopy(g).eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    student = copy.deepcopy(g)
    student.set_snr(cfg.snr_target)
    kd = MaskedDistillationLoss(cfg.epsilon, cfg.kd_direction)

    def loss2(e, logits_s, logits_t, z_s, z_t, y_s, x_t):
        with torch.no_grad():
            logits_tc = teacher.forward_features(x_t)
        ce = F.cross_entropy(logits_s, y_s)
        uda = lmmd(z_s.flatten(1), z_t.flatten(1), y_s, F.softmax(logits_t, 1))
        d = kd(logits_t, logits_tc)
        loss = ce + cfg.lambda1 * uda + cfg.lambda2 * d
        return loss, {"ce": ce.detach(), "lmmd": uda.detach(), "kd": d.detach(),
                      "kd_kept": torch.tensor(kd.kept_fraction)}

    h2 = joint_loop(student, source, target, cfg, Ef, loss2, seed_offset=1, stage="step2",
                    on_epoch=(lambda e, row: on_epoch("step2", e, Ef)) if on_epoch else None)
    return student, {"epochs": h1 + h2}

"""DASEIN on in-memory features: the adaptation service's call into the adaptation job.

``adapt_system(system, source, target_x, snr_target=...)`` returns a new system whose
compressors and decoder are adapted to the unlabeled target features ``target_x`` ([N, K, a_in],
what the devices offered) and to the links' SNR ``snr_target`` (one dB value per device, as
the edge server estimated it). The labeled ``source`` FeatureSet is the checkpoint's source
domain (its cached backbone features). No target label exists anywhere in here.

It runs the one adaptation job (``edge_emulator.adapt.run_job``) with method ``dasein``: step 1
(UDA at the source SNR from a seeded fresh initialisation; by default the label-free selection
``--select auto`` over the dsan preset, see ``adapt/config.py`` ``DEFAULT_SELECT``), then step 2,
KD into a student at ``snr_target``.

With ``ensemble=S`` (the service's ``--teacher-ensemble``; default 1, the paper's one model)
step 1 trains S seeds of the grid's DASEIN points (``lambda_uda > 0``; stacked, in one pass), and
step 2's teacher is the ensemble of all of them (Hinton et al. 2015 distil an ensemble into one
model; Lakshminarayanan et al. 2017 on ensembles as the robust alternative to one model). Why an
option: on a few hundred samples the validator's pick is unreliable -- a diagnosis on photo ->
art_painting (labels read for that report only, docs/adapter.md) found IM choosing the
source-only candidate in 5 of 12 (setting, seed) pairs, 2.7-11.2 points below the UDA ones; an
average needs no pick. It costs about twice the step-1 time (3 seeds x 3 points instead of 1 x 4);
its KD is no slower (the ensemble labels the samples once). Not the default: the measurement that
favours it read target labels.

``kd_system(teacher, source, target_x, snr_target=...)`` is step 2 alone (Algorithm 2 of the
paper, :func:`edge_emulator.adapt.methods.step2`): the student starts from ``teacher`` (the live
version's step-1 model or models, their links at the source SNR) and learns at ``snr_target``;
what a channel-drift round runs (seconds of work, no step 1).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable, Sequence

import torch

from ..cache import FeatureSet
from ..models import EdgeInferenceSystem


def _target_set(target_x: torch.Tensor, classes: list[str]) -> Any:
    from ..adapt.data import unlabeled

    # The label tensor is a placeholder (-1): nothing in training can read a target label.
    fs = FeatureSet(target_x.float(), torch.full((target_x.shape[0],), -1, dtype=torch.long), "target", classes)
    return unlabeled(fs)


def adapt_system(system: EdgeInferenceSystem, source: FeatureSet, target_x: torch.Tensor, *,
                 snr_target: Sequence[float], preset: str | None = None, select: str | None = "default",
                 grid: str | None = None, on_epoch: Callable[[str, int, int], None] | None = None,
                 cr: float | None = None, keep_teacher: bool = False, ensemble: int = 1,
                 **overrides) -> tuple[EdgeInferenceSystem, dict]:
    """DASEIN (step 1, selected without labels, + step 2); returns (adapted system at ``snr_target``, history).

    ``system`` is the deployed system: its config (CR, channel, K, classes, the source SNR in
    ``cfg.snr_db``) defines the adapted one. ``preset`` (default ``DEFAULT_PRESET``) and
    ``overrides`` (AdaptConfig fields such as ``epochs``, ``finetune_epochs``, ``batch_size``,
    ``seed``; None values ignored) set the training; ``select`` a validator, ``"auto"``, ``None``
    (no selection) or ``"default"`` (``DEFAULT_SELECT``). ``cr``: another compression rate
    than the system's (a new compressor and decoder shape, trained from a fresh initialisation);
    ``keep_teacher``: the history's ``teacher`` is the list of step-1 models that taught (the next
    KD round's teacher). ``ensemble`` > 1: step 1 trains that many seeds of the grid, and every
    DASEIN step-1 model among them (``lambda_uda > 0``) teaches step 2 as one ensemble
    (:func:`~edge_emulator.adapt.methods.step2` with ``ensemble``; the module docstring).
    """
    import copy

    from ..adapt import AdaptJob, run_job
    from ..adapt.config import DEFAULT_PRESET, DEFAULT_SELECT, AdaptConfig
    from ..adapt.job import DEFAULT_GRID
    from ..adapt.select import DEFAULT_VALIDATOR, parse_grid

    snr_target = [float(s) for s in snr_target]
    cfg = AdaptConfig.from_preset(preset or DEFAULT_PRESET, **overrides)
    cfg.val_fraction = 0.0  # the service's source set is the checkpoint's training domain: all of it trains
    sel = DEFAULT_SELECT if select == "default" else select
    validator = DEFAULT_VALIDATOR if sel == "auto" else sel
    sys_cfg = copy.deepcopy(system.cfg)
    if cr is not None:
        sys_cfg.cr = float(cr)
        sys_cfg.validate()
    if int(ensemble) < 1:
        raise ValueError(f"a teacher ensemble needs >= 1 seed, got {ensemble}")
    ens = int(ensemble) > 1
    # an ensemble: step 1 only here (its models stay at the source SNR), step 2 below
    points = parse_grid(grid if grid is not None else (DEFAULT_GRID if validator else None))
    if ens and any(float(v) > 0 for v in points.get("lambda_uda", [])):  # only DASEIN step-1 models teach
        points["lambda_uda"] = [v for v in points["lambda_uda"] if float(v) > 0]
    job = AdaptJob("dasein-s1" if ens else "dasein", sys_cfg, cfg, seeds=int(ensemble),
                   snr_target=list(sys_cfg.snr_db) if ens else snr_target, select=validator, grid=points)
    target = _target_set(target_x, list(system.cfg.classes))
    n_grid = max(1, len(job.grid.get("lambda_uda", [0])))
    total = cfg.epochs + cfg.e_f(system.cfg.channel)
    done = [0]

    def progress(e, rows):
        done[0] += 1
        if on_epoch:
            on_epoch(str(rows[0].get("stage", "")), min(done[0], total), total)

    t0 = time.perf_counter()
    result = run_job(job, source, target, context={"on_epoch": progress})
    best = result.chosen[0]
    history = {"implementation": "edge_emulator.adapt.run_job(method='dasein')", "selected": best.params,
               "scores": best.scores, "candidates": n_grid * int(ensemble)}
    if ens:
        out, teacher, epochs = _distil_ensemble(result.candidates, job.select, source, target, snr_target, progress)
        history.update(epochs=epochs, implementation="edge_emulator.adapt.run_job(method='dasein-s1') + "
                       "adapt.methods.step2 (ensemble teacher)", teacher_ensemble=len(teacher))
    else:
        out, teacher = best.system, ([best.teacher] if best.teacher is not None else None)
        history["epochs"] = best.history.get("epochs", [])
    history["seconds"] = time.perf_counter() - t0
    if keep_teacher and teacher is not None:
        history["teacher"] = [t.eval() for t in teacher]
    return out.eval(), history


def _distil_ensemble(candidates, validator, source, target, snr_target, progress):
    """Step 2 from the ensemble of :func:`ensemble_members`: (student, teachers, its epochs)."""
    from ..adapt.methods import Member, step2

    members = ensemble_members(candidates, validator)
    teachers = [c.system.eval() for c in members]
    member = Member(dataclasses.replace(members[0].cfg, snr_target=list(snr_target)), torch.arange(len(source)))
    students, hists = step2(teachers, source, target, [member], snr_target, context={"on_epoch": progress},
                            ensemble=True)
    return students[0], teachers, hists[0]


def ensemble_members(candidates: Sequence[Any], validator: str | None) -> list[Any]:
    """The step-1 candidates that teach as an ensemble: every one trained with the UDA term
    (``lambda_uda > 0``: a DASEIN step-1 model; ``0`` is source-only training, in the default grid
    so that a selection may decline to adapt, which an average cannot: :func:`adapt_system` does not
    train it for an ensemble), all of them when none is; ordered by the label-free ``validator``'s
    score, best first (the student starts from it)."""
    uda = [c for c in candidates if float(c.cfg.lambda_uda) > 0] or list(candidates)
    return sorted(uda, key=lambda c: -_finite(c.scores.get(validator))) if validator is not None else uda


def _finite(x: Any) -> float:
    return float(x) if isinstance(x, (int, float)) and math.isfinite(x) else -math.inf


def kd_system(teacher: EdgeInferenceSystem | Sequence[EdgeInferenceSystem], source: FeatureSet,
              target_x: torch.Tensor, *, snr_target: Sequence[float], preset: str | None = None,
              on_epoch: Callable[[str, int, int], None] | None = None,
              **overrides) -> tuple[EdgeInferenceSystem, dict]:
    """DASEIN step 2 only (module docstring): (student at ``snr_target``, history). ``teacher``:
    one step-1 model, or several that teach as one ensemble (the student starts from the first)."""
    teachers = [t.eval() for t in (teacher if isinstance(teacher, (list, tuple)) else [teacher])]
    from ..adapt.config import DEFAULT_PRESET, AdaptConfig
    from ..adapt.methods import Member, step2

    snr_target = [float(s) for s in snr_target]
    cfg = AdaptConfig.from_preset(preset or DEFAULT_PRESET, **overrides)
    cfg.val_fraction = 0.0
    cfg.snr_target = snr_target
    cfg.validate()
    total = cfg.e_f(teachers[0].cfg.channel)
    done = [0]

    def progress(e, rows):
        done[0] += 1
        if on_epoch:
            on_epoch("s2", min(done[0], total), total)

    t0 = time.perf_counter()
    target = _target_set(target_x, list(teachers[0].cfg.classes))
    students, hists = step2(teachers, source, target, [Member(cfg, torch.arange(len(source)))], snr_target,
                            context={"on_epoch": progress}, ensemble=len(teachers) > 1)
    history = {"epochs": hists[0], "implementation": "edge_emulator.adapt.methods.step2 (KD only)",
               "teacher_ensemble": len(teachers), "seconds": time.perf_counter() - t0}
    return students[0].eval(), history

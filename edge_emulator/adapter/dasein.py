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

``kd_system(teacher, source, target_x, snr_target=...)`` is step 2 alone (Algorithm 2 of the
paper, :func:`edge_emulator.adapt.methods.step2`): the student starts from ``teacher`` (the live
version's step-1 model, its links at the source SNR) and learns at ``snr_target``; what a
channel-drift round runs (seconds of work, no step 1).
"""

from __future__ import annotations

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
                 cr: float | None = None, keep_teacher: bool = False,
                 **overrides) -> tuple[EdgeInferenceSystem, dict]:
    """DASEIN (step 1, selected without labels, + step 2); returns (adapted system at ``snr_target``, history).

    ``system`` is the deployed system: its config (CR, channel, K, classes, the source SNR in
    ``cfg.snr_db``) defines the adapted one. ``preset`` (default ``DEFAULT_PRESET``) and
    ``overrides`` (AdaptConfig fields such as ``epochs``, ``finetune_epochs``, ``batch_size``,
    ``seed``; None values ignored) set the training; ``select`` a validator, ``"auto"``, ``None``
    (no selection) or ``"default"`` (``DEFAULT_SELECT``). ``cr``: another compression rate
    than the system's (a new compressor and decoder shape, trained from a fresh initialisation);
    ``keep_teacher``: the history's ``teacher`` is the step-1 model (the next KD round's teacher).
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
    job = AdaptJob("dasein", sys_cfg, cfg, snr_target=snr_target, select=validator,
                   grid=parse_grid(grid if grid is not None else (DEFAULT_GRID if validator else None)))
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
    history = {"epochs": best.history.get("epochs", []), "implementation": "edge_emulator.adapt.run_job(method='dasein')",
               "selected": best.params, "scores": best.scores, "candidates": n_grid,
               "seconds": time.perf_counter() - t0}
    if keep_teacher and best.teacher is not None:
        history["teacher"] = best.teacher.eval()
    return best.system.eval(), history


def kd_system(teacher: EdgeInferenceSystem, source: FeatureSet, target_x: torch.Tensor, *,
              snr_target: Sequence[float], preset: str | None = None,
              on_epoch: Callable[[str, int, int], None] | None = None,
              **overrides) -> tuple[EdgeInferenceSystem, dict]:
    """DASEIN step 2 only (module docstring): (student at ``snr_target``, history)."""
    from ..adapt.config import DEFAULT_PRESET, AdaptConfig
    from ..adapt.methods import Member, step2

    snr_target = [float(s) for s in snr_target]
    cfg = AdaptConfig.from_preset(preset or DEFAULT_PRESET, **overrides)
    cfg.val_fraction = 0.0
    cfg.snr_target = snr_target
    cfg.validate()
    total = cfg.e_f(teacher.cfg.channel)
    done = [0]

    def progress(e, rows):
        done[0] += 1
        if on_epoch:
            on_epoch("s2", min(done[0], total), total)

    t0 = time.perf_counter()
    target = _target_set(target_x, list(teacher.cfg.classes))
    students, hists = step2([teacher.eval()], source, target, [Member(cfg, torch.arange(len(source)))], snr_target,
                            context={"on_epoch": progress})
    history = {"epochs": hists[0], "implementation": "edge_emulator.adapt.methods.step2 (KD only)",
               "seconds": time.perf_counter() - t0}
    return students[0].eval(), history

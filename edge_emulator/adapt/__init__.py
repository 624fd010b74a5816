"""Adaptation methods of the paper (Section III) and its baselines (Section IV-A3).

A *method* is a function registered under a name in :data:`METHODS`::

    fn(system_cfg: SystemConfig, source: FeatureSet | ViewSet, target: UnlabeledSet,
       members: list[Member], *, context: dict | None = None) -> [(EdgeInferenceSystem, history), ...]

* ``system_cfg`` holds CR, channel, bits and ``snr_db`` = the **source** SNR;
* ``source`` is the whole labeled source domain; each :class:`Member` (one seed or grid
  candidate) carries its configuration and the indices of its train split. The members share one
  schedule and train stacked in one pass (``engine.py``);
* ``target`` is unlabeled: there is no ``.y`` to read;
* ``context``: optional extras (``folder``, ``source_domain``, ``target_domain``, ``extractor``,
  ``max_per_class``, ``cache_dir``, ``on_epoch``) for methods that need images (SC-DA);
* ``history``: ``{"epochs": [row per epoch, ...], ...}``; a method that classifies the target
  itself (SC-DA, translating images first) puts ``"target_logits"`` ``[N_t, C]`` into it.

Methods are never called directly: :func:`run_job` (``job.py``) is the one way to run them.
"""

from __future__ import annotations

from typing import Callable

from .config import PRESETS, AdaptConfig

METHODS: dict[str, Callable] = {}


def register(name: str) -> Callable[[Callable], Callable]:
    def deco(fn: Callable) -> Callable:
        METHODS[name] = fn
        return fn

    return deco


def available_methods() -> list[str]:
    return list(METHODS)


from . import methods as _methods  # noqa: E402,F401  (registers test-d, dann, dasein-s1, dasein)
from . import scda as _scda  # noqa: E402,F401  (registers sc-da)
from .job import AdaptJob, AdaptResult, report, run_job  # noqa: E402

__all__ = ["AdaptConfig", "AdaptJob", "AdaptResult", "METHODS", "PRESETS", "register", "available_methods",
           "run_job", "report"]

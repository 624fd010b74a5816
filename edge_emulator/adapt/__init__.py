"""Adaptation methods of the paper (Section III) and its baselines (Section IV-A3).

A *method* is a function registered under a name in :data:`METHODS`::

    fn(system_cfg: SystemConfig, source: FeatureSet | ViewSet, target: FeatureSet | ViewSet,
       cfg: AdaptConfig, *, extractor: nn.Module | None = None, context: dict | None = None)
        -> (EdgeInferenceSystem, history: dict)

* ``system_cfg`` holds CR, channel, bits and ``snr_db`` = the **source** SNR; ``cfg.snr_target``
  is the SNR the returned system must be deployed at (the harness calls ``set_snr`` on it
  before evaluating if the method did not).
* ``source`` is the labeled source train split; ``target`` is the target domain, of which only
  ``.x`` (or the views) may be read in training. Target labels are for reporting only.
* ``extractor``: the backbone, only on the ``--finetune-backbone`` (ViewSet) path.
* ``context``: optional extras (``folder``, ``source_domain``, ``target_domain``,
  ``max_per_class``, ``cache_dir``) for methods that need images rather than features (SC-DA).
* ``history``: ``{"epochs": [row per epoch, ...], ...}``. A method that does not classify the
  target through ``system`` itself (e.g. SC-DA translating images first) may put
  ``"target_logits"`` (a ``[N_t, C]`` tensor for the whole target set) into it; the harness
  then reports accuracy from those logits.

Register a new method with ``@register("name")``. ``sc-da`` lives in
``edge_emulator/adapt/scda.py`` and is imported here when present.
"""

from __future__ import annotations

from typing import Callable

from .config import AdaptConfig

METHODS: dict[str, Callable] = {}


def register(name: str) -> Callable[[Callable], Callable]:
    def deco(fn: Callable) -> Callable:
        METHODS[name] = fn
        return fn

    return deco


def available_methods() -> list[str]:
    return list(METHODS)


from . import methods as _methods  # noqa: E402,F401  (registers test-d, dann, dasein-s1, dasein)

try:  # the GAN baseline, written separately
    from . import scda as _scda  # noqa: F401
except ModuleNotFoundError as _exc:
    if _exc.name != f"{__name__}.scda":
        raise

from .run import run_adapt, run_adapt_job  # noqa: E402

__all__ = ["AdaptConfig", "METHODS", "register", "available_methods", "run_adapt", "run_adapt_job"]

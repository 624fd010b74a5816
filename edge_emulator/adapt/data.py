"""The unlabeled view of a target domain: what an adaptation method may read in training."""

from __future__ import annotations

import torch


class UnlabeledSet:
    """Wraps a FeatureSet / ViewSet so that training code cannot read the target labels.

    ``len``, ``batch(idx) -> x`` (features ``[B, K, a_in]`` or views), ``.x`` for a FeatureSet,
    ``.paths``, ``.domain``, ``.classes``, ``.kind``. There is no ``.y``.
    """

    def __init__(self, data) -> None:
        if isinstance(data, UnlabeledSet):
            data = data._data
        self._data = data
        self.kind = getattr(data, "kind", "features")
        self.domain = getattr(data, "domain", "target")
        self.classes = list(getattr(data, "classes", []))
        self.paths = list(getattr(data, "paths", []) or [])

    @property
    def x(self) -> torch.Tensor:
        return self._data.x

    def __len__(self) -> int:
        return len(self._data)

    def batch(self, idx: torch.Tensor) -> torch.Tensor:
        if self.kind == "features":
            return self._data.x[idx]
        return self._data.batch(idx)[0]


def unlabeled(data) -> UnlabeledSet:
    return data if isinstance(data, UnlabeledSet) else UnlabeledSet(data)

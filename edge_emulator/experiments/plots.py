"""PNG plots of the experiments (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


MARKERS = {"test-d": "v", "sc-da": "x", "dann": "s", "dasein-s1": "^", "dasein": "o", "dasein-paper": "D",
           "ideal": "*"}
LABELS = {"test-d": "Test-d", "sc-da": "SC-DA", "dann": "DANN", "dasein-s1": "DASEIN-S1", "dasein": "DASEIN",
          "dasein-paper": "DASEIN (paper KD)", "ideal": "ideal (CR 1, no SNR change)"}


def plot_lines(panels: dict[str, dict[str, tuple[Sequence[float], Sequence[float], Sequence[float] | None]]],
               path: Path, xlabel: str, ylabel: str = "target accuracy (%)", title: str = "") -> Path:
    """panels: {panel title: {series: (x, y, yerr or None)}} -> one subplot per panel."""
    plt = _plt()
    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 4.2), squeeze=False)
    for ax, (ptitle, series) in zip(axes[0], panels.items()):
        for name, (x, y, err) in series.items():
            style = "--" if name == "ideal" else "-"
            ax.errorbar(x, y, yerr=err, marker=MARKERS.get(name, "o"), linestyle=style, capsize=3,
                        label=LABELS.get(name, name))
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(ptitle)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_curves(histories: dict[str, list[dict]], path: Path, title: str = "") -> Path:
    """Training loss and the LMMD estimate (alignment) per epoch for each named history (like the paper's Fig. trend)."""
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10.5, 4.0))
    for name, hist in histories.items():
        ep = np.arange(1, len(hist) + 1)
        a1.plot(ep, [r.get("loss", np.nan) for r in hist], label=LABELS.get(name, name))
        est = [(i + 1, r["lmmd_estimate"]) for i, r in enumerate(hist) if "lmmd_estimate" in r]
        if est:
            a2.plot(*zip(*est), label=LABELS.get(name, name))
        stages = [r.get("stage") for r in hist]
        if "s2" in stages:
            b = stages.index("s2")
            for ax in (a1, a2):
                ax.axvline(b + 0.5, color="gray", linestyle=":", linewidth=1)
    a1.set_xlabel("epoch"), a1.set_ylabel("training loss"), a1.set_yscale("log"), a1.grid(alpha=0.3)
    a2.set_xlabel("epoch"), a2.set_ylabel("LMMD estimate (no i=j terms)"), a2.grid(alpha=0.3)
    a1.legend(fontsize=8), a2.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_tsne(embeddings: dict[str, tuple[np.ndarray, np.ndarray]], classes: Sequence[str], path: Path,
              title: str = "") -> Path:
    """embeddings: {panel: (xy [N, 2], labels [N])}: one scatter per panel, colour = class."""
    plt = _plt()
    n = len(embeddings)
    fig, axes = plt.subplots(1, n, figsize=(5.0 * n, 4.6), squeeze=False)
    cmap = plt.get_cmap("tab10")
    for ax, (ptitle, (xy, lab)) in zip(axes[0], embeddings.items()):
        for c in range(len(classes)):
            m = lab == c
            ax.scatter(xy[m, 0], xy[m, 1], s=6, color=cmap(c % 10), label=classes[c])
        ax.set_title(ptitle)
        ax.set_xticks([]), ax.set_yticks([])
    axes[0][-1].legend(fontsize=7, markerscale=2, loc="best")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)

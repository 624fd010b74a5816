"""Multi-domain image folders (PACS, VLCS, Office-Home, Office-31) and a robust RGB loader.

Supported layouts (detected per domain)::

    ROOT/<domain>/<class>/<image>            PACS, VLCS, Office-Home, the built-in dataset
    ROOT/<domain>/images/<class>/<image>     Office-31 (a single ``images`` level)

Images are found by extension (jpg, jpeg, png, bmp, gif, webp, tif, tiff; case-insensitive),
recursively inside each class folder; hidden files and folders (names starting with ``.``) are
ignored, and so are loose files directly under ``ROOT`` or ``ROOT/<domain>``. Every domain must
hold the same class folders; classes are sorted and the label of a sample is the index of its
class in :attr:`MultiDomainImageFolder.classes`.

All problems with the folder structure raise :class:`DatasetError` with a one-line message.
Problems with the *content* of a single image never raise: :func:`load_rgb` returns ``None`` and
emits an :class:`ImageLoadWarning`.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
from PIL import Image

__all__ = [
    "IMAGE_EXTENSIONS",
    "DatasetError",
    "ImageLoadWarning",
    "MultiDomainImageFolder",
    "load_rgb",
]

IMAGE_EXTENSIONS: frozenset[str] = frozenset(
    {".jpg", ".jpeg", ".png", ".bmp", ".gif", ".webp", ".tif", ".tiff"}
)


class DatasetError(ValueError):
    """A dataset folder is missing or malformed (one-line message)."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


class ImageLoadWarning(UserWarning):
    """An image file could not be read; :func:`load_rgb` returned ``None``."""


def _hidden(name: str) -> bool:
    return name.startswith(".")


def _natural_key(text: str) -> tuple:
    """Sort key that orders ``img2`` before ``img10``; ties broken by the plain string."""
    parts = re.split(r"(\d+)", text)
    return tuple((0, int(p), "") if p.isdigit() else (1, 0, p.lower()) for p in parts), text


def _is_image(path: Path) -> bool:
    return path.suffix.lower() in IMAGE_EXTENSIONS and not _hidden(path.name)


def _subdirs(path: Path) -> list[Path]:
    return sorted(
        (p for p in path.iterdir() if p.is_dir() and not _hidden(p.name)),
        key=lambda p: p.name,
    )


def _class_images(class_dir: Path) -> list[Path]:
    found: list[Path] = []
    for p in class_dir.rglob("*"):
        rel = p.relative_to(class_dir)
        if any(_hidden(part) for part in rel.parts):
            continue
        if p.is_file() and _is_image(p):
            found.append(p)
    found.sort(key=lambda p: _natural_key(p.relative_to(class_dir).as_posix()))
    return found


class MultiDomainImageFolder:
    """Index of ``ROOT/<domain>/[images/]<class>/<image>``.

    Parameters
    ----------
    root:
        The dataset folder; every non-hidden sub-folder is a domain.
    domains:
        Optional subset of domains to index (the class check runs only over these).
    """

    def __init__(self, root: str | Path, domains: list[str] | None = None) -> None:
        root = Path(root).expanduser()
        if not root.exists():
            raise DatasetError(f"dataset root '{root}' does not exist")
        if not root.is_dir():
            raise DatasetError(f"dataset root '{root}' is not a directory")
        self._root = root.resolve()

        available = [p.name for p in _subdirs(self._root)]
        if not available:
            raise DatasetError(f"dataset root '{root}' contains no domain folders")
        if domains is None:
            chosen = available
        else:
            if isinstance(domains, str):
                domains = [domains]
            chosen = []
            for d in domains:
                if d not in available:
                    raise DatasetError(
                        f"unknown domain '{d}' in '{root}'; available: {', '.join(available)}"
                    )
                if d not in chosen:
                    chosen.append(d)
            if not chosen:
                raise DatasetError(f"no domains selected in '{root}'; available: {', '.join(available)}")
            chosen.sort()
        self._domains: list[str] = chosen

        # domain -> class name -> folder
        class_dirs: dict[str, dict[str, Path]] = {}
        for d in self._domains:
            ddir = self._root / d
            subs = _subdirs(ddir)
            if len(subs) == 1 and subs[0].name.lower() == "images":  # Office-31
                ddir = subs[0]
                subs = _subdirs(ddir)
            if not subs:
                raise DatasetError(f"domain '{d}' has no class folders")
            class_dirs[d] = {p.name: p for p in subs}

        all_classes = sorted(set().union(*(set(c) for c in class_dirs.values())))
        missing = {
            d: sorted(set(all_classes) - set(c)) for d, c in class_dirs.items() if set(c) != set(all_classes)
        }
        if missing:
            where = "; ".join(f"'{d}' lacks {', '.join(m)}" for d, m in missing.items())
            raise DatasetError(f"class sets differ between domains: {where}")
        self._classes: list[str] = all_classes

        self._samples: dict[str, list[tuple[Path, int]]] = {}
        for d in self._domains:
            items: list[tuple[Path, int]] = []
            for label, cname in enumerate(self._classes):
                images = _class_images(class_dirs[d][cname])
                if not images:
                    raise DatasetError(f"domain '{d}' class '{cname}' has no images")
                items.extend((p, label) for p in images)
            self._samples[d] = items

    # ------------------------------------------------------------------ accessors
    @property
    def root(self) -> Path:
        return self._root

    @property
    def domains(self) -> list[str]:
        return list(self._domains)

    @property
    def classes(self) -> list[str]:
        return list(self._classes)

    @property
    def num_classes(self) -> int:
        return len(self._classes)

    def _check(self, domain: str) -> None:
        if domain not in self._samples:
            raise DatasetError(
                f"unknown domain '{domain}' in '{self._root}'; available: {', '.join(self._domains)}"
            )

    def samples(self, domain: str) -> list[tuple[Path, int]]:
        """``(path, label)`` pairs of ``domain``, ordered by class then natural file name."""
        self._check(domain)
        return list(self._samples[domain])

    def labels(self, domain: str) -> np.ndarray:
        """Labels of :meth:`samples` as an int64 array."""
        self._check(domain)
        return np.asarray([y for _, y in self._samples[domain]], dtype=np.int64)

    def counts(self, domain: str) -> dict[str, int]:
        """Images per class of ``domain`` (in class order)."""
        self._check(domain)
        out = {c: 0 for c in self._classes}
        for _, y in self._samples[domain]:
            out[self._classes[y]] += 1
        return out

    def __len__(self) -> int:
        return sum(len(s) for s in self._samples.values())

    def __repr__(self) -> str:
        sizes = ", ".join(f"{d}={len(self._samples[d])}" for d in self._domains)
        return f"MultiDomainImageFolder('{self._root}', classes={len(self._classes)}, {sizes})"


# ---------------------------------------------------------------------- loading

_INT_MODES = {"I", "I;16", "I;16B", "I;16L", "I;16N", "I;16S"}


def _to_8bit(img: Image.Image) -> Image.Image:
    """Convert high-bit-depth single-channel images (16-bit, 32-bit int, float) to ``L``."""
    arr = np.asarray(img)
    if img.mode == "F":
        a = arr.astype(np.float64)
        hi = float(np.nanmax(a)) if a.size else 0.0
        a = a * 255.0 if hi <= 1.0 else a
    else:
        a = arr.astype(np.float64)
        hi = float(a.max()) if a.size else 0.0
        if img.mode.startswith("I;16") or 255 < hi <= 65535:
            a = a / 257.0  # full 16-bit range onto 0..255
    a = np.nan_to_num(a, nan=0.0)
    return Image.fromarray(np.clip(np.rint(a), 0, 255).astype(np.uint8), mode="L")


def load_rgb(path: str | Path) -> Image.Image | None:
    """Open ``path`` as an 8-bit RGB ``PIL.Image``; ``None`` (plus a warning) if it can't be read.

    Greyscale, palette, CMYK, 16-bit and float images are converted; images with transparency
    (RGBA, LA, palette + transparency) are composited onto white. For animated files the first
    frame is used. Corrupt, truncated, empty or non-image files never raise: an
    :class:`ImageLoadWarning` is emitted and ``None`` returned.
    """
    path = Path(path)
    try:
        with Image.open(path) as im:
            im.load()
            if im.mode in _INT_MODES or im.mode == "F":
                return _to_8bit(im).convert("RGB")
            if im.mode == "P" and "transparency" in im.info:
                im = im.convert("RGBA")
            if im.mode in ("RGBA", "LA", "PA", "RGBa", "La"):
                rgba = im.convert("RGBA")
                canvas = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
                canvas.alpha_composite(rgba)
                return canvas.convert("RGB")
            return im.convert("RGB")
    except Exception as exc:  # noqa: BLE001 - any bad content -> None, by contract
        reason = " ".join(f"{type(exc).__name__}: {exc}".split())
        msg = f"cannot read image '{path}': {reason}"
        warnings.warn(msg, ImageLoadWarning, stacklevel=2)
        return None

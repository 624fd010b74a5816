"""The built-in default dataset: six shape classes in three visually different domains.

The package generates it itself (numpy + PIL ``ImageDraw`` primitives only; no downloads, no
fonts), deterministically: image ``i`` of class ``c`` in domain ``d`` is drawn from
``numpy.random.default_rng([seed, d, c, i])``, so it is the same for every ``per_class`` and on
every machine. Layout ``ROOT/<domain>/<class>/<i>.png`` (224x224 RGB PNG), readable by
:class:`~edge_emulator.data.folder.MultiDomainImageFolder`, plus ``ROOT/manifest.json``.

Classes (:data:`BUILTIN_CLASSES`): ``circle``, ``cross`` (plus sign), ``ring`` (annulus),
``square``, ``star`` (five points), ``triangle`` (equilateral). In every domain each object gets a
random centre, radius (0.21-0.36 of the image side, the whole object stays inside), rotation
(0-360 degrees) and colour drawn from the domain's palette.

Domains (:data:`BUILTIN_DOMAINS`), the analogue of Office-31's Amazon / DSLR / Webcam shift:

``render``
    Clean product-style renders. Plain light background (near-white, faint tint, soft vertical
    gradient); the object drawn anti-aliased (2x supersampled) in a saturated colour (HSV
    saturation 0.75-1, value 0.75-1) with a soft blurred drop shadow. No noise.
``clutter``
    The same objects in cluttered scenes. Background: two-colour stripes at a random angle and
    period (9-26 px), a smooth low-frequency colour field, 8-16 random blobs (ellipses,
    rectangles, thick line segments, each smaller than the object) and mild pixel noise. The object
    uses a different, muted/earthy palette (saturation 0.25-0.6, value 0.35-0.85), a dark or light
    outline (3-5 px) and its own fine-grained texture (dots).
``webcam``
    Cheap low-resolution camera. The scene (dim, low-saturation background, moderately saturated
    object, no anti-aliasing) is drawn at 48-64 px, upscaled bilinearly to 224 px, blurred
    (Gaussian, radius 1-2 px), given a random colour cast (per-channel gains, warm / cold / green),
    low contrast (0.45-0.65 around the mean, with a brightness offset), vignetting, and strong
    sensor noise (per-pixel Gaussian, sigma 12-20, plus blotchy low-resolution chroma noise).

A source-trained classifier loses clear accuracy across these domains (background, palette,
texture and resolution all change), yet every class stays recognisable by its outline.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import time
from functools import lru_cache
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFilter

from .folder import DatasetError

__all__ = [
    "BUILTIN_CLASSES",
    "BUILTIN_DOMAINS",
    "BUILTIN_VERSION",
    "builtin_root",
    "contact_sheet",
    "generate_builtin",
    "render_image",
]

BUILTIN_VERSION = 1
BUILTIN_CLASSES: tuple[str, ...] = ("circle", "cross", "ring", "square", "star", "triangle")
BUILTIN_DOMAINS: tuple[str, ...] = ("clutter", "render", "webcam")
MANIFEST = "manifest.json"
_KIND = "edge_emulator-builtin"


# ----------------------------------------------------------------------------- geometry
def _shape_polys(shape: str, cx: float, cy: float, r: float, theta: float) -> list[list[tuple]]:
    """Polygons (list of point lists) approximating ``shape``; only for the polygonal shapes."""

    def rot(pts: list[tuple[float, float]]) -> list[tuple[float, float]]:
        c, s = math.cos(theta), math.sin(theta)
        return [(cx + r * (x * c - y * s), cy + r * (x * s + y * c)) for x, y in pts]

    if shape == "square":
        a = 0.8  # half side; corners at radius 1.13 r
        return [rot([(-a, -a), (a, -a), (a, a), (-a, a)])]
    if shape == "triangle":
        return [rot([(math.cos(t), math.sin(t)) for t in (-math.pi / 2 + k * 2 * math.pi / 3 for k in range(3))])]
    if shape == "star":
        pts = []
        for k in range(10):
            rad = 1.05 if k % 2 == 0 else 0.42
            t = -math.pi / 2 + k * math.pi / 5
            pts.append((rad * math.cos(t), rad * math.sin(t)))
        return [rot(pts)]
    if shape == "cross":
        w, L = 0.3, 1.0
        pts = [(-w, -L), (w, -L), (w, -w), (L, -w), (L, w), (w, w), (w, L), (-w, L), (-w, w), (-L, w), (-L, -w), (-w, -w)]
        return [rot(pts)]
    raise ValueError(shape)


def _draw_shape(draw: ImageDraw.ImageDraw, shape: str, cx: float, cy: float, r: float,
                theta: float, fill: int | tuple = 255, hole: int | tuple = 0) -> None:
    """Fill ``shape`` onto ``draw`` (``hole`` is the ring's inner colour)."""
    if shape == "circle":
        draw.ellipse((cx - r, cy - r, cx + r, cy + r), fill=fill)
    elif shape == "ring":
        draw.ellipse((cx - r, cy - r, cx + r, cy + r), fill=fill)
        ri = 0.55 * r
        draw.ellipse((cx - ri, cy - ri, cx + ri, cy + ri), fill=hole)
    else:
        for poly in _shape_polys(shape, cx, cy, r, theta):
            draw.polygon(poly, fill=fill)


def _outline_shape(draw: ImageDraw.ImageDraw, shape: str, cx: float, cy: float, r: float,
                   theta: float, width: int, fill: int = 255) -> None:
    """Draw the outline of ``shape`` (``width`` px) onto ``draw``."""
    if shape in ("circle", "ring"):
        draw.ellipse((cx - r, cy - r, cx + r, cy + r), outline=fill, width=width)
        if shape == "ring":
            ri = 0.55 * r
            draw.ellipse((cx - ri, cy - ri, cx + ri, cy + ri), outline=fill, width=width)
        return
    for poly in _shape_polys(shape, cx, cy, r, theta):
        draw.line(poly + [poly[0], poly[1]], fill=fill, width=width, joint="curve")


def _mask(shape: str, size: int, cx: float, cy: float, r: float, theta: float, ss: int = 2,
          outline: int = 0) -> tuple[Image.Image, Image.Image | None]:
    """Anti-aliased ``L`` masks (fill, outline-or-None) by ``ss``-times supersampling."""
    big = size * ss
    m = Image.new("L", (big, big), 0)
    _draw_shape(ImageDraw.Draw(m), shape, cx * ss, cy * ss, r * ss, theta)
    fill = m.resize((size, size), Image.Resampling.BOX) if ss > 1 else m
    edge = None
    if outline:
        e = Image.new("L", (big, big), 0)
        _outline_shape(ImageDraw.Draw(e), shape, cx * ss, cy * ss, r * ss, theta, outline * ss)
        edge = e.resize((size, size), Image.Resampling.BOX) if ss > 1 else e
    return fill, edge


def _hsv(h: float, s: float, v: float) -> tuple[int, int, int]:
    i = int(h * 6.0) % 6
    f = h * 6.0 - math.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    rgb = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
    return tuple(int(round(255 * c)) for c in rgb)  # type: ignore[return-value]


def _geometry(rng: np.random.Generator, size: int) -> tuple[float, float, float, float]:
    r = size * rng.uniform(0.21, 0.36)
    extent = 1.15 * r  # the square's corners reach 1.13 r
    lo, hi = extent + 2, size - extent - 2
    cx, cy = rng.uniform(lo, hi, size=2)
    theta = rng.uniform(0, 2 * math.pi)
    return float(cx), float(cy), float(r), float(theta)


@lru_cache(maxsize=8)
def _grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Read-only pixel coordinate grids ``(yy, xx)`` (float32)."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    yy.flags.writeable = False
    xx.flags.writeable = False
    return yy, xx


@lru_cache(maxsize=8)
def _radius2(size: int) -> np.ndarray:
    """Squared distance from the centre, 0 in the middle and 0.5 in the corners."""
    yy, xx = _grid(size)
    yy, xx = yy / (size - 1) - 0.5, xx / (size - 1) - 0.5
    r2 = xx * xx + yy * yy
    r2.flags.writeable = False
    return r2


# ----------------------------------------------------------------------------- domains
def _render(shape: str, rng: np.random.Generator, size: int) -> Image.Image:
    cx, cy, r, theta = _geometry(rng, size)
    colour = _hsv(rng.uniform(), rng.uniform(0.75, 1.0), rng.uniform(0.75, 1.0))
    base = np.array(_hsv(rng.uniform(), rng.uniform(0.0, 0.08), rng.uniform(0.9, 0.99)), np.float32)
    ramp = np.linspace(1.0, rng.uniform(0.86, 0.97), size, dtype=np.float32)[:, None, None]
    bg = Image.fromarray(np.clip(base[None, None, :] * ramp, 0, 255).astype(np.uint8).repeat(size, 1))
    fill, _ = _mask(shape, size, cx, cy, r, theta)
    # soft drop shadow, offset down-right
    off = size * rng.uniform(0.015, 0.035)
    shadow = Image.new("L", (size, size), 0)
    shadow.paste(fill, (int(round(off)), int(round(off))))
    shadow = shadow.filter(ImageFilter.GaussianBlur(size * 0.018)).point(lambda v: int(v * 0.35))
    bg = Image.composite(Image.new("RGB", (size, size), (40, 40, 40)), bg, shadow)
    return Image.composite(Image.new("RGB", (size, size), colour), bg, fill)


def _clutter_background(rng: np.random.Generator, size: int) -> Image.Image:
    c1 = np.array(_hsv(rng.uniform(), rng.uniform(0.3, 0.9), rng.uniform(0.35, 0.9)), np.float32)
    c2 = np.array(_hsv(rng.uniform(), rng.uniform(0.3, 0.9), rng.uniform(0.35, 0.9)), np.float32)
    ang = rng.uniform(0, math.pi)
    period = rng.uniform(9, 26)
    yy, xx = _grid(size)
    phase = (xx * math.cos(ang) + yy * math.sin(ang)) % period
    stripes = (phase < period * rng.uniform(0.35, 0.65)).astype(np.float32)[..., None]
    img = c1 * stripes + c2 * (1 - stripes)
    low = rng.uniform(-70, 70, size=(6, 6, 3)).astype(np.float32)
    low_img = np.asarray(
        Image.fromarray(np.clip(low + 128, 0, 255).astype(np.uint8)).resize((size, size), Image.Resampling.BICUBIC),
        np.float32,
    ) - 128.0
    img = np.clip(img + low_img, 0, 255).astype(np.uint8)
    bg = Image.fromarray(img)
    draw = ImageDraw.Draw(bg)
    for _ in range(int(rng.integers(8, 17))):
        col = _hsv(rng.uniform(), rng.uniform(0.2, 1.0), rng.uniform(0.15, 1.0))
        x, y = rng.uniform(-10, size + 10, size=2)
        w, h = size * rng.uniform(0.03, 0.16, size=2)
        kind = rng.integers(3)
        if kind == 0:
            draw.ellipse((x - w, y - h * 0.6, x + w, y + h * 0.6), fill=col)
        elif kind == 1:
            draw.rectangle((x - w, y - h * 0.5, x + w * 0.5, y + h), fill=col)
        else:
            a = rng.uniform(0, math.pi)
            L = size * rng.uniform(0.1, 0.3)
            draw.line((x, y, x + L * math.cos(a), y + L * math.sin(a)), fill=col, width=int(rng.integers(2, 7)))
    return bg


def _clutter(shape: str, rng: np.random.Generator, size: int) -> Image.Image:
    cx, cy, r, theta = _geometry(rng, size)
    bg = _clutter_background(rng, size)
    hue = rng.uniform()
    colour = np.array(_hsv(hue, rng.uniform(0.25, 0.6), rng.uniform(0.35, 0.85)), np.float32)
    width = max(1, int(round(size * rng.uniform(0.013, 0.022))))
    fill, edge = _mask(shape, size, cx, cy, r, theta, outline=width)
    # object texture: fine dots of a lighter / darker shade
    dots = (rng.random((size, size)) < 0.12).astype(np.float32)[..., None]
    shade = rng.choice([-1.0, 1.0]) * rng.uniform(25, 50)
    tex = np.clip(colour[None, None, :] + shade * dots, 0, 255).astype(np.uint8)
    img = Image.composite(Image.fromarray(tex), bg, fill)
    lum = 0.299 * colour[0] + 0.587 * colour[1] + 0.114 * colour[2]
    line = (15, 15, 20) if lum > 110 else (235, 235, 225)
    assert edge is not None
    img = Image.composite(Image.new("RGB", (size, size), line), img, edge)
    arr = np.asarray(img, np.int16) + rng.integers(-10, 11, size=(size, size, 3), dtype=np.int16)
    return Image.fromarray(np.clip(arr, 0, 255).astype(np.uint8))


_CASTS = np.array([[1.18, 1.0, 0.78], [0.82, 0.97, 1.2], [0.9, 1.15, 0.85], [1.1, 0.9, 1.05]], np.float32)


def _webcam(shape: str, rng: np.random.Generator, size: int) -> Image.Image:
    low = int(round(size * rng.uniform(48 / 224, 64 / 224)))
    low = max(low, 16)
    cx, cy, r, theta = _geometry(rng, low)
    bg_col = _hsv(rng.uniform(), rng.uniform(0.0, 0.25), rng.uniform(0.35, 0.65))
    colour = _hsv(rng.uniform(), rng.uniform(0.45, 0.85), rng.uniform(0.55, 0.95))
    small = Image.new("RGB", (low, low), bg_col)
    _draw_shape(ImageDraw.Draw(small), shape, cx, cy, r, theta, fill=colour, hole=bg_col)
    img = small.resize((size, size), Image.Resampling.BILINEAR)
    img = img.filter(ImageFilter.GaussianBlur(size / 224 * rng.uniform(1.0, 2.0)))
    a = np.asarray(img, np.float32)
    gains = _CASTS[rng.integers(len(_CASTS))] * rng.uniform(0.93, 1.07, size=3).astype(np.float32)
    a = a * gains
    contrast = rng.uniform(0.45, 0.65)
    mean = a.mean()
    a = mean + (a - mean) * contrast + rng.uniform(-15, 20)
    vign = 1.0 - rng.uniform(0.25, 0.45) * 2 * _radius2(size)
    a = a * vign[..., None]
    chroma = rng.normal(0, 9, size=(low // 2, low // 2, 3)).astype(np.float32)
    chroma_up = np.asarray(
        Image.fromarray(np.clip(chroma + 128, 0, 255).astype(np.uint8)).resize((size, size), Image.Resampling.BILINEAR),
        np.float32,
    ) - 128.0
    sigma = rng.uniform(12, 20)
    a = a + chroma_up + rng.standard_normal((size, size, 3), dtype=np.float32) * sigma
    return Image.fromarray(np.clip(a + 0.5, 0, 255).astype(np.uint8))


_RENDERERS = {"render": _render, "clutter": _clutter, "webcam": _webcam}
# zlib level per domain: noisy images barely compress, so don't spend time trying
_PNG_LEVEL = {"render": 6, "clutter": 0, "webcam": 0}


def render_image(domain: str, cls: str, index: int, seed: int = 0, size: int = 224) -> Image.Image:
    """Image ``index`` of class ``cls`` in ``domain``: what :func:`generate_builtin` writes."""
    if domain not in _RENDERERS:
        raise DatasetError(f"unknown built-in domain '{domain}'; available: {', '.join(BUILTIN_DOMAINS)}")
    if cls not in BUILTIN_CLASSES:
        raise DatasetError(f"unknown built-in class '{cls}'; available: {', '.join(BUILTIN_CLASSES)}")
    d, c = BUILTIN_DOMAINS.index(domain), BUILTIN_CLASSES.index(cls)
    rng = np.random.default_rng([int(seed), d, c, int(index)])
    return _RENDERERS[domain](cls, rng, int(size))


# ----------------------------------------------------------------------------- on disk
def _manifest(per_class: int, seed: int, size: int) -> dict:
    return {
        "kind": _KIND,
        "version": BUILTIN_VERSION,
        "per_class": int(per_class),
        "seed": int(seed),
        "size": int(size),
        "domains": list(BUILTIN_DOMAINS),
        "classes": list(BUILTIN_CLASSES),
    }


def _read_manifest(root: Path) -> dict | None:
    try:
        return json.loads((root / MANIFEST).read_text())
    except (OSError, ValueError):
        return None


def _complete(root: Path, expected: dict) -> bool:
    """True when ``root`` holds a finished copy generated with ``expected`` parameters."""
    found = _read_manifest(root)
    if not isinstance(found, dict) or any(found.get(k) != v for k, v in expected.items()):
        return False
    n = expected["per_class"]
    for d in expected["domains"]:
        for c in expected["classes"]:
            folder = root / d / c
            if not (folder / f"{n - 1}.png").is_file():
                return False
    return True


def _ours_or_empty(root: Path) -> bool:
    if not root.is_dir():
        return False
    found = _read_manifest(root)
    if isinstance(found, dict) and found.get("kind") == _KIND:
        return True
    return not any(root.iterdir())


def generate_builtin(root: str | Path, per_class: int = 60, seed: int = 0, size: int = 224) -> Path:
    """Write the built-in dataset to ``root`` (atomically) and return ``root``.

    Nothing is done when ``root`` already holds a complete copy with the same parameters
    (``manifest.json``). A different or incomplete copy is replaced; a non-empty folder that is
    not a built-in dataset is never overwritten (:class:`DatasetError`).
    """
    if int(per_class) != per_class or per_class < 1:
        raise DatasetError(f"per_class must be a positive integer, got {per_class!r}")
    if int(size) != size or size < 32:
        raise DatasetError(f"size must be an integer >= 32, got {size!r}")
    root = Path(root).expanduser()
    expected = _manifest(per_class, seed, size)
    if _complete(root, expected):
        return root
    if root.exists() and not _ours_or_empty(root):
        raise DatasetError(f"refusing to overwrite '{root}': it exists and is not a built-in dataset")
    root.parent.mkdir(parents=True, exist_ok=True)

    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.tmp-", dir=root.parent))
    try:
        t0 = time.perf_counter()
        for domain in BUILTIN_DOMAINS:
            level = _PNG_LEVEL[domain]
            for cls in BUILTIN_CLASSES:
                folder = tmp / domain / cls
                folder.mkdir(parents=True)
                for i in range(per_class):
                    render_image(domain, cls, i, seed, size).save(folder / f"{i}.png", compress_level=level)
        info = dict(expected, count=len(BUILTIN_DOMAINS) * len(BUILTIN_CLASSES) * per_class,
                    seconds=round(time.perf_counter() - t0, 2))
        (tmp / MANIFEST).write_text(json.dumps(info, indent=2) + "\n")
        _install(tmp, root, expected)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return root


def _install(tmp: Path, root: Path, expected: dict) -> None:
    """Move the finished ``tmp`` to ``root``, replacing a stale copy; tolerate a racing writer."""
    for _ in range(3):
        try:
            os.replace(tmp, root)  # atomic; fails when root is a non-empty directory
            return
        except OSError:
            if _complete(root, expected):  # another process finished first
                return
            if not _ours_or_empty(root):
                raise DatasetError(f"refusing to overwrite '{root}': it exists and is not a built-in dataset")
            trash = Path(tempfile.mkdtemp(prefix=f".{root.name}.old-", dir=root.parent))
            try:
                os.replace(root, trash / "old")
            except OSError:
                pass
            shutil.rmtree(trash, ignore_errors=True)
    raise DatasetError(f"could not install the built-in dataset at '{root}'")


def cache_dir() -> Path:
    """``$EDGE_EMU_CACHE`` or ``~/.cache/edge_emulator``."""
    env = os.environ.get("EDGE_EMU_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "edge_emulator"


def builtin_root(per_class: int = 60) -> Path:
    """The cached built-in dataset ``<cache>/builtin-v1-<per_class>``, generated when missing."""
    root = cache_dir() / f"builtin-v{BUILTIN_VERSION}-{int(per_class)}"
    return generate_builtin(root, per_class=per_class, seed=0, size=224)


def contact_sheet(root: str | Path | None = None, per_domain: int = 6, thumb: int = 112,
                  seed: int = 0) -> Image.Image:
    """A grid image: one row per domain, ``per_domain`` images cycling through the classes.

    Reads from ``root`` when given (a generated copy), else renders in memory.
    """
    rows = []
    for domain in BUILTIN_DOMAINS:
        row = []
        for j in range(per_domain):
            cls = BUILTIN_CLASSES[j % len(BUILTIN_CLASSES)]
            i = j // len(BUILTIN_CLASSES)
            if root is not None:
                with Image.open(Path(root) / domain / cls / f"{i}.png") as im:
                    img = im.convert("RGB")
            else:
                img = render_image(domain, cls, i, seed)
            row.append(img.resize((thumb, thumb), Image.Resampling.BILINEAR))
        rows.append(row)
    pad = 4
    sheet = Image.new("RGB", (per_domain * (thumb + pad) + pad, len(rows) * (thumb + pad) + pad), (255, 255, 255))
    for r_i, row in enumerate(rows):
        for c_i, img in enumerate(row):
            sheet.paste(img, (pad + c_i * (thumb + pad), pad + r_i * (thumb + pad)))
    return sheet

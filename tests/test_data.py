"""Tests for edge_emulator.data: folders, loading, splits and the built-in dataset."""

from __future__ import annotations

import io
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from edge_emulator.data import (
    BUILTIN_CLASSES,
    BUILTIN_DOMAINS,
    DatasetError,
    ImageLoadWarning,
    MultiDomainImageFolder,
    builtin_root,
    contact_sheet,
    generate_builtin,
    load_rgb,
    render_image,
    split_indices,
    stratified_split,
)

PACS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "PACS"


# ----------------------------------------------------------------------------- helpers
def _png(path: Path, size=(8, 8), colour=(200, 10, 10), mode="RGB") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new(mode, size, colour if mode == "RGB" else 128).save(path)
    return path


def _tree(root: Path, layout: dict[str, dict[str, int]], images_level: bool = False) -> Path:
    for domain, classes in layout.items():
        base = root / domain / "images" if images_level else root / domain
        for cls, n in classes.items():
            (base / cls).mkdir(parents=True, exist_ok=True)
            for i in range(n):
                _png(base / cls / f"img{i}.png")
    return root


def _one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert "\n" not in msg and msg
    return msg


# ----------------------------------------------------------------------------- folder layout
def test_pacs_like_layout(tmp_path):
    root = _tree(tmp_path / "ds", {"photo": {"dog": 3, "cat": 2}, "art": {"dog": 1, "cat": 4}})
    # noise that must be ignored
    (root / "README.txt").write_text("hi")
    (root / ".hidden_domain" / "dog").mkdir(parents=True)
    (root / "photo" / "dog" / ".DS_Store").write_bytes(b"\0\1")
    _png(root / "photo" / "dog" / ".hidden.png")
    (root / "photo" / "dog" / "notes.txt").write_text("x")
    _png(root / "photo" / "dog" / ".cache" / "x.png")
    _png(root / "photo" / "dog" / "img10.PNG")  # upper-case extension
    Image.new("RGB", (8, 8)).save(root / "photo" / "dog" / "pic.JPEG", format="JPEG")

    ds = MultiDomainImageFolder(root)
    assert ds.root == root.resolve()
    assert ds.domains == ["art", "photo"]
    assert ds.classes == ["cat", "dog"]
    assert ds.counts("photo") == {"cat": 2, "dog": 5}
    assert ds.counts("art") == {"cat": 4, "dog": 1}
    samples = ds.samples("photo")
    assert [y for _, y in samples] == [0, 0, 1, 1, 1, 1, 1]
    assert [p.name for p, _ in samples if p.parent.name == "dog"] == [
        "img0.png", "img1.png", "img2.png", "img10.PNG", "pic.JPEG"
    ]
    assert all(p.is_file() for p, _ in samples)
    assert samples == MultiDomainImageFolder(root).samples("photo")  # deterministic
    assert ds.labels("art").tolist() == [0, 0, 0, 0, 1]
    assert len(ds) == 12


def test_office31_layout(tmp_path):
    root = _tree(tmp_path / "office31", {"amazon": {"mug": 2, "bike": 1}, "webcam": {"mug": 1, "bike": 3}},
                 images_level=True)
    ds = MultiDomainImageFolder(root)
    assert ds.domains == ["amazon", "webcam"]
    assert ds.classes == ["bike", "mug"]
    assert ds.counts("webcam") == {"bike": 3, "mug": 1}
    assert all(p.parent.parent.name == "images" for p, _ in ds.samples("amazon"))


def test_domain_subset_and_unknown_domain(tmp_path):
    root = _tree(tmp_path / "ds", {"a": {"x": 1}, "b": {"x": 1, "y": 1}, "c": {"x": 2}})
    ds = MultiDomainImageFolder(root, domains=["c", "a"])  # classes only compared within subset
    assert ds.domains == ["a", "c"] and ds.classes == ["x"]
    with pytest.raises(DatasetError) as exc:
        MultiDomainImageFolder(root, domains=["a", "zzz"])
    msg = _one_line(exc)
    assert "unknown domain 'zzz'" in msg and "a, b, c" in msg
    with pytest.raises(DatasetError, match="unknown domain 'b'"):
        ds.samples("b")


def test_empty_class_error(tmp_path):
    root = _tree(tmp_path / "ds", {"photo": {"dog": 2, "cat": 1}, "art": {"dog": 1, "cat": 1}})
    for p in (root / "art" / "cat").iterdir():
        p.unlink()
    (root / "art" / "cat" / "readme.txt").write_text("no images here")
    with pytest.raises(DatasetError) as exc:
        MultiDomainImageFolder(root)
    assert _one_line(exc) == "domain 'art' class 'cat' has no images"


def test_differing_class_sets_error(tmp_path):
    root = _tree(tmp_path / "ds", {"photo": {"dog": 1, "cat": 1, "cow": 1}, "art": {"dog": 1, "cat": 1},
                                   "sketch": {"dog": 1, "cow": 1, "cat": 1}})
    with pytest.raises(DatasetError) as exc:
        MultiDomainImageFolder(root)
    msg = _one_line(exc)
    assert "class sets differ" in msg and "'art' lacks cow" in msg
    assert "photo" not in msg and "sketch" not in msg


def test_root_errors(tmp_path):
    with pytest.raises(DatasetError) as exc:
        MultiDomainImageFolder(tmp_path / "nope")
    assert "does not exist" in _one_line(exc) and "nope" in str(exc.value)
    f = tmp_path / "file.txt"
    f.write_text("x")
    with pytest.raises(DatasetError, match="is not a directory"):
        MultiDomainImageFolder(f)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no domain folders"):
        MultiDomainImageFolder(tmp_path / "empty")
    (tmp_path / "flat" / "dom").mkdir(parents=True)
    with pytest.raises(DatasetError, match="domain 'dom' has no class folders"):
        MultiDomainImageFolder(tmp_path / "flat")
    assert issubclass(DatasetError, ValueError)


# ----------------------------------------------------------------------------- loading
def _jpeg_bytes(size=(64, 48)) -> bytes:
    rng = np.random.default_rng(0)
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(buf, "JPEG")
    return buf.getvalue()


@pytest.mark.parametrize(
    "name,content",
    [
        ("zero.jpg", b""),
        ("garbage.png", bytes(np.random.default_rng(1).integers(0, 256, 500, dtype=np.uint8))),
        ("truncated.jpg", _jpeg_bytes()[:300]),
        ("text.jpg", b"this is not an image\n"),
    ],
)
def test_bad_images_return_none_with_warning(tmp_path, name, content):
    p = tmp_path / name
    p.write_bytes(content)
    with pytest.warns(ImageLoadWarning, match="cannot read image"):
        assert load_rgb(p) is None


def test_missing_file_returns_none(tmp_path):
    with pytest.warns(ImageLoadWarning):
        assert load_rgb(tmp_path / "gone.png") is None


def test_good_jpeg_loads(tmp_path):
    p = tmp_path / "ok.jpg"
    p.write_bytes(_jpeg_bytes())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        img = load_rgb(p)
    assert img.mode == "RGB" and img.size == (64, 48)


def _save(tmp_path: Path, img: Image.Image, name: str, **kw) -> Path:
    p = tmp_path / name
    img.save(p, **kw)
    return p


def test_modes_convert_to_rgb(tmp_path):
    paths = {
        "L": _save(tmp_path, Image.new("L", (37, 19), 77), "grey.png"),
        "1": _save(tmp_path, Image.new("1", (5, 3), 1), "bw.png"),
        "P": _save(tmp_path, Image.new("RGB", (31, 17), (10, 200, 30)).convert("P"), "pal.gif"),
        "RGBA": _save(tmp_path, Image.new("RGBA", (13, 7), (255, 0, 0, 0)), "rgba.png"),
        "LA": _save(tmp_path, Image.new("LA", (9, 9), (0, 255)), "la.png"),
        "CMYK": _save(tmp_path, Image.new("CMYK", (11, 5), (0, 0, 0, 0)), "cmyk.jpg"),
        "I;16": _save(tmp_path, Image.fromarray(np.full((6, 10), 65535, np.uint16)), "deep.png"),
        "bmp": _save(tmp_path, Image.new("RGB", (3, 301), (1, 2, 3)), "odd.bmp"),
        "tif": _save(tmp_path, Image.new("RGB", (21, 2), (9, 9, 9)), "odd.TIF"),
        "webp": _save(tmp_path, Image.new("RGB", (16, 16), (90, 9, 9)), "w.webp"),
    }
    with Image.open(paths["P"]) as im:
        assert im.mode == "P"
    for key, p in paths.items():
        img = load_rgb(p)
        assert img is not None, key
        assert img.mode == "RGB", key
        with Image.open(p) as raw:
            assert img.size == raw.size, key
    assert np.asarray(load_rgb(paths["L"])).max() == 77
    assert np.asarray(load_rgb(paths["RGBA"])).min() == 255  # transparent -> white background
    assert np.asarray(load_rgb(paths["LA"])).max() == 0  # opaque black stays black
    assert np.asarray(load_rgb(paths["I;16"])).min() == 255  # 16-bit full scale -> 8-bit full scale


def test_16bit_midscale(tmp_path):
    p = _save(tmp_path, Image.fromarray(np.full((4, 4), 32768, np.uint16)), "mid.png")
    v = np.asarray(load_rgb(p))
    assert v.shape == (4, 4, 3) and 126 <= v.min() <= v.max() <= 129


# ----------------------------------------------------------------------------- splits
def test_split_indices_reproducible_disjoint_covering():
    a = split_indices(101, (0.8, 0.2), seed=3)
    b = split_indices(101, (0.8, 0.2), seed=3)
    c = split_indices(101, (0.8, 0.2), seed=4)
    assert [len(x) for x in a] == [81, 20]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[1], c[1])
    assert len(np.intersect1d(a[0], a[1])) == 0
    assert np.array_equal(np.sort(np.concatenate(a)), np.arange(101))
    three = split_indices(10, (0.5, 0.3, 0.2), seed=0)
    assert [len(x) for x in three] == [5, 3, 2]
    assert np.array_equal(np.sort(np.concatenate(three)), np.arange(10))
    assert [len(x) for x in split_indices(0)] == [0, 0]
    assert split_indices(7, (1.0,))[0].tolist() == list(range(7))


@pytest.mark.parametrize("fr", [(0.5, 0.4), (1.2, -0.2), (), (float("nan"), 1.0)])
def test_split_indices_bad_fractions(fr):
    with pytest.raises(ValueError):
        split_indices(10, fr)


def test_stratified_split():
    labels = np.array([0] * 50 + [1] * 30 + [2] * 5 + [3] * 2)
    rng = np.random.default_rng(0)
    labels = labels[rng.permutation(len(labels))]
    tr, te = stratified_split(labels, 0.8, seed=1)
    tr2, te2 = stratified_split(labels.tolist(), 0.8, seed=1)
    assert np.array_equal(tr, tr2) and np.array_equal(te, te2)
    assert len(np.intersect1d(tr, te)) == 0
    assert np.array_equal(np.sort(np.concatenate([tr, te])), np.arange(len(labels)))
    counts = {c: int((labels[tr] == c).sum()) for c in range(4)}
    assert counts == {0: 40, 1: 24, 2: 4, 3: 1}
    other, _ = stratified_split(labels, 0.8, seed=2)
    assert not np.array_equal(tr, other)
    with pytest.raises(ValueError):
        stratified_split(labels, 1.5)


# ----------------------------------------------------------------------------- built-in dataset
@pytest.fixture(scope="module")
def builtin_small(tmp_path_factory):
    return generate_builtin(tmp_path_factory.mktemp("b1") / "builtin", per_class=3, seed=0)


def test_builtin_layout_and_manifest(builtin_small):
    ds = MultiDomainImageFolder(builtin_small)
    assert ds.domains == sorted(BUILTIN_DOMAINS) == ["clutter", "render", "webcam"]
    assert ds.classes == sorted(BUILTIN_CLASSES) and len(ds.classes) == 6
    for d in ds.domains:
        assert ds.counts(d) == {c: 3 for c in BUILTIN_CLASSES}
    man = json.loads((builtin_small / "manifest.json").read_text())
    assert man["version"] == 1 and man["per_class"] == 3 and man["count"] == 54
    img = load_rgb(builtin_small / "webcam" / "star" / "2.png")
    assert img.mode == "RGB" and img.size == (224, 224)
    # what is on disk is exactly render_image()
    assert np.array_equal(np.asarray(img), np.asarray(render_image("webcam", "star", 2, seed=0)))


def test_builtin_deterministic(builtin_small, tmp_path):
    other = generate_builtin(tmp_path / "again", per_class=3, seed=0)
    files = sorted(p.relative_to(builtin_small) for p in builtin_small.rglob("*.png"))
    assert len(files) == 54
    assert files == sorted(p.relative_to(other) for p in other.rglob("*.png"))
    for rel in files:
        assert (builtin_small / rel).read_bytes() == (other / rel).read_bytes(), rel
    # another seed gives other images; image i does not depend on per_class
    assert not np.array_equal(np.asarray(render_image("render", "ring", 0, seed=1)),
                              np.asarray(render_image("render", "ring", 0, seed=0)))
    assert len({(builtin_small / "clutter" / "cross" / f"{i}.png").read_bytes() for i in range(3)}) == 3


def test_builtin_skip_replace_and_refuse(tmp_path):
    root = generate_builtin(tmp_path / "b", per_class=1)
    stamp = (root / "manifest.json").stat().st_mtime_ns
    assert generate_builtin(root, per_class=1) == root
    assert (root / "manifest.json").stat().st_mtime_ns == stamp  # complete copy: skipped
    (root / "render" / "star" / "0.png").unlink()  # incomplete: regenerated
    generate_builtin(root, per_class=1)
    assert (root / "render" / "star" / "0.png").is_file()
    generate_builtin(root, per_class=2)  # other parameters: replaced
    assert MultiDomainImageFolder(root).counts("render")["ring"] == 2
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp leftovers
    foreign = tmp_path / "mine"
    (foreign / "keep.txt").parent.mkdir()
    (foreign / "keep.txt").write_text("precious")
    with pytest.raises(DatasetError, match="refusing to overwrite"):
        generate_builtin(foreign, per_class=1)
    assert (foreign / "keep.txt").read_text() == "precious"


def test_builtin_root_uses_cache_env(tmp_path, monkeypatch):
    monkeypatch.setenv("EDGE_EMU_CACHE", str(tmp_path / "cache"))
    root = builtin_root(per_class=1)
    assert root == tmp_path / "cache" / "builtin-v1-1"
    assert MultiDomainImageFolder(root).counts("clutter") == {c: 1 for c in BUILTIN_CLASSES}
    assert builtin_root(per_class=1) == root


def _stats(img: Image.Image) -> np.ndarray:
    a = np.asarray(img, np.float32) / 255.0
    return np.array([
        a.mean(),                                   # brightness
        (a.max(2) - a.min(2)).mean(),               # saturation
        np.abs(np.diff(a, axis=1)).mean(),          # high-frequency energy (texture / noise)
        a.std(),                                    # contrast
    ])


def test_builtin_domains_visually_different(builtin_small):
    ds = MultiDomainImageFolder(builtin_small)
    feats = {d: np.stack([_stats(load_rgb(p)) for p, _ in ds.samples(d)]) for d in ds.domains}
    m = {d: f.mean(0) for d, f in feats.items()}
    bright, sat, hf, contrast = 0, 1, 2, 3
    assert m["render"][bright] > max(m["clutter"][bright], m["webcam"][bright]) + 0.2  # light plain bg
    assert m["render"][hf] < 0.2 * min(m["clutter"][hf], m["webcam"][hf])            # clean, no noise
    assert m["clutter"][sat] > max(m["render"][sat], m["webcam"][sat]) + 0.15         # busy colours
    assert m["webcam"][contrast] < min(m["render"][contrast], m["clutter"][contrast]) - 0.05  # washed out
    # every image is nearest to its own domain's centroid (standardised statistics)
    allf = np.concatenate(list(feats.values()))
    mu, sd = allf.mean(0), allf.std(0) + 1e-9
    cents = np.stack([(m[d] - mu) / sd for d in ds.domains])
    for k, d in enumerate(ds.domains):
        z = (feats[d] - mu) / sd
        nearest = np.argmin(((z[:, None, :] - cents[None]) ** 2).sum(-1), axis=1)
        assert (nearest == k).all(), d


def test_builtin_classes_differ_within_domain():
    # same seed/index, different class -> different object silhouette on the render domain
    masks = []
    for c in BUILTIN_CLASSES:
        a = np.asarray(render_image("render", c, 0), np.float32)
        masks.append(a.std())
    assert len(set(np.round(masks, 4))) == len(BUILTIN_CLASSES)
    with pytest.raises(DatasetError, match="unknown built-in domain"):
        render_image("sketch", "star", 0)
    with pytest.raises(DatasetError, match="unknown built-in class"):
        render_image("render", "dog", 0)


def test_contact_sheet(builtin_small):
    sheet = contact_sheet(builtin_small, per_domain=3, thumb=32)
    assert sheet.mode == "RGB" and sheet.size == (3 * 36 + 4, 3 * 36 + 4)


# ----------------------------------------------------------------------------- PACS
@pytest.mark.pacs
@pytest.mark.skipif(not PACS.is_dir(), reason=f"PACS not found at {PACS} (../shared/data/PACS)")
def test_pacs():
    ds = MultiDomainImageFolder(PACS)
    assert ds.domains == ["art_painting", "cartoon", "photo", "sketch"]
    assert ds.classes == ["dog", "elephant", "giraffe", "guitar", "horse", "house", "person"]
    sizes = {d: len(ds.samples(d)) for d in ds.domains}
    assert sizes == {"art_painting": 2048, "cartoon": 2344, "photo": 1670, "sketch": 3929}
    assert sum(ds.counts("sketch").values()) == 3929
    for d in ds.domains:
        p, y = ds.samples(d)[0]
        img = load_rgb(p)
        assert img is not None and img.mode == "RGB" and y == 0

"""The feature cache: computed once, keyed by what changes features, damaged entries rebuilt."""

from __future__ import annotations

import os
from pathlib import Path
import shutil

import pytest
import torch
from torch import nn

from edge_emulator.cache import FeatureCache
from edge_emulator.data import MultiDomainImageFolder


class CountingExtractor(nn.Module):
    """A cheap stand-in backbone (mean colour -> 8 features) that counts the views it sees."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.proj = nn.Linear(3, 8)
        self.views = 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.views += x.shape[0]
        return torch.relu(self.proj(x.mean(dim=(2, 3))))


@pytest.fixture()
def data(builtin_small, tmp_path):
    root = tmp_path / "data"
    shutil.copytree(builtin_small, root)
    return MultiDomainImageFolder(root)


def _get(cache, folder, ex, **kw):
    args = dict(backbone="resnet18", weights_id="test", num_views=4)
    args.update(kw)
    return cache.get_or_extract(folder, "render", ex, **args)


def test_extracts_once_then_reads_the_cache(data, tmp_path):
    cache, ex = FeatureCache(tmp_path / "c"), CountingExtractor()
    a = _get(cache, data, ex)
    assert ex.views == 4 * 48 and a.x.shape == (48, 4, 8) and not a.from_cache
    b = _get(cache, data, ex)
    assert ex.views == 4 * 48 and b.from_cache
    torch.testing.assert_close(a.x, b.x, atol=1e-2, rtol=1e-2)  # stored as float16
    assert torch.equal(a.y, b.y)


@pytest.mark.parametrize("change", [dict(backbone="resnet34"), dict(weights_id="other"), dict(view_size=120),
                                    dict(num_views=2), dict(max_per_class=3)])
def test_a_changed_key_recomputes(data, tmp_path, change):
    cache, ex = FeatureCache(tmp_path / "c"), CountingExtractor()
    _get(cache, data, ex)
    before = ex.views
    fs = _get(cache, data, ex, **change)
    assert ex.views > before and not fs.from_cache


def test_a_changed_image_recomputes(data, tmp_path):
    cache, ex = FeatureCache(tmp_path / "c"), CountingExtractor()
    _get(cache, data, ex)
    path, _ = data.samples("render")[0]
    raw = bytearray(Path(path).read_bytes())
    raw[-1] ^= 0x01  # one bit of one image
    Path(path).write_bytes(bytes(raw))
    before = ex.views
    assert not _get(cache, MultiDomainImageFolder(data.root), ex).from_cache and ex.views > before


def test_a_copied_or_touched_dataset_hits_the_cache(data, tmp_path):
    """The key is the images' content: new modification times or another location change nothing."""
    cache, ex = FeatureCache(tmp_path / "c"), CountingExtractor()
    _get(cache, data, ex)
    before = ex.views
    copy = tmp_path / "copied"
    shutil.copytree(data.root, copy)  # new mtimes, new root
    for path, _ in MultiDomainImageFolder(copy).samples("render"):
        os.utime(path, ns=(1, 1))
    assert _get(cache, MultiDomainImageFolder(copy), ex).from_cache and ex.views == before


def test_a_damaged_entry_is_detected_and_rebuilt(data, tmp_path):
    cache, ex = FeatureCache(tmp_path / "c"), CountingExtractor()
    good = _get(cache, data, ex)
    (tensor_file,) = (tmp_path / "c").glob("*.safetensors")
    raw = bytearray(tensor_file.read_bytes())
    raw[-10] ^= 0xFF
    tensor_file.write_bytes(bytes(raw))
    before = ex.views
    again = _get(cache, data, ex)
    assert ex.views > before and not again.from_cache
    torch.testing.assert_close(good.x, again.x)
    tensor_file.write_bytes(b"")  # truncated
    assert not _get(cache, data, ex).from_cache


def test_unreadable_images_are_skipped_and_counted(data, tmp_path):
    path, _ = data.samples("render")[1]
    path.write_bytes(b"\x89PNG garbage")
    cache, ex = FeatureCache(tmp_path / "c"), CountingExtractor()
    with pytest.warns(UserWarning):
        fs = _get(cache, MultiDomainImageFolder(data.root), ex)
    assert fs.skipped == 1 and len(fs) == 47
    assert _get(cache, MultiDomainImageFolder(data.root), ex).skipped == 1

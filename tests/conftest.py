"""Shared fixtures: an isolated cache, a small built-in dataset, the optional PACS data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
PACS = SHARED / "data" / "PACS"
MOBILENET_FILE = SHARED / "weights" / "mobilenet_v2-b0353104.pth"


@pytest.fixture(scope="session", autouse=True)
def _isolated_cache(tmp_path_factory):
    # Tests never read or write the user's ~/.cache.
    cache = tmp_path_factory.mktemp("edge-emu-cache")
    old = os.environ.get("EDGE_EMU_CACHE")
    os.environ["EDGE_EMU_CACHE"] = str(cache)
    yield cache
    if old is None:
        os.environ.pop("EDGE_EMU_CACHE", None)
    else:
        os.environ["EDGE_EMU_CACHE"] = old


@pytest.fixture(scope="session")
def builtin_small(tmp_path_factory) -> Path:
    """The built-in dataset with 8 images per class and domain."""
    from edge_emulator.data import generate_builtin

    return generate_builtin(tmp_path_factory.mktemp("builtin") / "data", per_class=8, seed=0)


@pytest.fixture(scope="session")
def pacs() -> Path:
    if not PACS.is_dir():
        pytest.skip(f"PACS not found at {PACS} (../shared is absent outside this workplace)")
    return PACS


@pytest.fixture()
def mobilenet_torch_home(tmp_path, monkeypatch) -> Path:
    """A temporary TORCH_HOME holding a link to the shared MobileNetV2 ImageNet file."""
    if not MOBILENET_FILE.is_file():
        pytest.skip(f"shared MobileNetV2 weights not found at {MOBILENET_FILE}")
    ckpt = tmp_path / "torch" / "hub" / "checkpoints"
    ckpt.mkdir(parents=True)
    (ckpt / MOBILENET_FILE.name).symlink_to(MOBILENET_FILE)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    return tmp_path / "torch"

"""SC-DA, the GAN baseline: generator geometry, a tiny end-to-end run, reproducibility, the harness."""

from __future__ import annotations

import pytest
import torch

from edge_emulator.adapt.scda import GanConfig, PatchDiscriminator, ResnetGenerator, build_gan, run_scda
from edge_emulator.config import SystemConfig, TrainConfig
from edge_emulator.data import MultiDomainImageFolder
from edge_emulator.models import EdgeInferenceSystem
from edge_emulator.pipeline import domain_features, make_extractor
from edge_emulator.training import train_source

# A GAN small enough for a unit test (the real default is GanConfig()).
TINY_GAN = dict(load_size=40, crop=32, base=8, n_blocks=1, d_base=8, d_layers=2, batch_size=2, pool_size=4)
SRC, TGT = "render", "webcam"


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # Tiny convolutions: one thread is faster, and much faster when other jobs hold the cores
    # (two OpenMP threads then wait for each other at every op).
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_generator_keeps_the_shape_at_scene_and_crop_size():
    cfg = GanConfig(residual=True)
    g = build_gan(cfg, seed=0)["G"].eval()
    with torch.no_grad():
        for shape in [(1, 3, 224, 224), (2, 3, cfg.crop, cfg.crop), (1, 3, 63, 70)]:
            x = torch.rand(shape) * 2 - 1
            y = g(x)
            assert y.shape == shape and y.abs().max() <= 1.0
            # the residual generator starts as the identity (up to the 0.999 clamp of atanh)
            torch.testing.assert_close(y, x.clamp(-0.999, 0.999), atol=1e-5, rtol=1e-5)
        plain = build_gan(GanConfig(), seed=0)["G"]  # the default: plain CycleGAN generator
        for shape in [(1, 3, 224, 224), (2, 3, cfg.crop, cfg.crop)]:
            assert plain(torch.zeros(shape)).shape == shape
        assert ResnetGenerator(32, 2, 4, up="nearest")(torch.zeros(2, 3, 96, 96)).shape == (2, 3, 96, 96)
    assert PatchDiscriminator(8)(torch.zeros(2, 3, 64, 64)).shape == (2, 1, 6, 6)


def test_gan_config_is_checked():
    with pytest.raises(ValueError):
        GanConfig(crop=96, load_size=64).validate()
    with pytest.raises(ValueError):
        GanConfig(gan_iters=0).validate()
    with pytest.raises(ValueError):
        GanConfig(crop=16, load_size=32).validate()  # too small for the 70x70 PatchGAN


@pytest.fixture(scope="module")
def small_task(builtin_small):
    folder = MultiDomainImageFolder(builtin_small)
    ex = make_extractor("resnet18", "none", seed=0)
    cfg = SystemConfig(num_classes=len(folder.classes), classes=folder.classes, backbone="resnet18",
                       feature_dim=512, image_size=64, view_size=48, cr=0.1)
    feats = domain_features(folder, [SRC, TGT], ex, cfg, max_per_class=4, show_progress=False)
    torch.manual_seed(0)
    system = EdgeInferenceSystem(cfg)
    train_source(system, feats[SRC], TrainConfig(epochs=3, batch_size=8, val_fraction=0.0))
    return folder, ex, system, feats


def _run(task, tmp_path, seed=0, **kw):
    folder, ex, system, feats = task
    return run_scda(folder, SRC, TGT, system, ex, seed=seed, gan_iters=3, gan=TINY_GAN, max_per_class=4,
                    log_every=1, target_features=feats[TGT], **kw)


def test_tiny_scda_runs_end_to_end(small_task, tmp_path):
    folder, ex, system, feats = small_task
    before = {k: v.clone() for k, v in system.state_dict().items()}
    r = _run(small_task, tmp_path, use_cache=False, out_dir=tmp_path / "out", num_samples=3)
    assert 0.0 <= r["target_accuracy"] <= 1.0
    assert 0.0 <= r["test_d_accuracy"] <= 1.0
    assert r["n_target"] == len(feats[TGT]) == 6 * 4
    assert len(r["gan_history"]) == 3 and all(torch.isfinite(torch.tensor(h["cyc"])) for h in r["gan_history"])
    assert r["gan_seconds"] > 0 and r["translate_seconds"] > 0 and r["extract_seconds"] > 0
    assert 0.0 <= r["mean_abs_change"] < 255.0
    assert (tmp_path / "out" / "scda-samples.png").is_file()
    assert (tmp_path / "out" / "scda-G.safetensors").is_file()
    # the source system is used as it is, never changed
    assert all(torch.equal(before[k], v) for k, v in system.state_dict().items())


def test_scda_is_reproducible_by_seed_and_cached(small_task, tmp_path):
    a = _run(small_task, tmp_path, seed=1, cache_dir=tmp_path / "cache")  # computed, then stored
    b = _run(small_task, tmp_path, seed=1, use_cache=False)
    c = _run(small_task, tmp_path, seed=2, use_cache=False)
    assert [{**h, "seconds": 0} for h in a["gan_history"]] == [{**h, "seconds": 0} for h in b["gan_history"]]
    assert a["predictions"] == b["predictions"] and a["target_accuracy"] == b["target_accuracy"]
    assert a["mean_abs_change"] == b["mean_abs_change"]
    assert [h["cyc"] for h in a["gan_history"]] != [h["cyc"] for h in c["gan_history"]]
    # an identical call reads the translated features and the generator back from the cache
    d = _run(small_task, tmp_path, seed=1, cache_dir=tmp_path / "cache")
    assert not a["from_cache"] and not b["from_cache"] and d["from_cache"]
    assert d["predictions"] == a["predictions"] and d["gan_history"] == a["gan_history"]


def test_scda_through_the_adapt_job(small_task, tmp_path):
    from edge_emulator.adapt import METHODS, AdaptConfig, AdaptJob, report, run_job

    assert "sc-da" in METHODS
    folder, ex, system, feats = small_task
    ctx = {"folder": folder, "source_domain": SRC, "target_domain": TGT, "max_per_class": 4, "extractor": ex}
    cfg = AdaptConfig(epochs=2, batch_size=8, val_fraction=0.0, eval_draws=1,
                      extra={"gan_iters": 2, "gan": TINY_GAN})
    res = run_job(AdaptJob("sc-da", system.cfg, cfg, snr_target=[-5.0] * 4), feats[SRC], feats[TGT], context=ctx)
    c = res.candidates[0]
    assert c.history["target_logits"].shape == (len(feats[TGT]), len(folder.classes))
    assert c.system.cfg.snr_db == [-5.0] * 4
    rows = report(res, feats[SRC], feats[TGT])
    assert 0.0 <= rows[0]["target_accuracy"] <= 1.0
    # one GAN for several seeds: the second seed finds the first one's translation in the cache
    ctx["cache_dir"] = tmp_path / "cache"
    cfg.extra["gan_seed"] = 7
    res = run_job(AdaptJob("sc-da", system.cfg, cfg, seeds=2), feats[SRC], feats[TGT], context=ctx)
    keys = [(c.history["scda"]["cache_key"], c.history["scda"]["from_cache"]) for c in res.candidates]
    assert keys[0][0] == keys[1][0] and keys[1][1] and not keys[0][1]
    with pytest.raises(ValueError, match="sc-da needs"):
        run_job(AdaptJob("sc-da", system.cfg, cfg), feats[SRC], feats[TGT], context={})


def test_an_untrained_generator_leaves_the_features_unchanged(small_task):
    """A residual G starts as the identity, so the translated path then reproduces the cached features."""
    from edge_emulator.adapt.scda import extract_translated_features, translate
    from edge_emulator.cache import select_samples

    folder, ex, system, feats = small_task
    g = build_gan(GanConfig(**TINY_GAN, residual=True), seed=0)["G"]
    scenes = torch.randint(0, 256, (3, 3, 40, 40), dtype=torch.uint8)
    assert torch.equal(translate(g, scenes), scenes)
    samples = select_samples(folder.samples(TGT), 4)
    fs, t = extract_translated_features(samples, g, ex.module, domain=TGT, classes=folder.classes,
                                        image_size=system.cfg.image_size, view_size=system.cfg.view_size)
    torch.testing.assert_close(fs.x, feats[TGT].x, atol=2e-3, rtol=2e-3)  # the cache stores float16
    assert torch.equal(fs.y, feats[TGT].y)
    assert t["mean_abs_change"] == 0.0

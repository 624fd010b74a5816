"""The system's blocks: view geometry, unit power, decoder shape, split == joint forward."""

from __future__ import annotations

import pytest
import torch

from edge_emulator.channels import snr_db_to_noise_var
from edge_emulator.config import ConfigError, SystemConfig
from edge_emulator.models import EdgeInferenceSystem, WeightsError, build_extractor, normalize_power
from edge_emulator.views import split_views, view_offsets


def test_four_corner_views_overlap_as_in_the_paper():
    assert view_offsets(4, 224, 150) == [(0, 0), (0, 74), (74, 0), (74, 74)]
    scene = torch.arange(3 * 224 * 224, dtype=torch.float32).view(3, 224, 224)
    v = split_views(scene, 4, 150)
    assert v.shape == (4, 3, 150, 150)
    assert torch.equal(v[0], scene[:, :150, :150])
    assert torch.equal(v[3], scene[:, 74:, 74:])
    # Corner views overlap by 2*150 - 224 = 76 pixels.
    assert torch.equal(v[0][:, :, 74:], v[1][:, :, :76])


def test_other_view_counts():
    assert view_offsets(1, 224, 150) == [(37, 37)]
    assert len(view_offsets(6, 224, 150)) == 6
    assert split_views(torch.zeros(2, 3, 224, 224), 2, 150).shape == (2, 2, 3, 150, 150)


def _cfg(**kw):
    base = dict(num_classes=5, backbone="resnet18", feature_dim=512, cr=0.1, snr_db=[5.0] * 4, feature_norm=False)
    base.update(kw)
    return SystemConfig(**base)


def test_compressor_output_has_unit_power_per_sample():
    system = EdgeInferenceSystem(_cfg())
    f = torch.randn(64, 4, 512).abs() * 7
    z = system.encode_features(f)
    assert z.shape == (64, 4, 51)
    torch.testing.assert_close(z.pow(2).mean(-1), torch.ones(64, 4), rtol=1e-4, atol=1e-4)
    assert torch.allclose(normalize_power(torch.full((3, 10), 5.0)).pow(2).mean(-1), torch.ones(3))


def test_digital_compressor_is_bounded():
    system = EdgeInferenceSystem(_cfg(channel="digital"))
    z = system.encode_features(torch.randn(16, 4, 512) * 100)
    assert z.abs().max() < 1


def test_decoder_maps_concatenated_features_to_classes():
    system = EdgeInferenceSystem(_cfg(cr=0.25))
    assert system.decoder.net[0].in_features == 4 * 128
    assert system.server_decode(torch.randn(3, 4, 128)).shape == (3, 5)
    with pytest.raises(ValueError):
        system.server_decode(torch.randn(3, 3, 128))


def test_device_side_plus_server_side_equals_joint_forward():
    torch.manual_seed(0)
    cfg = _cfg(snr_db=[float("inf")] * 4)  # noiseless links make the comparison exact
    extractor, _ = build_extractor("resnet18", "none", seed=1)
    system = EdgeInferenceSystem(cfg, extractor).eval()
    views = torch.randint(0, 255, (2, 4, 3, 150, 150), dtype=torch.uint8)
    with torch.no_grad():
        joint = system(views, snr_db=cfg.snr_db)
        sent = [system.device_link(k)(system.device_encode(k, views[:, k]).unsqueeze(1), snr_db=cfg.snr_db[k]).squeeze(1)
                for k in range(4)]
        split = system.server_decode(torch.stack(sent, dim=1))
    torch.testing.assert_close(split, joint, rtol=1e-5, atol=1e-5)


def test_noisy_split_matches_joint_with_the_same_noise():
    torch.manual_seed(0)
    system = EdgeInferenceSystem(_cfg(snr_db=[0.0, 5.0, 10.0, -5.0])).eval()
    f = torch.randn(8, 4, 512)
    z = system.encode_features(f)
    noise = torch.randn_like(z) * snr_db_to_noise_var(system.cfg.snr_db).float().sqrt().view(1, 4, 1)
    joint = system.server_decode(z + noise)
    per_device = torch.stack([system.device_compress(k, f[:, k]) + noise[:, k] for k in range(4)], 1)
    torch.testing.assert_close(system.server_decode(per_device), joint)


@pytest.mark.parametrize("bad", [dict(cr=0.0), dict(cr=1.5), dict(bits=0), dict(backbone="vgg"), dict(channel="fiber"),
                                 dict(snr_db=[1.0, 2.0])])
def test_config_rejects_out_of_range_values(bad):
    with pytest.raises(ConfigError):
        _cfg(**bad)


def test_weights_file_errors(tmp_path):
    with pytest.raises(WeightsError, match="not found"):
        build_extractor("resnet18", str(tmp_path / "missing.pth"))
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match="cannot read"):
        build_extractor("resnet18", str(junk))
    other, _ = build_extractor("mobilenet_v2", "none")
    torch.save(other.state_dict(), tmp_path / "mnv2.pth")
    with pytest.raises(WeightsError, match="does not fit resnet18"):
        build_extractor("resnet18", str(tmp_path / "mnv2.pth"))


def test_weights_file_round_trip(tmp_path):
    a, _ = build_extractor("resnet18", "none", seed=3)
    torch.save(a.state_dict(), tmp_path / "r18.pth")
    b, resolved = build_extractor("resnet18", str(tmp_path / "r18.pth"), seed=99)
    assert resolved.identity.startswith("file:")
    x = torch.randn(1, 3, 64, 64)
    torch.testing.assert_close(a.eval()(x), b.eval()(x))


def test_random_init_is_reproducible_by_seed():
    a, _ = build_extractor("resnet18", "none", seed=5)
    b, _ = build_extractor("resnet18", "none", seed=5)
    assert all(torch.equal(p, q) for p, q in zip(a.state_dict().values(), b.state_dict().values()))


def test_imagenet_weights_missing_offline_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    # resnet18's file is not in this empty hub; the download fails without network or succeeds with it.
    try:
        build_extractor("resnet18", "imagenet")
    except WeightsError as exc:
        assert "resnet18" in str(exc) and "\n" not in str(exc)


def test_imagenet_weights_from_the_hub_cache(mobilenet_torch_home):
    m, resolved = build_extractor("mobilenet_v2", "imagenet")
    assert resolved.identity == "MobileNet_V2_Weights.IMAGENET1K_V1"
    assert m.eval()(torch.randn(1, 3, 150, 150)).shape == (1, 1280)


def test_feature_standardisation_uses_source_statistics_per_device():
    system = EdgeInferenceSystem(_cfg(feature_norm=True))
    f = torch.randn(200, 4, 512) * torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 4, 1) + 10
    with pytest.raises(RuntimeError, match="not fitted"):
        system.encode_features(f)
    system.normalizer.fit(f)
    g = system.normalizer(f)
    torch.testing.assert_close(g.mean(0), torch.zeros(4, 512), atol=1e-4, rtol=0)
    torch.testing.assert_close(g.std(0), torch.ones(4, 512), atol=1e-4, rtol=0)
    # The device side standardises with its own device's statistics.
    torch.testing.assert_close(system.normalizer(f[:, 2], device=2), g[:, 2])
    assert "normalizer.mean" in system.head_state_dict()


def test_feature_standardisation_defaults():
    assert SystemConfig(num_classes=3, backbone="resnet18", weights="none").feature_norm is True
    assert SystemConfig(num_classes=3, backbone="resnet18", weights="imagenet").feature_norm is False

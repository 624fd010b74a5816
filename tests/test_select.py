"""Label-free validators against their definitions."""

from __future__ import annotations

import math

import pytest
import torch

from edge_emulator.adapt.select import (choose, deep_embedded_validation, domain_density_ratio, info_max, parse_grid,
                                        soft_neighbourhood_density)
from edge_emulator.config import ConfigError


def test_info_max_prefers_confident_and_diverse_predictions():
    c = 4
    confident_diverse = torch.eye(c).repeat(10, 1) * 20  # one-hot, every class equally often
    collapsed = torch.zeros(40, c)
    collapsed[:, 0] = 20  # one-hot, always class 0
    uniform = torch.zeros(40, c)
    assert info_max(confident_diverse) == pytest.approx(math.log(c), abs=1e-6)
    assert info_max(collapsed) == pytest.approx(0.0, abs=1e-6)
    assert info_max(uniform) == pytest.approx(0.0, abs=1e-6)


def test_snd_is_higher_for_dense_neighbourhoods():
    g = torch.Generator().manual_seed(0)
    clustered = (torch.eye(3).repeat(30, 1) * 8) + 0.01 * torch.randn(90, 3, generator=g)
    spread = torch.randn(90, 3, generator=g) * 2
    # direct definition on a tiny case: softmax over cosine similarities (temperature 0.05), mean entropy
    p = torch.softmax(spread.double(), 1)
    q = torch.nn.functional.normalize(p, dim=1)
    s = q @ q.t()
    s.fill_diagonal_(-math.inf)
    a = torch.softmax(s / 0.05, 1)
    direct = float(-(a * torch.log(a.clamp_min(1e-12))).sum(1).mean())
    assert soft_neighbourhood_density(spread) == pytest.approx(direct, rel=1e-9)
    assert soft_neighbourhood_density(clustered) > soft_neighbourhood_density(spread)


def test_dev_with_equal_weights_is_the_mean_loss_and_control_variate_helps():
    losses = torch.tensor([0.5, 1.0, 1.5, 2.0])
    assert deep_embedded_validation(losses, torch.ones(4)) == pytest.approx(1.25)
    # eta = -Cov(wl, w) / Var(w): with l constant, DEV recovers l whatever the weights
    w = torch.tensor([0.1, 2.0, 0.5, 3.0])
    assert deep_embedded_validation(torch.full((4,), 0.7), w) == pytest.approx(0.7)


def test_density_ratio_is_high_where_the_target_lives():
    g = torch.Generator().manual_seed(1)
    zs = torch.randn(200, 3, generator=g)
    zt = torch.randn(200, 3, generator=g) + torch.tensor([2.0, 0, 0])
    probe = torch.tensor([[2.0, 0, 0], [-2.0, 0, 0]])
    r = domain_density_ratio(zs, zt, probe)
    assert r[0] > 1.0 > r[1]


def test_choose_and_grid():
    assert choose([0.1, float("nan"), 0.3, 0.3]) == 2
    assert choose([float("nan")]) == 0
    assert parse_grid("lambda_uda=0,0.1;epochs=30,100") == {"lambda_uda": [0.0, 0.1], "epochs": [30, 100]}
    assert parse_grid(None) == {}
    for bad in ("lambda_uda", "lambda_uda=", "epochs=a"):
        with pytest.raises(ConfigError):
            parse_grid(bad)

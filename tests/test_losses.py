"""Losses and schedules checked against their definitions (DASEIN eqs. 6-7, m, KD, delta, eta)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from edge_emulator.losses import (
    DomainAdversarialLoss,
    DomainDiscriminator,
    GaussianKernel,
    GradientReverseLayer,
    LMMDLoss,
    MaskedDistillationLoss,
    MMDLoss,
    WarmStartGradientReverseLayer,
    confidence_mask,
    gaussian_kernel_matrix,
    multi_kernel_bandwidths,
)
from edge_emulator.training.schedules import annealed_lr, apply_annealing, warmup_delta

DT = torch.float64


# ----------------------------------------------------------------------------- brute force
def _sq(a, b) -> float:
    return sum((float(u) - float(v)) ** 2 for u, v in zip(a, b))


def _bruteforce_bandwidths(points, kernel_mul=2.0, kernel_num=5, fix_sigma=None) -> list[float]:
    n = len(points)
    if fix_sigma is not None:
        base = 2.0 * fix_sigma**2
    else:
        base = sum(_sq(points[i], points[j]) for i in range(n) for j in range(n)) / (n * n - n)
    base /= kernel_mul ** (kernel_num // 2)
    return [base * kernel_mul**i for i in range(kernel_num)]


def _bruteforce_kernel(points, bws):
    n = len(points)
    return [[sum(math.exp(-_sq(points[i], points[j]) / b) for b in bws) for j in range(n)] for i in range(n)]


def _bruteforce_lmmd(z_s, z_t, y_s, p_t, C, fix_sigma=None) -> float:
    """Eq. 7 with the omega weights, literally: loops over classes and sample pairs."""
    zs, zt = z_s.tolist(), z_t.tolist()
    ys, pt = y_s.tolist(), p_t.tolist()
    ns, nt = len(zs), len(zt)
    pts = zs + zt
    K = _bruteforce_kernel(pts, _bruteforce_bandwidths(pts, fix_sigma=fix_sigma))
    pseudo = [max(range(C), key=lambda c: row[c]) for row in pt]
    total, counted = 0.0, 0
    for c in range(C):
        if c not in ys or c not in pseudo:
            continue
        counted += 1
        n_c = sum(1 for y in ys if y == c)
        ws = [(1.0 if y == c else 0.0) / n_c for y in ys]
        col = sum(row[c] for row in pt)
        wt = [row[c] / col for row in pt]
        term = 0.0
        for i in range(ns):
            for j in range(ns):
                term += ws[i] * ws[j] * K[i][j]
        for i in range(nt):
            for j in range(nt):
                term += wt[i] * wt[j] * K[ns + i][ns + j]
        for i in range(ns):
            for j in range(nt):
                term -= 2.0 * ws[i] * wt[j] * K[i][ns + j]
        total += term
    return total / counted if counted else 0.0


def _random_case(ns, nt, d, C, seed, shared_all=False):
    g = torch.Generator().manual_seed(seed)
    z_s = torch.randn(ns, d, generator=g, dtype=DT)
    z_t = torch.randn(nt, d, generator=g, dtype=DT) + 0.5
    if shared_all:
        y_s = torch.arange(ns) % C
    else:
        y_s = torch.randint(0, C, (ns,), generator=g)
    p_t = torch.softmax(2.0 * torch.randn(nt, C, generator=g, dtype=DT), dim=1)
    return z_s, z_t, y_s, p_t


# ----------------------------------------------------------------------------- kernels / MMD
def test_kernel_bandwidths_follow_dsan():
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(4, 3, generator=g, dtype=DT), torch.randn(5, 3, generator=g, dtype=DT)
    pts = torch.cat([x, y]).tolist()
    ref = _bruteforce_bandwidths(pts)
    d = torch.cdist(torch.cat([x, y]), torch.cat([x, y])) ** 2
    assert torch.allclose(multi_kernel_bandwidths(d), torch.tensor(ref, dtype=DT))
    K = gaussian_kernel_matrix(x, y)
    assert torch.allclose(K, torch.tensor(_bruteforce_kernel(pts, ref), dtype=DT))
    assert torch.allclose(K.diagonal(), torch.full((9,), 5.0, dtype=DT))


def test_gaussian_kernel_fixed_sigma():
    x = torch.tensor([[0.0, 0.0], [1.0, 2.0]], dtype=DT)
    k = GaussianKernel(sigma=1.5)(x)
    assert torch.allclose(k[0, 1], torch.tensor(math.exp(-5.0 / (2 * 1.5**2)), dtype=DT))
    # fix_sigma + one kernel in the multi-kernel helper is the same Gaussian
    assert torch.allclose(gaussian_kernel_matrix(x[:1], x[1:], kernel_num=1, fix_sigma=1.5), k)


@pytest.mark.parametrize("a,sigma", [(1.0, 1.0), (0.3, 2.0), (3.0, 0.7)])
def test_mmd_one_point_closed_form(a, sigma):
    xs, xt = torch.zeros(1, 1, dtype=DT), torch.full((1, 1), a, dtype=DT)
    want = 2.0 - 2.0 * math.exp(-(a**2) / (2 * sigma**2))
    assert MMDLoss(kernel_num=1, fix_sigma=sigma)(xs, xt).item() == pytest.approx(want, rel=1e-12)
    assert MMDLoss(kernels=[GaussianKernel(sigma)])(xs, xt).item() == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("fix_sigma", [None, 1.3])
def test_mmd_matches_double_loop(fix_sigma):
    g = torch.Generator().manual_seed(1)
    xs, xt = torch.randn(7, 4, generator=g, dtype=DT), torch.randn(5, 4, generator=g, dtype=DT) + 0.4
    pts = torch.cat([xs, xt]).tolist()
    K = _bruteforce_kernel(pts, _bruteforce_bandwidths(pts, fix_sigma=fix_sigma))
    ns, nt = 7, 5
    ss = sum(K[i][j] for i in range(ns) for j in range(ns)) / ns**2
    tt = sum(K[ns + i][ns + j] for i in range(nt) for j in range(nt)) / nt**2
    st = sum(K[i][ns + j] for i in range(ns) for j in range(nt)) / (ns * nt)
    got = MMDLoss(fix_sigma=fix_sigma)(xs, xt).item()
    assert got == pytest.approx(ss + tt - 2 * st, rel=1e-10)
    assert got > 0


def test_mmd_rejects_3d():
    with pytest.raises(ValueError, match="2-D"):
        MMDLoss()(torch.zeros(2, 4, 3), torch.zeros(2, 4, 3))


# ----------------------------------------------------------------------------- LMMD
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("fix_sigma", [None, 2.0])
def test_lmmd_matches_bruteforce_c3(seed, fix_sigma):
    z_s, z_t, y_s, p_t = _random_case(6, 5, 3, 3, seed)
    got = LMMDLoss(3, fix_sigma=fix_sigma)(z_s, z_t, y_s, p_t).item()
    assert got == pytest.approx(_bruteforce_lmmd(z_s, z_t, y_s, p_t, 3, fix_sigma), rel=1e-9, abs=1e-12)


def test_lmmd_matches_bruteforce_c31():
    z_s, z_t, y_s, p_t = _random_case(40, 36, 8, 31, seed=3)
    # sharper predictions so several pseudo-labels coincide with source classes
    p_t = torch.softmax(torch.log(p_t) * 3.0, dim=1)
    loss = LMMDLoss(31)
    got = loss(z_s, z_t, y_s, p_t).item()
    assert loss.num_shared_classes > 1
    assert got == pytest.approx(_bruteforce_lmmd(z_s, z_t, y_s, p_t, 31), rel=1e-9)
    assert got >= 0


def test_lmmd_zero_for_identical_batches():
    g = torch.Generator().manual_seed(4)
    z = torch.randn(12, 5, generator=g, dtype=DT)
    y = torch.arange(12) % 4
    p = F.one_hot(y, 4).to(DT)
    assert abs(LMMDLoss(4)(z, z.clone(), y, p).item()) < 1e-12
    # also in float32
    assert abs(LMMDLoss(4)(z.float(), z.float(), y, p.float()).item()) < 1e-5


@pytest.mark.parametrize("fix_sigma", [None, 1.0])
def test_lmmd_grows_with_mean_shift(fix_sigma):
    g = torch.Generator().manual_seed(5)
    z = torch.randn(16, 4, generator=g, dtype=DT)
    y = torch.arange(16) % 3
    p = F.one_hot(y, 3).to(DT) * 0.8 + 0.2 / 3
    loss = LMMDLoss(3, fix_sigma=fix_sigma)
    vals = [loss(z, z + s, y, p).item() for s in (0.25, 0.75, 1.5)]
    assert vals[0] < vals[1] < vals[2], vals


def test_lmmd_ignores_classes_missing_from_either_side():
    z_s, z_t, y_s, p_t = _random_case(8, 6, 3, 4, seed=6)
    # classes 0/1 in target pseudo-labels, source holds 0, 1 and the source-only class 3
    y_s = torch.tensor([0, 1, 0, 1, 3, 0, 1, 3])
    p_t = torch.softmax(torch.tensor([[4.0, 0, 1, 0], [0, 4.0, 1, 0], [4.0, 1, 0, 0],
                                      [0, 4.0, 0, 1], [3.0, 0, 1, 1], [1, 3.0, 0, 0]], dtype=DT), 1)
    loss = LMMDLoss(4, fix_sigma=1.5)  # fixed bandwidth: moving a point leaves the kernel width alone
    base = loss(z_s, z_t, y_s, p_t)
    assert loss.num_shared_classes == 2
    moved = z_s.clone()
    moved[4] += 10.0  # a sample of the source-only class 3
    assert loss(moved, z_t, y_s, p_t).item() == pytest.approx(base.item(), rel=1e-12)
    assert base.item() == pytest.approx(_bruteforce_lmmd(z_s, z_t, y_s, p_t, 4, 1.5), rel=1e-9)


def test_lmmd_no_shared_class_is_differentiable_zero():
    z_s = torch.randn(4, 3, requires_grad=True)
    z_t = torch.randn(4, 3, requires_grad=True)
    y_s = torch.zeros(4, dtype=torch.long)
    p_t = F.one_hot(torch.ones(4, dtype=torch.long), 3).float()
    out = LMMDLoss(3)(z_s, z_t, y_s, p_t)
    assert out.item() == 0.0 and out.requires_grad
    out.backward()
    assert torch.equal(z_s.grad, torch.zeros_like(z_s))


def test_lmmd_gradients_and_detached_target_probs():
    z_s, z_t, y_s, p_t = _random_case(6, 6, 3, 3, seed=7, shared_all=True)
    z_s.requires_grad_(True)
    p_t = p_t.clone().requires_grad_(True)
    out = LMMDLoss(3)(z_s, z_t, y_s, p_t)
    out.backward()
    assert z_s.grad is not None and torch.isfinite(z_s.grad).all() and z_s.grad.abs().sum() > 0
    assert p_t.grad is None  # weights come from p_t.detach()


def test_lmmd_input_errors():
    loss = LMMDLoss(3)
    z, y, p = torch.randn(4, 2, 5), torch.zeros(4, dtype=torch.long), torch.full((4, 3), 1 / 3)
    with pytest.raises(ValueError, match="flatten"):
        loss(z, z, y, p)
    with pytest.raises(ValueError, match="probabilities"):
        loss(z.flatten(1), z.flatten(1), y, torch.randn(4, 3) * 5)
    with pytest.raises(TypeError):
        loss(z.flatten(1), z.flatten(1), y.float(), p)
    with pytest.raises(ValueError, match="p_t"):
        loss(z.flatten(1), z.flatten(1), y, torch.full((4, 5), 0.2))


# ----------------------------------------------------------------------------- DANN
def test_gradient_reversal_flips_and_scales():
    x = torch.randn(5, 3, requires_grad=True)
    w = torch.randn(5, 3)
    (GradientReverseLayer(0.7)(x) * w).sum().backward()
    assert torch.allclose(x.grad, -0.7 * w)
    assert torch.equal(GradientReverseLayer(0.7)(x), x)


def test_warm_start_coefficient():
    grl = WarmStartGradientReverseLayer(alpha=10, lo=0.0, hi=1.0, max_iters=100)
    assert grl.coeff == pytest.approx(0.0, abs=1e-15)
    for _ in range(100):
        grl.step()
    assert grl.coeff == pytest.approx(2 / (1 + math.exp(-10)) - 1)
    x = torch.ones(2, 2, requires_grad=True)
    grl(x).sum().backward()
    assert torch.allclose(x.grad, torch.full((2, 2), -(2 / (1 + math.exp(-10)) - 1)))
    shifted = WarmStartGradientReverseLayer(alpha=10, lo=0.2, hi=0.8, max_iters=10)
    assert shifted.coeff == pytest.approx(0.2)
    auto = WarmStartGradientReverseLayer(max_iters=10, auto_step=True)
    auto(x)
    assert auto.iter_num == 1


def test_domain_adversarial_loss():
    torch.manual_seed(0)
    disc = DomainDiscriminator(6, hidden=16)
    assert disc(torch.randn(3, 6)).shape == (3, 1)
    adv = DomainAdversarialLoss(disc, GradientReverseLayer(1.0))
    f_s = torch.randn(5, 6, requires_grad=True)
    f_t = torch.randn(3, 6)
    disc.eval()
    out = adv(f_s, f_t)
    with torch.no_grad():
        d = disc(torch.cat([f_s, f_t])).reshape(-1)
    want = 0.5 * (F.softplus(-d[:5]).mean() + F.softplus(d[5:]).mean())
    assert out.item() == pytest.approx(want.item(), rel=1e-6)
    acc = 0.5 * ((d[:5] > 0).float().mean() + (d[5:] <= 0).float().mean())
    assert adv.domain_accuracy == pytest.approx(acc.item())
    out.backward()
    # the features see the reversed gradient of the discriminator loss
    f2 = f_s.detach().clone().requires_grad_(True)
    plain = 0.5 * (F.softplus(-disc(f2).reshape(-1)).mean() + F.softplus(disc(f_t).reshape(-1)).mean())
    plain.backward()
    assert torch.allclose(f_s.grad, -f2.grad, atol=1e-7)


# ----------------------------------------------------------------------------- KD
def test_confidence_mask_is_strict():
    p = torch.tensor([[0.6, 0.3, 0.1], [0.61, 0.39, 0.0], [0.5, 0.5, 0.0], [0.2, 0.1, 0.7],
                      [0.59999, 0.2, 0.20001]])
    assert confidence_mask(p, 0.6).tolist() == [False, True, False, True, False]


def test_kd_drops_sample_at_threshold_from_logits():
    # logits log([0.6, 0.4]) give a max probability of exactly 0.6 in float64 -> dropped
    t = torch.log(torch.tensor([[0.6, 0.4], [0.9, 0.1], [0.3, 0.7], [0.55, 0.45]], dtype=DT))
    assert torch.softmax(t, 1)[0, 0].item() == 0.6
    kd = MaskedDistillationLoss(0.6)
    kd(torch.zeros_like(t), t)
    assert kd.last_mask.tolist() == [False, True, True, False]
    assert kd.num_kept == 2 and kd.kept_fraction == pytest.approx(0.5)
    # float32: 0.6 is compared in the tensor's precision, so an entry of 0.6 is still dropped
    assert confidence_mask(torch.tensor([[0.6, 0.4]], dtype=torch.float32), 0.6).tolist() == [False]


@pytest.mark.parametrize("direction", ["hinton", "paper"])
def test_kd_hand_computed(direction):
    p_tc = [[0.9, 0.05, 0.05], [0.4, 0.35, 0.25], [0.1, 0.7, 0.2]]  # sample 1 dropped
    p_st = [[0.5, 0.3, 0.2], [0.2, 0.2, 0.6], [0.3, 0.3, 0.4]]
    t = torch.log(torch.tensor(p_tc, dtype=DT))
    s = torch.log(torch.tensor(p_st, dtype=DT)) + 3.0  # logits, shifted: softmax unchanged
    kd = MaskedDistillationLoss(0.6, direction=direction)
    got = kd(s, t).item()
    terms = []
    for i in (0, 2):
        if direction == "hinton":
            terms.append(-sum(p_tc[i][c] * math.log(p_st[i][c]) for c in range(3)))
        else:
            terms.append(-sum(p_st[i][c] * math.log(p_tc[i][c]) for c in range(3)))
    assert got == pytest.approx(sum(terms) / 2, rel=1e-12)
    assert kd.kept_fraction == pytest.approx(2 / 3)


def test_kd_gradients_student_only_and_empty_mask():
    s = torch.randn(4, 5, requires_grad=True)
    t = torch.randn(4, 5, requires_grad=True)
    for direction in ("hinton", "paper"):
        kd = MaskedDistillationLoss(0.0, direction=direction)
        kd(s, 10 * t).backward()
        assert t.grad is None and s.grad is not None and s.grad.abs().sum() > 0
        s.grad = None
    kd = MaskedDistillationLoss(0.6)
    out = kd(s, torch.zeros(4, 5))  # uniform teacher: max prob 0.2, nothing kept
    assert out.item() == 0.0 and out.requires_grad and kd.kept_fraction == 0.0
    out.backward()
    assert torch.equal(s.grad, torch.zeros_like(s))


def test_kd_extreme_logits_are_finite():
    s = torch.tensor([[1000.0, -1000.0, 0.0]], requires_grad=True)
    t = torch.tensor([[-1000.0, 1000.0, 0.0]])
    for direction in ("hinton", "paper"):
        out = MaskedDistillationLoss(0.6, direction=direction)(s, t)
        assert torch.isfinite(out)


# ----------------------------------------------------------------------------- schedules
def test_warmup_delta():
    assert warmup_delta(0, 100) == 0.0
    assert warmup_delta(50, 100) == pytest.approx(2 / (1 + math.exp(-5)) - 1)
    assert warmup_delta(100, 100) == pytest.approx(2 / (1 + math.exp(-10)) - 1)
    assert warmup_delta(10, 20) == pytest.approx(warmup_delta(50, 100))
    with pytest.raises(ValueError):
        warmup_delta(1, 0)


def test_annealed_lr_and_apply():
    assert annealed_lr(0.01, 0, 100) == 0.01
    assert annealed_lr(0.01, 100, 100) == pytest.approx(0.01 / 11**0.75)
    w1, w2 = torch.nn.Parameter(torch.zeros(1)), torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.SGD([{"params": [w1], "lr": 1e-3}, {"params": [w2], "lr": 1e-2}], lr=1e-2, momentum=0.9)
    lrs = apply_annealing(opt, [1e-3, 1e-2], 100, 100)
    assert [g["lr"] for g in opt.param_groups] == lrs
    assert lrs == pytest.approx([1e-3 / 11**0.75, 1e-2 / 11**0.75])
    # base_lrs=None: eta0 recorded from the groups on the first call, reused afterwards
    opt2 = torch.optim.SGD([{"params": [w1], "lr": 1e-3}, {"params": [w2], "lr": 1e-2}], lr=1e-2)
    apply_annealing(opt2, None, 50, 100)
    lrs2 = apply_annealing(opt2, None, 100, 100)
    assert lrs2 == pytest.approx([1e-3 / 11**0.75, 1e-2 / 11**0.75])
    with pytest.raises(ValueError):
        apply_annealing(opt, [1e-3], 0, 100)


# ----------------------------------------------------------------------------- LMMD vs the DSAN reference
def _dsan_reference_lmmd(source, target, s_label, t_prob, class_num, kernel_mul=2.0, kernel_num=5):
    """A direct transcription of the DSAN reference semantics (easezyc/deep-transfer-learning,
    ``DSAN/lmmd.py``: ``guassian_kernel``, ``cal_weight``, ``get_loss``), written independently
    of the project's code: explicit broadcast distances, per-batch weight matrices from numpy."""
    import numpy as np

    n = source.shape[0] + target.shape[0]
    total = torch.cat([source, target], 0)
    d = ((total.unsqueeze(0) - total.unsqueeze(1)) ** 2).sum(2)
    bw = d.detach().sum() / (n * n - n) / kernel_mul ** (kernel_num // 2)
    kernels = sum(torch.exp(-d / (bw * kernel_mul ** i)) for i in range(kernel_num))
    s_lab = s_label.numpy()
    s_vec = np.eye(class_num)[s_lab]
    s_sum = s_vec.sum(0, keepdims=True)
    s_sum[s_sum == 0] = 100
    s_vec = s_vec / s_sum
    t_lab = t_prob.detach().numpy().argmax(1)
    t_vec = t_prob.detach().numpy().astype(np.float64)
    t_sum = t_vec.sum(0, keepdims=True)
    t_sum[t_sum == 0] = 100
    t_vec = t_vec / t_sum
    index = sorted(set(s_lab.tolist()) & set(t_lab.tolist()))
    mask = np.zeros((len(s_lab), class_num))
    mask[:, index] = 1
    s_vec, t_vec = s_vec * mask, t_vec * mask
    if not index:
        return source.sum() * 0.0
    w_ss, w_tt, w_st = (torch.from_numpy(a / len(index)) for a in (s_vec @ s_vec.T, t_vec @ t_vec.T, s_vec @ t_vec.T))
    b = source.shape[0]
    return (w_ss * kernels[:b, :b] + w_tt * kernels[b:, b:] - 2 * w_st * kernels[:b, b:]).sum()


@pytest.mark.parametrize("batch,missing", [(16, False), (16, True), (32, False), (32, True)])
def test_lmmd_equals_the_dsan_reference_in_value_and_gradient(batch, missing):
    g = torch.Generator().manual_seed(batch + missing)
    c = 7
    zs = torch.randn(batch, 24, generator=g, dtype=torch.float64, requires_grad=True)
    zt = torch.randn(batch, 24, generator=g, dtype=torch.float64, requires_grad=True)
    hi = 4 if missing else c  # classes 4..6 absent from the source batch
    ys = torch.randint(0, hi, (batch,), generator=g)
    logits = torch.randn(batch, c, generator=g, dtype=torch.float64) * 2
    if missing:
        logits[:, 2] -= 10  # class 2 never a target pseudo-label
    pt = torch.softmax(logits, 1)
    ours = LMMDLoss(c)(zs, zt, ys, pt)
    ref = _dsan_reference_lmmd(zs, zt, ys, pt, c)
    assert abs(float(ours) - float(ref)) < 1e-6
    g1 = torch.autograd.grad(ours, (zs, zt))
    g2 = torch.autograd.grad(ref, (zs, zt))
    for a, b in zip(g1, g2):
        assert (a - b).abs().max() < 1e-6


def test_lmmd_stacked_equals_per_model_and_estimate_is_near_zero_for_one_distribution():
    g = torch.Generator().manual_seed(3)
    zs, zt = torch.randn(3, 32, 10, generator=g), torch.randn(3, 32, 10, generator=g)
    ys = torch.randint(0, 4, (3, 32), generator=g)
    pt = torch.softmax(torch.randn(3, 32, 4, generator=g), -1)
    loss = LMMDLoss(4)
    stacked = loss(zs, zt, ys, pt)
    est = loss.last_estimate.clone()
    for m in range(3):
        assert torch.allclose(stacked[m], loss(zs[m], zt[m], ys[m], pt[m]), atol=1e-6)
        assert torch.allclose(est[m], loss.last_estimate, atol=1e-6)
    # same distribution: the V-statistic carries the constant diagonal (~2.7 here), the estimate ~0
    same = LMMDLoss(4)
    vals, ests = [], []
    for s in range(20):
        gg = torch.Generator().manual_seed(100 + s)
        a, b = torch.randn(16, 10, generator=gg), torch.randn(16, 10, generator=gg)
        y = torch.arange(16) % 4
        p = torch.nn.functional.one_hot(torch.arange(16) % 4, 4).float()
        vals.append(float(same(a, b, y, p)))
        ests.append(float(same.last_estimate))
    assert sum(vals) / 20 > 1.0 and abs(sum(ests) / 20) < 0.1
    # a shifted target: the estimate grows
    shifted = LMMDLoss(4)
    shifted(torch.randn(16, 10, generator=g), torch.randn(16, 10, generator=g) + 2.0, torch.arange(16) % 4,
            torch.nn.functional.one_hot(torch.arange(16) % 4, 4).float())
    assert float(shifted.last_estimate) > 0.5


def test_kd_stacked_equals_per_model():
    g = torch.Generator().manual_seed(4)
    s, t = torch.randn(2, 10, 5, generator=g), torch.randn(2, 10, 5, generator=g) * 3
    kd = MaskedDistillationLoss(0.6)
    both = kd(s, t)
    for m in range(2):
        assert torch.allclose(both[m], kd(s[m], t[m]), atol=1e-6)

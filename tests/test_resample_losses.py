"""Resampling statistics and the SCOPE losses against brute-force loops."""

import math

import pytest
import torch

from scope_torch import losses
from scope_torch.metrics import e_agg, rotation_angle
from scope_torch.resample import low_variance_resample, normalize_log_weights
from scope_torch.scope import se2_weighted_mean

D = torch.float64


def test_normalize_log_weights_no_underflow():
    lw = torch.tensor([[-1e4, -1e4 - 1.0, -1e4 - 2.0], [-torch.inf, -torch.inf, -torch.inf]])
    out = normalize_log_weights(lw)
    assert torch.allclose(out.exp().sum(-1), torch.ones(2))
    assert torch.allclose(out[1].exp(), torch.full((3,), 1 / 3))
    ref = torch.softmax(torch.tensor([0.0, -1.0, -2.0]), 0)
    assert torch.allclose(out[0].exp(), ref)


def test_low_variance_resample_counts_and_unbiased():
    gen = torch.Generator().manual_seed(0)
    n = 16
    w = torch.rand(n, dtype=D, generator=gen) ** 3
    w = w / w.sum()
    trials = 4000
    idx = low_variance_resample(w.log().expand(trials, n), generator=gen)
    counts = torch.nn.functional.one_hot(idx, n).sum(-2).to(D)  # (trials, n)
    # systematic resampling: each count is floor(n w) or ceil(n w)
    assert torch.all(counts >= torch.floor(n * w) - 1e-9)
    assert torch.all(counts <= torch.ceil(n * w) + 1e-9)
    # unbiased: the mean count is n w; the count is Bernoulli around floor(nw), var <= 1/4
    se = 0.5 / math.sqrt(trials)
    assert torch.all((counts.mean(0) - n * w).abs() < 5 * se)


def test_resample_keeps_only_positive_weights():
    lw = torch.tensor([-torch.inf, 0.0, -torch.inf, 0.0])
    idx = low_variance_resample(lw.expand(100, 4), generator=torch.Generator().manual_seed(1))
    assert set(idx.unique().tolist()) <= {1, 3}


def _brute_pair(a, wa, b, wb):
    tot = 0.0
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            tot += float(wa[i] * wb[j] * (a[i] - b[j]).norm())
    return tot


def test_contact_and_force_losses_match_brute_force():
    gen = torch.Generator().manual_seed(2)
    P, T, N = 3, 4, 5
    pp = torch.randn(P, N, 3, dtype=D, generator=gen)
    pt = torch.randn(T, N, 3, dtype=D, generator=gen)
    wp = torch.softmax(torch.randn(P, N, dtype=D, generator=gen), -1)
    wt = torch.softmax(torch.randn(T, N, dtype=D, generator=gen), -1)
    lc = losses.contact_consistency(pp[:, None], wp[:, None], pt[None], wt[None])
    lf = losses.force_alignment(pp[:, None], wp[:, None], pt[None], wt[None])
    assert lc.shape == (P, T)
    for i in range(P):
        for j in range(T):
            assert lc[i, j] == pytest.approx(_brute_pair(pp[i], wp[i], pt[j], wt[j]), rel=1e-12)
            assert lf[i, j] == pytest.approx(_brute_pair(pp[i], wp[i], -pt[j], wt[j]), rel=1e-12)


def test_penetration_losses():
    d = torch.tensor([[-0.001, 0.002, -0.0005, 0.01], [0.1, 0.2, 0.3, 0.4]], dtype=D)
    assert losses.penetration_count(d).tolist() == [2.0, 0.0]
    assert losses.penetration_loss(d, eps_pp=1).tolist() == [1.0, 0.0]
    assert losses.penetration_loss(d, eps_pp=3).tolist() == [0.0, 0.0]
    assert losses.penetration_smooth(d).tolist() == pytest.approx([0.0015, 0.0])
    # gradient of the smooth version pushes points outward (towards larger sdf)
    dd = d.clone().requires_grad_(True)
    losses.penetration_smooth(dd).sum().backward()
    assert dd.grad.tolist() == [[-1.0, 0.0, -1.0, 0.0], [0.0, 0.0, 0.0, 0.0]]


def test_scope_score_switches():
    a, b, c = (torch.tensor([1.0]), torch.tensor([2.0]), torch.tensor([3.0]))
    assert float(losses.scope_score(a, b, c, 0.5, 10.0)) == 0.5 + 20 + 3
    assert float(losses.scope_score(None, b, None, 0.5, 10.0)) == 20
    with pytest.raises(ValueError, match="at least one"):
        losses.scope_score(None, None, None, 1, 1)


def test_se2_weighted_mean_circular():
    xzt = torch.tensor([[0.0, 0.0, math.pi - 0.1], [0.02, 0.04, -math.pi + 0.1]], dtype=D)
    m = se2_weighted_mean(xzt, torch.tensor([1.0, 1.0], dtype=D))
    assert m[:2].tolist() == pytest.approx([0.01, 0.02])
    assert abs(abs(float(m[2])) - math.pi) < 1e-12  # wraps through pi, not 0
    m = se2_weighted_mean(xzt[:, [0, 1, 2]] * torch.tensor([1, 1, 0.0]), torch.tensor([3.0, 1.0]))
    assert m[:2].tolist() == pytest.approx([0.005, 0.01])


def test_e_agg_matches_paper_row():
    # the paper's full-method row: 1.03 + 1.16 + 5.25 * rad(4.94) + 5 * rad(6.44) = 3.20
    v = e_agg(
        {"poker": 1.03, "tool": 1.16},
        {"poker": 4.94, "tool": 6.44},
        {"poker": 0.0525, "tool": 0.05},
    )
    assert v == pytest.approx(3.20, abs=0.006)


def test_rotation_angle():
    from scope_torch.geometry import rot_y

    a = torch.tensor([0.0, 0.3, -2.0, math.pi - 1e-9], dtype=D)
    b = torch.tensor([0.1, -0.3, 2.0, 0.0], dtype=D)
    ang = rotation_angle(rot_y(a), rot_y(b))
    ref = (torch.remainder(b - a + math.pi, 2 * math.pi) - math.pi).abs()
    assert torch.allclose(ang, ref, atol=1e-7)

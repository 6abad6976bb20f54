"""Resampling statistics of the particle-filter utilities, and the weighted SE(2) mean of a
particle set."""

import math

import torch

from scope_torch.resample import low_variance_resample, normalize_log_weights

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


def test_low_variance_resample_of_normalized_log_weights():
    """``normalized=True`` skips the normalisation: on log-weights that normalize_log_weights
    returned (-inf entries included) it draws what the default draws, row by row and from the
    same offsets, in float64 and float32; the default still normalises unnormalised input."""
    gen = torch.Generator().manual_seed(5)
    for dt in (torch.float64, torch.float32):
        raw = 30 * torch.randn(6, 40, 50, dtype=dt, generator=gen)
        raw[0, :, ::3] = -torch.inf
        lw = normalize_log_weights(raw)
        u = torch.rand(6, 40, dtype=dt, generator=gen)
        want = low_variance_resample(lw, 64, u=u)
        assert torch.equal(low_variance_resample(lw, 64, u=u, normalized=True), want)
        assert torch.equal(low_variance_resample(raw, 64, u=u), want)
        zero = torch.arange(0, 50, 3)  # the -inf entries are never drawn
        assert not bool(
            torch.isin(low_variance_resample(lw[0], u=u[0], normalized=True), zero).any()
        )

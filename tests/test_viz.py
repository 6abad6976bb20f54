"""The figures' statistics (scope_torch.viz): weighted quantiles for the error bands."""

import numpy as np
import pytest
import torch

from scope_torch.viz import weighted_quantiles


def test_equal_weights_give_numpys_inverted_cdf_quantiles():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(37, generator=g, dtype=torch.float64)
    q = (0.013, 0.025, 0.31, 0.5, 0.77, 0.975, 1.0)  # none a multiple of 1/37
    got = weighted_quantiles(x, torch.full((37,), 3.0, dtype=torch.float64), q)
    want = np.quantile(x.numpy(), q, method="inverted_cdf")
    assert got.tolist() == want.tolist()  # the same order statistics, picked, not computed


def test_weights_count_as_repeats_and_negligible_ones_do_not_move_the_band():
    # value v with integer weight n is n repeats of v: the repeated sample's quantiles
    x = torch.tensor([5.0, 1.0, 3.0], dtype=torch.float64)
    w = torch.tensor([1.0, 2.0, 4.0], dtype=torch.float64)
    q = (0.1, 0.3, 0.5, 0.9, 0.97)
    rep = np.repeat([5.0, 1.0, 3.0], [1, 2, 4])
    assert (
        weighted_quantiles(x, w, q).tolist() == np.quantile(rep, q, method="inverted_cdf").tolist()
    )
    # an outlier of weight 1e-12 next to ten of weight 1: the 97.5 % quantile stays 10
    x = torch.tensor([*range(1, 11), 1000.0], dtype=torch.float64)
    w = torch.tensor([1.0] * 10 + [1e-12], dtype=torch.float64)
    assert weighted_quantiles(x, w, (0.025, 0.975)).tolist() == [1.0, 10.0]


def test_quantiles_of_errors_stay_at_or_above_zero_where_mean_minus_two_sd_does_not():
    e = torch.tensor([0.1, 0.1, 0.2, 0.1, 4.0], dtype=torch.float64)  # errors: one far off
    w = torch.full((5,), 0.2, dtype=torch.float64)
    lo, med, hi = weighted_quantiles(e, w, (0.025, 0.5, 0.975)).tolist()
    assert float(e.mean() - 2 * e.std(correction=0)) < 0  # the former band's lower edge
    assert (lo, med, hi) == (0.1, 0.1, 4.0)


@pytest.mark.parametrize(
    "x,w,q,msg",
    [
        ([1.0, 2.0], [1.0], (0.5,), "x and w must be"),
        ([1.0, 2.0], [1.0, -1.0], (0.5,), "w must be >= 0"),
        ([1.0, 2.0], [0.0, 0.0], (0.5,), "positive sum"),
        ([1.0, 2.0], [1.0, 1.0], (1.5,), "q must lie in"),
    ],
)
def test_bad_input_is_named(x, w, q, msg):
    with pytest.raises(ValueError, match=msg):
        weighted_quantiles(torch.tensor(x), torch.tensor(w), q)

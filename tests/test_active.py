"""Next-touch selection: the information criterion against independent estimates, and the
selector's behaviour on constructed and simulated cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats
from scipy.special import logsumexp

from scope_torch.active import _binary_entropy, _mixture_information

D = torch.float64


def _nested_mc(mu: np.ndarray, v: np.ndarray, R: np.ndarray, n: int, seed: int) -> float:
    """Independent nested Monte Carlo of I(y; i), y = mu_i + e, e ~ N(0, R), with scipy: draw
    i ~ v, then y, and average log p(y | i) - log sum_j v_j p(y | j)."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(v), size=n, p=v)
    y = mu[idx] + rng.multivariate_normal(np.zeros(len(R)), R, size=n)
    comp = np.stack([stats.multivariate_normal(m, R).logpdf(y) for m in mu], -1)  # (n, J)
    own = comp[np.arange(n), idx]
    return float(np.mean(own - logsumexp(comp + np.log(v), -1)))


@pytest.mark.parametrize("sep", [0.3, 1.0, 3.0])
def test_mixture_information_against_nested_monte_carlo(sep):
    """Three components in 4-D at separations of 0.3, 1 and 3 noise sigmas: our common-random-
    number estimate (2048 draws per component) and scipy's nested MC (40,000 draws) agree
    within their Monte Carlo error (a few 0.01 nats)."""
    g = np.random.default_rng(1)
    R = np.diag([1.0, 0.5, 2.0, 1.5])
    mu = sep * g.normal(size=(3, 4)) * np.sqrt(np.diag(R))
    v = np.array([0.5, 0.3, 0.2])
    ours = _mixture_information(
        torch.tensor(mu)[None],
        torch.tensor(v)[None],
        torch.tensor(R),
        2048,
        torch.Generator().manual_seed(0),
    )
    ref = _nested_mc(mu, v, R, 40_000, seed=2)
    assert float(ours[0]) == pytest.approx(ref, abs=0.03)
    assert 0.0 <= float(ours[0]) <= float(-(v * np.log(v)).sum()) + 0.03  # <= H(i)


def test_mixture_information_is_the_direct_formula():
    """The estimator's algebra (whitened distances expanded, no (n, S, n, d) tensor) against
    the formula written out: the same noise draws, log N(y; mu_i) - log sum_j v_j N(y; mu_j)
    at y = mu_i + L e with the densities' full quadratic forms (scipy), averaged. The same
    quantity in two arrangements of float64 arithmetic: 1e-10."""
    g = torch.Generator().manual_seed(3)
    n, d, S = 6, 12, 16
    mu = 3 * torch.randn(2, n, d, generator=g, dtype=D)
    v = torch.rand(2, n, generator=g, dtype=D)
    v[0, :2] = 0.0  # components of weight zero
    v = v / v.sum(-1, keepdim=True)
    A = torch.randn(d, d, generator=g, dtype=D)
    R = A @ A.T + 0.5 * torch.eye(d, dtype=D)
    got = _mixture_information(mu, v, R, S, torch.Generator().manual_seed(7))
    eps = torch.randn(S, d, generator=torch.Generator().manual_seed(7), dtype=D).numpy()
    L = np.linalg.cholesky(R.numpy())
    for b in range(2):
        m, w = mu[b].numpy(), v[b].numpy()
        total = 0.0
        for i in np.flatnonzero(w > 0):
            y = m[i] + eps @ L.T  # (S, d)
            comp = np.stack(
                [stats.multivariate_normal(m[k], R.numpy()).logpdf(y) for k in range(n)], -1
            )
            with np.errstate(divide="ignore"):
                mix = logsumexp(comp + np.log(w), -1)
            total += w[i] * float(np.mean(comp[:, i] - mix))
        assert float(got[b]) == pytest.approx(total, rel=1e-10, abs=1e-10)


def test_mixture_information_limits():
    R = torch.eye(3, dtype=D)
    gen = torch.Generator().manual_seed(0)
    same = torch.zeros(1, 2, 3, dtype=D)  # identical predictions: nothing to learn
    assert float(
        _mixture_information(same, torch.tensor([[0.5, 0.5]], dtype=D), R, 256, gen)
    ) == pytest.approx(0.0, abs=1e-12)
    far = torch.tensor([[[0.0, 0, 0], [50.0, 0, 0]]], dtype=D)  # separable: log 2
    got = _mixture_information(far, torch.tensor([[0.5, 0.5]], dtype=D), R, 256, gen)
    assert float(got) == pytest.approx(math.log(2), abs=1e-9)
    # a zero-weight component does not count
    got = _mixture_information(far, torch.tensor([[1.0, 0.0]], dtype=D), R, 256, gen)
    assert float(got) == pytest.approx(0.0, abs=1e-12)


def test_gaussian_approximation_agrees_for_a_narrow_belief():
    """For predictions spread well below the noise, I ~ 0.5 log det(I + R^-1 Sigma)."""
    g = torch.Generator().manual_seed(3)
    R = torch.diag(torch.tensor([1.0, 2.0, 0.5], dtype=D))
    mu = 0.05 * torch.randn(1, 8, 3, generator=g, dtype=D)
    v = torch.full((1, 8), 1 / 8, dtype=D)
    mc = float(_mixture_information(mu, v, R, 4096, torch.Generator().manual_seed(0)))
    dev = mu[0] - mu[0].mean(0)
    cov = dev.T @ dev / 8
    gauss = 0.5 * float(torch.logdet(torch.eye(3, dtype=D) + torch.linalg.solve(R, cov)))
    assert mc == pytest.approx(gauss, rel=0.1, abs=2e-4)


def test_binary_entropy():
    p = torch.tensor([0.0, 0.5, 1.0, 0.1], dtype=D)
    h = _binary_entropy(p)
    assert h.tolist()[:3] == [0.0, pytest.approx(math.log(2)), 0.0]
    assert float(h[3]) == pytest.approx(-(0.1 * math.log(0.1) + 0.9 * math.log(0.9)))


# ------------------------------------------------------------------------------ on a touch rig
@pytest.fixture(scope="module")
def rig():
    from scope_torch import sim

    return sim.TouchRig(seed=3)


def _belief(rig, tool_xzt):
    """A two-pair belief at the nominal poker, the tool at the given hand-plane offsets."""
    from types import SimpleNamespace

    from scope_torch import geometry as geo
    from scope_torch.scope import PoseBelief, ScopeConfig

    ev = rig.touch(None)
    n = len(tool_xzt)
    x_t = torch.tensor(tool_xzt, dtype=D)
    x_p = torch.zeros(n, 3, dtype=D)
    poses = {
        k: PoseBelief(
            x,
            geo.se2_to_matrix(x) @ getattr(rig, k).T_ee_obj_nominal.to(D),
            torch.full((n,), -math.log(n), dtype=D),
        )
        for k, x in (("poker", x_p), ("tool", x_t))
    }
    return SimpleNamespace(events=[ev], poses=poses, config=ScopeConfig())


def test_info_gain_ranks_an_informative_poke_above_an_uninformative_one(rig):
    """Two tool hypotheses 3 cm apart along x_E. A candidate whose stroke meets the tool under
    one hypothesis only is worth log 2 nats at least (hit or miss tells them apart); the same
    stroke lifted 30 cm clear of both is worth nothing."""
    from scope_torch.active import CandidateSet, predict_touches, select_touch, touch_scores

    res = _belief(rig, [[0.0, 0.0, 0.0], [0.03, 0.0, 0.0]])
    c = rig.candidates
    pred = predict_touches(res, c)
    split = (pred.hit[:, 0] != pred.hit[:, 1]).nonzero()[:, 0]
    assert split.numel() > 0  # some candidate tells the two apart by hit/miss
    a = int(split[0])
    path = c.T_world_ee_path[[a, a]].clone()
    path[1, :, 2, 3] += 0.30  # the same stroke, 30 cm higher: misses both
    two = CandidateSet(path, c.T_world_ee_tool, c.direction_ee[[a, a]])
    i, s = select_touch(res, two, policy="info_gain", seed=0, return_scores=True)
    assert i == 0 and float(s[0]) >= math.log(2) - 1e-9 and float(s[1]) == pytest.approx(0.0)
    # determinism with a seed; the Gaussian variant agrees on the ranking here
    assert torch.equal(s, touch_scores(res, two, policy="info_gain", seed=0))
    g = touch_scores(res, two, policy="info_gain_gauss")
    assert float(g[0]) > float(g[1])
    # random: a permutation-free uniform score, reproducible
    r1, r2 = (touch_scores(res, c, policy="random", seed=5) for _ in range(2))
    assert torch.equal(r1, r2) and r1.shape == (len(c),)


def test_selection_batched_over_trials_equals_each_trial(rig):
    from scope_torch import sim
    from scope_torch.active import CandidateSet, touch_scores
    from scope_torch.events import stack_events
    from scope_torch.scope import Scope, ScopeConfig

    rig2 = sim.TouchRig(seed=4)
    rigs = [rig, rig2]
    for r in rigs:
        r.restart()
    cfg = ScopeConfig(n_os=2, n_cs=4)
    evs = [r.touch(None) for r in rigs]
    one = [Scope(cfg).run(e, seed=1) for e in evs]
    both = Scope(cfg).run_batch(stack_events(evs), seed=1)
    cands = CandidateSet.stack([r.candidates for r in rigs])
    # score the batched result's own belief per trial: slice it by hand
    s_b = touch_scores(both, cands, seed=0)
    assert s_b.shape == (2, len(rig.candidates))
    for b, r in enumerate(rigs):
        from types import SimpleNamespace

        part = SimpleNamespace(
            events=[both.events[-1][b]],
            poses={k: _pose_of_trial(both.poses[k], b) for k in ("poker", "tool")},
            config=cfg,
        )
        s_1 = touch_scores(part, r.candidates, seed=0)
        torch.testing.assert_close(s_b[b], s_1, rtol=1e-9, atol=1e-9)
    assert one[0].events[0] is evs[0]
    with pytest.raises(ValueError, match=r"T_world_ee_path must have shape \(\*B, K"):
        touch_scores(both, rig.candidates)
    with pytest.raises(ValueError, match="policy must be one of"):
        touch_scores(both, cands, policy="greedy")


def _pose_of_trial(p, b):
    from scope_torch.scope import PoseBelief

    return PoseBelief(p.xzt[b], p.T_ee_obj[b], p.log_weights[b])


def test_info_gain_hit_prices_a_likely_miss():
    """policy "info_gain_hit" scores p_c * I_c^hit: on a constructed prediction, a candidate
    that hits under half the pairs with identical wrenches earns info_gain's log 2 (the split)
    but nothing here, while one that hits under every pair with separated wrenches earns the
    same wrench information under both policies (its split is certain)."""
    from types import SimpleNamespace

    from scope_torch.active import TouchPrediction, touch_scores
    from scope_torch.scope import PoseBelief, ScopeConfig

    n = 2
    hit = torch.tensor([[True, False], [True, True]])
    wrench = torch.zeros(2, n, 12, dtype=D)
    wrench[1, 1, 0] = 50.0  # far apart against the noise: ~log 2 nats of wrench information
    pred = TouchPrediction(hit, wrench, torch.full((n,), 0.5, dtype=D))
    cov = torch.eye(6, dtype=D) * 0.01
    arm = SimpleNamespace(wrench_cov=cov)
    ev = SimpleNamespace(tool=arm, poker=arm, batch_shape=())
    x = torch.zeros(n, 3, dtype=D)
    poses = {k: PoseBelief(x, torch.eye(4, dtype=D).expand(n, 4, 4), x[:, 0]) for k in "ab"}
    res = SimpleNamespace(events=[ev], poses=poses, config=ScopeConfig())
    eye = torch.eye(4, dtype=D)
    cands = SimpleNamespace(
        T_world_ee_path=eye.expand(2, 3, 4, 4),
        T_world_ee_tool=eye,
        direction_ee=torch.zeros(2, 3, dtype=D),
    )
    full = touch_scores(res, cands, policy="info_gain", seed=0, prediction=pred)
    hits = touch_scores(res, cands, policy="info_gain_hit", seed=0, prediction=pred)
    assert float(full[0]) == pytest.approx(math.log(2), abs=1e-9)
    assert float(hits[0]) == pytest.approx(0.0, abs=1e-9)
    assert float(hits[1]) == pytest.approx(float(full[1]), abs=1e-12)
    assert float(hits[1]) > 0.5


def test_select_touch_counts_near_equal_scores_as_ties(monkeypatch):
    """Scores within TIE_NATS of the best are ties, and ties go to the lower index: many
    candidates reach the belief's whole entropy, and rounding must not choose among them. A
    clear winner (1e-3 nats ahead) still wins; batched rows are decided each on its own."""
    import scope_torch.active as A

    rows = torch.tensor(
        [[1.0, math.log(10) - 4e-16, math.log(10), 0.5], [1.0, 2.0 - 1e-3, 2.0, 2.0 - 1e-9]],
        dtype=D,
    )
    monkeypatch.setattr(A, "touch_scores", lambda *a, **k: rows)
    i, s = A.select_touch(None, None, return_scores=True)
    assert i.tolist() == [1, 2] and torch.equal(s, rows)
    monkeypatch.setattr(A, "touch_scores", lambda *a, **k: rows[0])
    assert A.select_touch(None, None) == 1
    assert A.TIE_NATS == pytest.approx(1e-6)

"""The several-touch pose search: the CEM on constructed scores, the posterior chains on
densities with a known mean and spread, the model-error floor, the pairwise scores against the
full tables, and the search inside SCOPE (monotone, valid, scored as the joint contact model
says, off for one touch)."""

import dataclasses
import json
import math

import pytest
import torch

from scope_torch import contact_model, sim
from scope_torch import geometry as geo
from scope_torch.pose_search import PoseSearchConfig, sample_chains, search_pairs
from scope_torch.scope import Scope, ScopeConfig

D = torch.float64
BOX = {"poker": torch.tensor([0.01, 0.01, 0.7], dtype=D), "tool": torch.tensor([0.03, 0.03, 0.7])}


def _draw(B, gen):
    def draw(k, m):
        return (2 * torch.rand(*B, m, 3, generator=gen, dtype=D) - 1) * BOX[k].to(D)

    return draw


def _quadratic(a, b, scale):
    """A pair score with a known minimum per trial: (a, b) of shape (B, 3); coupled, so the
    best poker hypothesis depends on the tool's."""

    def score(xp, xt):
        dp = (xp - a[:, None]) / scale["poker"]
        dt = (xt - b[:, None]) / scale["tool"]
        S = dp.square().sum(-1)[..., :, None] + dt.square().sum(-1)[..., None, :]
        cross = (dp[..., :, None, 2] - dt[..., None, :, 2]).square()
        return S + cross

    return score


def test_search_finds_the_minimum_of_a_constructed_score():
    gen = torch.Generator().manual_seed(0)
    B = (4,)
    a = (2 * torch.rand(4, 3, generator=gen, dtype=D) - 1) * BOX["poker"] * 0.8
    b = (2 * torch.rand(4, 3, generator=gen, dtype=D) - 1) * BOX["tool"].to(D) * 0.8
    scale = {k: v.to(D) * 0.03 for k, v in BOX.items()}
    draw = _draw(B, gen)
    start = {"poker": draw("poker", 5), "tool": draw("tool", 5)}
    cfg = PoseSearchConfig(n=32, iterations=30)
    r = search_pairs(_quadratic(a, b, scale), start, draw, BOX, 10, cfg, gen)
    assert r.xzt["poker"].shape == (4, 10, 3) and r.score.shape == (4, 10)
    # sorted, best first; better than where it started
    assert bool((r.score[:, 1:] >= r.score[:, :-1]).all())
    assert bool((r.score[:, 0] <= r.start_score).all())
    # the minimum, within one unit of the score's scale (3 % of the box; the last moves are 2.4 %)
    err_p = ((r.xzt["poker"][:, 0] - a) / scale["poker"]).abs()
    err_t = ((r.xzt["tool"][:, 0] - b) / scale["tool"]).abs()
    assert float(r.score[:, 0].max()) < 1.0, r.score[:, 0]  # S = 1: one scale unit away
    assert float(err_p.max()) < 1.0 and float(err_t.max()) < 1.0, (err_p, err_t)
    # the archive's pairs are distinct pairs
    pairs = torch.cat((r.xzt["poker"], r.xzt["tool"]), -1)  # (B, 10, 6)
    d = (pairs[:, :, None] - pairs[:, None, :]).abs().amax(-1)
    off = ~torch.eye(10, dtype=torch.bool)
    assert bool((d[:, off] > 0).all())
    # inside the box
    for k in BOX:
        assert bool((r.xzt[k].abs() <= BOX[k].to(D) + 1e-15).all())


def test_search_keeps_the_start_when_nothing_is_better_and_is_deterministic():
    """The starting pairs are scored in the first iteration: a score whose minimum is the first
    start pair returns it, exactly, as the best."""
    B = (3,)
    gen = torch.Generator().manual_seed(1)
    draw = _draw(B, gen)
    start = {"poker": draw("poker", 4), "tool": draw("tool", 4)}
    a, b = start["poker"][:, 0].clone(), start["tool"][:, 0].clone()
    scale = {k: torch.ones(3, dtype=D) for k in BOX}  # flat: moves barely change the score
    score = _quadratic(a, b, scale)

    def run(seed):
        g = torch.Generator().manual_seed(seed)
        st = {k: v.clone() for k, v in start.items()}
        return search_pairs(score, st, _draw(B, g), BOX, 4, PoseSearchConfig(n=16), g)

    r1, r2, r3 = run(5), run(5), run(6)
    assert float(r1.start_score.abs().max()) == 0.0
    assert torch.equal(r1.xzt["poker"][:, 0], a) and torch.equal(r1.xzt["tool"][:, 0], b)
    assert torch.equal(r1.score, r2.score) and torch.equal(r1.xzt["tool"], r2.xzt["tool"])
    assert not torch.equal(r1.xzt["tool"][:, 1:], r3.xzt["tool"][:, 1:])


def test_search_never_keeps_an_infinite_score():
    """Invalid hypotheses score inf and are never kept when valid ones exist."""
    B = (2,)
    gen = torch.Generator().manual_seed(2)
    draw = _draw(B, gen)
    start = {"poker": draw("poker", 3), "tool": draw("tool", 3)}

    def score(xp, xt):
        S = xp[..., :, None, 0] ** 2 + xt[..., None, :, 0] ** 2
        bad = (xt[..., None, :, 2] > 0) | (xp[..., :, None, 2] > 0)
        return torch.where(bad, torch.full((), math.inf, dtype=D), S)

    start["poker"][..., 2] = -start["poker"][..., 2].abs()
    start["tool"][..., 2] = -start["tool"][..., 2].abs()
    r = search_pairs(score, start, draw, BOX, 3, PoseSearchConfig(n=16, iterations=6), gen)
    assert bool(torch.isfinite(r.score).all())
    assert bool((r.xzt["poker"][..., 2] <= 0).all() and (r.xzt["tool"][..., 2] <= 0).all())


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(n=0), "n"),
        (dict(n=2.5), "n"),
        (dict(iterations=0), "iterations"),
        (dict(min_hits=0), "min_hits"),
        (dict(n=16, fresh=16), "fresh"),
        (dict(fresh=-1), "fresh"),
        (dict(step=0.0), "step"),
        (dict(half_life=float("nan")), "half_life"),
        (dict(gap_sigma=0.0), "gap_sigma"),
        (dict(lever_sigma=-1e-3), "lever_sigma"),
        (dict(force_sigma=float("inf")), "force_sigma"),
        (dict(spread=0.5), "spread"),
        (dict(tangency_sigma=0.0), "tangency_sigma"),
        (dict(robust=0.0), "robust"),
        (dict(chains=2), "chains"),
        (dict(chain_steps=-1), "chain_steps"),
        (dict(chain_steps=1.5), "chain_steps"),
        (dict(chain_move=0.0), "chain_move"),
        (dict(chain_rw=1.5), "chain_rw"),
    ],
)
def test_search_config_refuses_bad_values(kw, field):
    with pytest.raises(ValueError, match=rf"PoseSearchConfig\.{field} "):
        PoseSearchConfig(**kw)


def test_search_pairs_refuses_bad_arguments():
    B = (2,)
    gen = torch.Generator().manual_seed(0)
    draw = _draw(B, gen)
    cfg = PoseSearchConfig(n=16, fresh=4)
    score = _quadratic(torch.zeros(2, 3, dtype=D), torch.zeros(2, 3, dtype=D), BOX)
    with pytest.raises(ValueError, match="same shape"):
        search_pairs(
            score, {"poker": draw("poker", 3), "tool": draw("tool", 4)}, draw, BOX, 3, cfg, gen
        )
    with pytest.raises(ValueError, match="at most"):
        search_pairs(
            score, {"poker": draw("poker", 13), "tool": draw("tool", 13)}, draw, BOX, 3, cfg, gen
        )
    with pytest.raises(ValueError, match="keep"):
        search_pairs(
            score, {"poker": draw("poker", 3), "tool": draw("tool", 3)}, draw, BOX, 13, cfg, gen
        )


def test_scope_config_checks_the_search():
    with pytest.raises(TypeError, match="search"):
        ScopeConfig(search={"n": 32})
    with pytest.raises(ValueError, match="n_opp"):
        ScopeConfig(search=PoseSearchConfig(n=12, fresh=4))
    # the default size follows N_opp: the archive, the fresh draws and 6 moves
    assert ScopeConfig().search.size(10) == 24
    assert ScopeConfig(n_opp=20).search.size(20) == 34


# ---------------------------------------------------------------------------------------------
# the posterior chains
# ---------------------------------------------------------------------------------------------
def _pair_gauss(mu, sigma):
    """A pairwise score whose density exp(-S/2) is a Gaussian: mean mu, std sigma, (B, 6)."""

    def score(xp, xt):
        z = torch.cat((xp, xt), -1)
        return ((z - mu[:, None]) / sigma).square().sum(-1)

    return score


def _chains(score, start, cfg, seed, box=BOX):
    g = torch.Generator().manual_seed(seed)
    s0 = score(start["poker"], start["tool"])
    return sample_chains(score, start, s0, box, 10, cfg, g)


def test_chains_recover_a_gaussian_posterior():
    """Started in a tight cluster 3 sigma off, the chains' retained samples have the known mean
    and standard deviation. Monte Carlo tolerances: 12 chains x 1000 retained steps, integrated
    autocorrelation of a few tens of steps, so some hundreds of effective samples: the mean to
    ~0.1 sigma, the std to ~10 %; asserted at 0.3 sigma and 25 % (box-scaled moves, 6 dims)."""
    gen = torch.Generator().manual_seed(7)
    half = torch.cat((BOX["poker"], BOX["tool"].to(D)))
    mu = (2 * torch.rand(3, 6, generator=gen, dtype=D) - 1) * half * 0.4
    sigma = half * 0.08  # well inside the box: the truncation is negligible
    start = mu[:, None] + 3 * sigma + 0.01 * sigma * torch.randn(3, 5, 6, generator=gen, dtype=D)
    start = {"poker": start[..., :3], "tool": start[..., 3:]}
    cfg = PoseSearchConfig(chains=12, chain_steps=2000)
    r = _chains(_pair_gauss(mu, sigma), start, cfg, 0)
    mean = torch.cat((r.mean["poker"], r.mean["tool"]), -1)
    sd = torch.cat((r.sd["poker"], r.sd["tool"]), -1)
    assert float(((mean - mu) / sigma).abs().max()) < 0.3, (mean - mu) / sigma
    assert float((sd / sigma - 1).abs().max()) < 0.25, sd / sigma
    assert r.xzt["poker"].shape == (3, 10, 3) and r.score.shape == (3, 10)
    want = _pair_gauss(mu, sigma)(r.xzt["poker"], r.xzt["tool"])
    assert torch.allclose(r.score, want, rtol=1e-12, atol=1e-12)
    assert bool(((r.acceptance > 0.05) & (r.acceptance < 0.9)).all()), r.acceptance


def test_chains_spread_over_a_flat_score_and_avoid_infinite_scores():
    """A score that is flat where finite: the posterior is uniform on the box minus the
    excluded half (poker x > 0 scores inf). The chains, started at one point, spread to it:
    uniform on [-h, 0] has mean -h/2 and std h/sqrt(12); uniform on [-h, h], 0 and h/sqrt(3).
    Tolerances as above (flat: slower mixing), 0.15 h on means, 25 % on stds."""

    def score(xp, xt):
        bad = xp[..., 0] > 0
        return torch.where(bad, torch.full((), math.inf, dtype=D), torch.zeros_like(xp[..., 0]))

    start = {
        "poker": torch.full((2, 3, 3), -1e-4, dtype=D),
        "tool": torch.full((2, 3, 3), 1e-4, dtype=D),
    }
    r = _chains(score, start, PoseSearchConfig(chains=12, chain_steps=2000), 1)
    hp, ht = BOX["poker"], BOX["tool"].to(D)
    assert bool((r.xzt["poker"][..., 0] <= 0).all())
    assert bool(torch.isfinite(r.score).all())
    assert float((r.mean["poker"][:, 0] + hp[0] / 2).abs().max()) < 0.15 * float(hp[0])
    assert float((r.sd["poker"][:, 0] / (hp[0] / math.sqrt(12)) - 1).abs().max()) < 0.25
    for k, h in (("poker", hp), ("tool", ht)):
        rest = slice(1, 3) if k == "poker" else slice(0, 3)
        assert bool((r.mean[k][:, rest].abs() < 0.15 * h[rest]).all()), r.mean[k]
        assert bool(((r.sd[k][:, rest] / (h[rest] / math.sqrt(3)) - 1).abs() < 0.25).all())
        assert bool((r.xzt[k].abs() <= h + 1e-15).all())  # the box is the prior's support


def test_chains_are_deterministic_and_refuse_bad_arguments():
    gen = torch.Generator().manual_seed(3)
    mu = torch.zeros(2, 6, dtype=D)
    sigma = torch.cat((BOX["poker"], BOX["tool"].to(D))) * 0.1
    start = {"poker": torch.zeros(2, 4, 3, dtype=D), "tool": torch.zeros(2, 4, 3, dtype=D)}
    cfg = PoseSearchConfig(chain_steps=30)
    a = _chains(_pair_gauss(mu, sigma), start, cfg, 5)
    b = _chains(_pair_gauss(mu, sigma), start, cfg, 5)
    c = _chains(_pair_gauss(mu, sigma), start, cfg, 6)
    assert torch.equal(a.xzt["tool"], b.xzt["tool"]) and torch.equal(
        a.mean["poker"], b.mean["poker"]
    )
    assert not torch.equal(a.xzt["tool"], c.xzt["tool"])
    score = _pair_gauss(mu, sigma)
    with pytest.raises(ValueError, match="chain_steps"):
        sample_chains(score, start, torch.zeros(2, 4, dtype=D), BOX, 10, SEARCH, gen)
    with pytest.raises(ValueError, match="start_score"):
        sample_chains(score, start, torch.zeros(2, 3, dtype=D), BOX, 10, cfg, gen)
    with pytest.raises(ValueError, match="keep"):
        sample_chains(score, start, torch.zeros(2, 4, dtype=D), BOX, 0, cfg, gen)
    bad = {"poker": start["poker"], "tool": start["tool"][:, :3]}
    with pytest.raises(ValueError, match=r"\(\*B, k, 3\)"):
        sample_chains(score, bad, torch.zeros(2, 4, dtype=D), BOX, 10, cfg, gen)


# ---------------------------------------------------------------------------------------------
# the model-error floor
# ---------------------------------------------------------------------------------------------
def test_model_error_cov_adds_the_floor_per_axis():
    gen = torch.Generator().manual_seed(3)
    w = torch.randn(5, 6, generator=gen, dtype=D)
    cov = torch.diag_embed(torch.rand(5, 6, generator=gen, dtype=D) + 0.1)
    out = contact_model.model_error_cov(w, cov, 0.05, 0.002)
    f = w[:, :3].norm(dim=-1)
    want = torch.diagonal(cov, dim1=-2, dim2=-1) + torch.stack(
        [(0.05 * f) ** 2] * 3 + [(0.002 * f) ** 2] * 3, -1
    )
    assert torch.allclose(torch.diagonal(out, dim1=-2, dim2=-1), want, rtol=1e-14, atol=0)
    assert torch.equal(
        out - torch.diag_embed(torch.diagonal(out, dim1=-2, dim2=-1)), torch.zeros_like(out)
    )
    # a full covariance keeps its off-diagonal terms
    A = torch.randn(6, 6, generator=gen, dtype=D)
    full = A @ A.T + torch.eye(6, dtype=D)
    o2 = contact_model.model_error_cov(w[0], full, 0.05, 0.002)
    assert torch.equal(
        (o2 - full) - torch.diag(torch.diagonal(o2 - full)), torch.zeros(6, 6, dtype=D)
    )
    with pytest.raises(ValueError, match="lever_sigma"):
        contact_model.model_error_cov(w, cov, 0.05, -0.001)
    with pytest.raises(ValueError, match="force_sigma"):
        contact_model.model_error_cov(w, cov, float("nan"), 0.002)


# ---------------------------------------------------------------------------------------------
# inside SCOPE
# ---------------------------------------------------------------------------------------------
FAST = dict(n_os=4, n_cs=10)
SEARCH = PoseSearchConfig(n=24, iterations=6, fresh=4, chain_steps=0)  # the archive alone
CHAINS = dataclasses.replace(SEARCH, chain_steps=40)


@pytest.fixture(scope="module")
def touches():
    """Three touches of one grasp (the same true in-hand poses), different contacts."""
    evs = sim.sample_dual_arm_events(
        3, seed=50, tool_spread=(0.0, 0.0, 0.0), poker_spread=(0.0, 0.0, 0.0)
    )
    return [evs[i] for i in range(3)]


@pytest.fixture(scope="module")
def searched(touches):
    cfg = ScopeConfig(**FAST, search=SEARCH)
    return cfg, Scope(cfg).run_sequence(touches, seed=2)


def test_one_touch_is_never_searched(touches):
    a = Scope(ScopeConfig(**FAST, search=SEARCH)).run(touches[0], seed=4)
    b = Scope(ScopeConfig(**FAST)).run(touches[0], seed=4)
    assert a.search is None
    for k in ("poker", "tool"):
        assert torch.equal(a.poses[k].xzt, b.poses[k].xzt)
        assert torch.equal(a.particles[k], b.particles[k])


def test_search_in_scope_is_monotone_valid_and_deterministic(touches, searched):
    cfg, r = searched
    s = r.search
    assert s is not None and s.score.shape == (cfg.n_opp,)
    assert float(s.score[0]) <= float(s.start_score) + 1e-12
    assert bool(torch.isfinite(s.score).all())
    scope = Scope(cfg)
    for k in ("poker", "tool"):
        assert bool(scope._valid(k, getattr(touches[0], k), r.poses[k].xzt).all())
        assert r.touch_contacts[k].indices.shape == (3, cfg.n_opp, cfg.n_clp)
    w = r.poses["tool"].weights
    want = torch.softmax(SEARCH.spread * s.score, -1)
    assert torch.allclose(w, want, rtol=1e-12, atol=1e-15)
    again = Scope(cfg).run_sequence(touches, seed=2)
    assert torch.equal(again.poses["tool"].xzt, r.poses["tool"].xzt)
    # the search changed the answer (it is not a no-op)
    assert not torch.equal(s.xzt["tool"], r.poses["tool"].xzt)


def test_search_score_is_the_joint_contact_model_of_every_touch(touches, searched):
    """The kept pairs' scores equal the joint contact loss summed over the touches, computed
    touch by touch on events whose Sigma_m carries the model-error floor. The search ran without
    gradients (the fused cone fit), this with them (the eager solver): two code paths, which
    agree to ~1e-13 on each fit (tests/test_fast.py), hence 1e-9 on sums of O(1-100)."""
    cfg, r = searched
    s = cfg.search
    total = torch.zeros(cfg.n_opp, dtype=D)
    for ev in touches:
        e2 = dataclasses.replace(ev)
        for arm in ("poker", "tool"):
            m = getattr(ev, arm)
            m2 = dataclasses.replace(
                m,
                wrench_cov=contact_model.model_error_cov(
                    m.wrench, m.wrench_cov, s.force_sigma, s.lever_sigma
                ),
            )
            e2 = dataclasses.replace(e2, **{arm: m2})
        T = {k: geo.se2_to_matrix(r.poses[k].xzt) @ r.nominal[k] for k in ("poker", "tool")}
        j = contact_model.joint_contact(
            e2,
            T["poker"],
            T["tool"],
            cfg.mu,
            cfg.n_f,
            s.gap_sigma,
            s.tangency_sigma,
            normals=s.normals,
        )["L_J"]
        total = total + torch.diagonal(j)  # pair i = (poker i, tool i)
    assert torch.allclose(r.search.score, total, rtol=1e-9, atol=1e-9)


def test_trials_with_too_few_hits_keep_the_filter_pairs(touches):
    """min_hits: a batch of two trials, one with three hits and one whose later touches
    missed; with min_hits=2 only the first is searched, the second keeps the filter's kept pairs
    and weights exactly (a selection, no arithmetic)."""
    from scope_torch.events import stack_events

    def miss(event):
        p = event.poker
        axis = p.T_world_ee[:3, 2]
        path = p.T_world_ee.expand(6, 4, 4).clone()
        path[:, :3, 3] = (
            p.T_world_ee[:3, 3] + torch.linspace(-0.03, 0.02, 6, dtype=D)[:, None] * axis
        )
        return dataclasses.replace(
            event,
            poker=dataclasses.replace(p, path=path, T_world_ee=path[-1], series=None),
            miss=True,
        )

    def with_path(event):  # a hit's stroke (stacked with the misses' six poses): its stop pose
        p = event.poker
        path = p.T_world_ee.expand(6, 4, 4).clone()
        return dataclasses.replace(event, poker=dataclasses.replace(p, path=path))

    a = [with_path(t) for t in touches]
    b = [a[0], miss(touches[1]), miss(touches[2])]
    seq = [stack_events([x, y]) for x, y in zip(a, b, strict=True)]
    cfg = ScopeConfig(**FAST, search=dataclasses.replace(SEARCH, min_hits=2))
    r = Scope(cfg).run_sequence(seq, seed=1)
    assert r.search.used.tolist() == [True, False]
    for k in ("poker", "tool"):
        assert torch.equal(r.poses[k].xzt[1], r.search.xzt[k][1])
        assert not torch.equal(r.poses[k].xzt[0], r.search.xzt[k][0])
    # nobody has four hits: the search does not run at all
    cfg4 = ScopeConfig(**FAST, search=dataclasses.replace(SEARCH, min_hits=4))
    r4 = Scope(cfg4).run_sequence(touches, seed=1)
    r0 = Scope(ScopeConfig(**FAST, search=None)).run_sequence(touches, seed=1)
    assert r4.search is None
    for k in ("poker", "tool"):
        assert torch.equal(r4.poses[k].xzt, r0.poses[k].xzt)


def test_pairwise_scores_are_the_diagonal_of_the_tables(touches):
    """joint_contact(pairwise=True) and Scope._free_space(pairwise=True) score pair i = (poker
    i, tool i): the diagonal of the full tables. The same per-pair arithmetic in another
    broadcast layout, so agreement to rounding (1e-10 on values of O(1-1000))."""
    from scope_torch.events import stack_events

    gen = torch.Generator().manual_seed(9)
    n = 6
    xp = (2 * torch.rand(n, 3, generator=gen, dtype=D) - 1) * BOX["poker"] * 0.3
    xt = (2 * torch.rand(n, 3, generator=gen, dtype=D) - 1) * BOX["tool"].to(D) * 0.3
    ev = touches[0]
    T = {
        "poker": geo.se2_to_matrix(xp) @ ev.poker.object.T_ee_obj_nominal.to(D),
        "tool": geo.se2_to_matrix(xt) @ ev.tool.object.T_ee_obj_nominal.to(D),
    }
    with torch.no_grad():
        full = contact_model.joint_contact(
            ev, T["poker"], T["tool"], 0.5, 8, 1e-3, 0.3, (0.05, 2e-3)
        )
        pair = contact_model.joint_contact(
            ev, T["poker"], T["tool"], 0.5, 8, 1e-3, 0.3, (0.05, 2e-3), pairwise=True
        )
    for k in ("L_J", "gap", "tangency", "qp_tool", "qp_poker"):
        assert pair[k].shape == (n,)
        assert torch.allclose(pair[k], torch.diagonal(full[k]), rtol=1e-10, atol=1e-10), k
    with pytest.raises(ValueError, match="one shape"):
        contact_model.joint_contact(ev, T["poker"][:3], T["tool"], 0.5, 8, 1e-3, pairwise=True)
    # the misses' free space: a stroke through the tool region, poses near the truth
    p = ev.poker
    path = p.T_world_ee.expand(6, 4, 4).clone()
    path[:, :3, 3] = (
        p.T_world_ee[:3, 3]
        + torch.linspace(-0.02, 0.01, 6, dtype=D)[:, None] * (p.T_world_ee[:3, 2])
    )
    missed = dataclasses.replace(ev, poker=dataclasses.replace(p, path=path), miss=True)
    st = stack_events([missed, missed])  # two touches
    scope = Scope(ScopeConfig(**FAST))
    pen = scope._penetration_clusters(ev.poker.object, D)
    Tk = {k: v.expand(2, n, 4, 4) for k, v in T.items()}
    miss = torch.tensor([True, True])
    with torch.no_grad():
        f_full = scope._free_space(st, Tk, miss, pen)
        f_pair = scope._free_space(st, Tk, miss, pen, pairwise=True)
    assert f_pair.shape == (n,) and float(f_full.amax()) > 0  # some placement penetrates
    assert torch.allclose(f_pair, torch.diagonal(f_full), rtol=1e-10, atol=1e-10)


@pytest.fixture(scope="module")
def chained(touches):
    cfg = ScopeConfig(**FAST, search=CHAINS)
    return cfg, Scope(cfg).run_sequence(touches, seed=2)


def test_posterior_chains_in_scope(touches, chained, searched):
    """With chains the kept pairs are posterior samples (equal weights, valid, scored as the
    joint contact model says), the estimate is the chains' posterior mean, and it is
    deterministic; without chains (SEARCH) there is no posterior and the estimate is the
    weighted mean of the kept pairs."""
    cfg, r = chained
    post = r.posterior
    assert post is not None and bool(post.used)
    n = cfg.n_opp
    assert torch.allclose(r.poses["tool"].weights, torch.full((n,), 1.0 / n, dtype=D))
    est = r.estimate_xzt()
    for k in ("poker", "tool"):
        assert torch.equal(est[k], post.mean[k])
        assert bool((post.sd[k] > 0).all())
        assert bool(Scope(cfg)._valid(k, getattr(touches[0], k), r.poses[k].xzt).all())
    assert not torch.equal(r.poses["tool"].xzt, r.search.xzt["tool"])  # not the archive
    # the samples' scores: the joint contact model of every touch (as for the archive below)
    s = cfg.search
    total = torch.zeros(n, dtype=D)
    for ev in touches:
        e2 = ev
        for arm in ("poker", "tool"):
            m = getattr(ev, arm)
            cov = contact_model.model_error_cov(
                m.wrench, m.wrench_cov, s.force_sigma, s.lever_sigma
            )
            e2 = dataclasses.replace(e2, **{arm: dataclasses.replace(m, wrench_cov=cov)})
        T = {k: geo.se2_to_matrix(r.poses[k].xzt) @ r.nominal[k] for k in ("poker", "tool")}
        j = contact_model.joint_contact(
            e2, T["poker"], T["tool"], cfg.mu, cfg.n_f, s.gap_sigma, s.tangency_sigma
        )["L_J"]
        total = total + torch.diagonal(j)
    assert torch.allclose(post.score, total, rtol=1e-9, atol=1e-9)
    again = Scope(cfg).run_sequence(touches, seed=2)
    assert torch.equal(again.estimate_xzt()["tool"], est["tool"])
    d = json.loads(json.dumps(r.to_dict()))
    assert d["posterior"]["mean_tool"] == post.mean["tool"].tolist()
    assert d["estimate_xzt"]["tool"] == est["tool"].tolist()
    # without chains
    _, r0 = searched
    assert r0.posterior is None
    e0 = r0.estimate_xzt()
    want = geo.se2_weighted_mean(r0.poses["poker"].xzt, r0.poses["poker"].weights)
    assert torch.equal(e0["poker"], want)


def test_touch_score_is_the_objective_the_chains_sampled(touches, chained):
    """Scope.touch_score, the public objective: at the posterior samples it equals the scores
    the chains recorded (the same terms, another batch layout: 1e-12 relative covers a
    reordered reduction), an invalid grasp scores inf, and bad input is refused before work."""
    cfg, r = chained
    sc = Scope(cfg)
    xzt = {k: r.poses[k].xzt for k in ("poker", "tool")}
    got = sc.touch_score(touches, xzt)
    torch.testing.assert_close(got, r.posterior.score, rtol=1e-12, atol=1e-12)
    far = {"poker": xzt["poker"], "tool": xzt["tool"] + torch.tensor([0.0, 0.0, math.pi], dtype=D)}
    away = sc.touch_score(touches, {k: v[:1] for k, v in far.items()})
    tool_ok = sc._valid("tool", touches[0].tool, far["tool"][:1])
    assert bool(torch.isinf(away).eq(~tool_ok).all())
    with pytest.raises(ValueError, match=r"xzt\['tool'\] must be a tensor of shape"):
        sc.touch_score(touches, {"poker": xzt["poker"], "tool": xzt["tool"][0]})
    with pytest.raises(ValueError, match="dtype"):
        sc.touch_score(touches, {k: v.float() for k, v in xzt.items()})
    nan = xzt["tool"].clone()
    nan[0, 1] = float("nan")
    with pytest.raises(ValueError, match=r"xzt\['tool'\] contains NaN"):
        sc.touch_score(touches, {"poker": xzt["poker"], "tool": nan})
    with pytest.raises(ValueError, match="needs ScopeConfig.search"):
        Scope(ScopeConfig(**FAST, search=None)).touch_score(touches, xzt)


def test_chains_with_a_learned_prior_term(touches):
    """With a prior and eta_prior > 0 the chains score log p pairwise: equal to the diagonal of
    the full prior table (the same network outputs, another layout), and a run completes with
    finite posterior samples inside the prior's box."""
    from scope_torch.priors import MDNConfig, MDNPrior

    prior = MDNPrior(MDNConfig(n_components=3, hidden=16, layers=1), seed=3).to(D)
    cfg = ScopeConfig(**FAST, eta_prior=0.1, search=dataclasses.replace(CHAINS, chain_steps=10))
    scope = Scope(cfg, prior=prior)
    gen = torch.Generator().manual_seed(4)
    x = {
        "poker": (2 * torch.rand(5, 3, generator=gen, dtype=D) - 1) * BOX["poker"] * 0.5,
        "tool": (2 * torch.rand(5, 3, generator=gen, dtype=D) - 1) * BOX["tool"].to(D) * 0.5,
    }
    like = torch.zeros((), dtype=D)
    with torch.no_grad():
        full = scope._log_prior(x, touches[0], like)
        pair = scope._log_prior(x, touches[0], like, pairwise=True)
    assert full.shape == (5, 5) and pair.shape == (5,)
    assert torch.allclose(pair, torch.diagonal(full), rtol=1e-12, atol=1e-12)
    r = scope.run_sequence(touches, seed=3)
    assert r.posterior is not None and bool(torch.isfinite(r.posterior.score).all())
    for k in ("poker", "tool"):
        half = torch.tensor(cfg.init_box[k], dtype=D)
        assert bool((r.poses[k].xzt.abs() <= half + 1e-12).all())

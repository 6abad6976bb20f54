"""Gradient refinement: finite-difference checks of every term, never-worse acceptance, the
SCOPE hook (off by default, a no-op with zero steps), batching, evaluation, bad inputs."""

import math

import pytest
import torch

from scope_torch import geometry as geo
from scope_torch import sim
from scope_torch.refine import (
    PairContacts,
    RefineConfig,
    eval_refine,
    format_refine,
    pair_objective,
    pair_terms,
    refine_pairs,
)
from scope_torch.scope import Scope, ScopeConfig

D = torch.float64
SMALL = dict(n_os=3, n_cs=8, n_clp=8, n_opp=4)
FULL = ("penetration", "contact", "force", "cpf")


@pytest.fixture(scope="module")
def events():
    return sim.sample_dual_arm_events(2, seed=3)


@pytest.fixture(scope="module")
def base_result(events):
    return Scope(ScopeConfig(**SMALL)).run_batch(events, seed=0)


def _truth_xzt(events, k):
    nominal = events[0].__getattribute__(k).object.T_ee_obj_nominal.to(D)
    return geo.matrix_to_se2(events.truth.T_ee_obj[k] @ geo.invert(nominal))


def _pairs_near_truth(events, K=3, seed=0):
    """K pose pairs per trial within a few mm / degrees of the truth, where the objects overlap
    a little and every term is active."""
    gen = torch.Generator().manual_seed(seed)
    xzt = {}
    for k, s in (("poker", (0.002, 0.002, 0.03)), ("tool", (0.004, 0.004, 0.06))):
        t = _truth_xzt(events, k)[:, None, :].expand(-1, K, 3)
        xzt[k] = t + (2 * torch.rand(t.shape, dtype=D, generator=gen) - 1) * torch.tensor(
            s, dtype=D
        )
    return xzt


def _contacts(events, K=3, N=5):
    """Contact particles near the true contact: the N surface samples of each object closest
    to it at the true pose."""
    idx = {}
    for k in ("poker", "tool"):
        m = getattr(events, k)
        obj = m.object
        T_w = m.T_world_ee @ events.truth.T_ee_obj[k]
        pw = geo.transform_points(T_w, obj.surface_points.to(D))  # (B, M, 3)
        d = (pw - events.truth.contact_point[:, None, :]).norm(dim=-1)
        idx[k] = d.topk(N, largest=False).indices[:, None, :].expand(-1, K, N)
    return PairContacts.from_indices(events, idx)


@pytest.mark.parametrize("term", ["penetration", "contact", "force", "cpf", "grasp"])
def test_term_gradients_match_finite_differences(events, term):
    """Every term of the objective, differentiated w.r.t. both objects' [x, z, theta] (float64,
    torch.autograd.gradcheck = central differences against autograd)."""
    K = 2
    contacts = _contacts(events, K)
    cfg = ScopeConfig(**SMALL)
    rc = RefineConfig(margin=0.002)
    pen = events.poker.object.contact_points.to(D)  # the tip: where the overlap is
    x0 = _pairs_near_truth(events, K)
    if term == "grasp":  # off the grasp: pad centres away from the surface
        x0["tool"] = x0["tool"] + torch.tensor([0.06, 0.02, 0.0], dtype=D)
    u0 = torch.stack((x0["poker"], x0["tool"]), -2).clone().requires_grad_(True)

    def f(u):
        xzt = {"poker": u[..., 0, :], "tool": u[..., 1, :]}
        return pair_terms(events, xzt, contacts, cfg, rc, pen, which=(term,))[term]

    val = f(u0)
    assert bool((val.abs() > 0).any()), f"{term} is zero at the test poses: the check is void"
    assert torch.autograd.gradcheck(f, (u0,), eps=1e-7, atol=1e-6, rtol=1e-4)


def test_objective_gradient_matches_central_differences(events):
    """The weighted total, by explicit central differences on single coordinates."""
    K = 2
    contacts = _contacts(events, K)
    cfg = ScopeConfig(**SMALL)
    rc = RefineConfig(terms=FULL, margin=0.002)
    x0 = _pairs_near_truth(events, K, seed=1)
    u = torch.stack((x0["poker"], x0["tool"]), -2).clone().requires_grad_(True)

    def J(v):
        return pair_objective(
            events, {"poker": v[..., 0, :], "tool": v[..., 1, :]}, contacts, cfg, rc
        )[0].sum()

    J(u).backward()
    g = u.grad
    h = 1e-7
    for idx in [(0, 0, 0, 0), (0, 1, 1, 2), (1, 0, 1, 1), (1, 1, 0, 2)]:
        e = torch.zeros_like(u)
        e[idx] = h
        with torch.no_grad():
            fd = (J(u + e) - J(u - e)) / (2 * h)
        assert float(fd) == pytest.approx(float(g[idx]), rel=1e-4, abs=1e-6)


def test_refit_at_the_parent_is_the_cpf_belief(events, base_result):
    """At SCOPE's chosen poses, the re-fitted beliefs are exactly CPFGrasp's, and L_C, L_F are
    exactly the kept pairs' losses: refinement starts from the pair SCOPE chose."""
    res = base_result
    cfg = res.config
    contacts = PairContacts.from_beliefs(events, res.contacts)
    xzt = {k: res.poses[k].xzt for k in ("poker", "tool")}
    t = pair_terms(events, xzt, contacts, cfg, with_beliefs=True)
    for k in ("poker", "tool"):
        for f in ("costs", "points_world", "forces_world", "log_weights"):
            assert torch.equal(getattr(t["beliefs"][k], f), getattr(res.contacts[k], f)), (k, f)
    # SCOPE scores its pairs with losses.all_pairs (one cdist): equal up to rounding
    torch.testing.assert_close(t["contact"], res.history[-1]["contact"], rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(t["force"], res.history[-1]["force"], rtol=1e-12, atol=1e-12)


def test_refinement_never_makes_the_score_worse(events, base_result):
    res = base_result
    cfg = res.config
    contacts = PairContacts.from_beliefs(events, res.contacts)
    xzt = {k: res.poses[k].xzt for k in ("poker", "tool")}
    for rc in (
        RefineConfig(steps=8, terms=FULL),
        RefineConfig(steps=5, lr=3.0),  # too large a step: some iterates get worse
        RefineConfig(steps=5, optimizer="sgd", lr=1e-3),
    ):
        r = refine_pairs(events, xzt, contacts, cfg, rc)
        assert r.score_after.shape == (2, cfg.n_opp)
        assert bool((r.score_after <= r.score_before).all())
        assert torch.equal(r.improved, r.score_after < r.score_before)
        # the accepted poses are grasp-valid, and unimproved pairs are their parents
        for k in ("poker", "tool"):
            keep = ~r.improved
            assert torch.equal(r.xzt[k][keep], xzt[k][keep])
        J, _ = pair_objective(events, r.xzt, contacts, cfg, rc)
        assert torch.allclose(J, r.score_after, rtol=1e-12, atol=0)
    r = refine_pairs(events, xzt, contacts, cfg, RefineConfig(steps=8, terms=FULL))
    assert bool(r.improved.any())
    assert float(r.trace[0].sum()) == pytest.approx(float(r.score_before.sum()))


def test_scope_hook(events, base_result):
    """refine=None is the paper's method; zero steps leave every output unchanged (the hook
    consumes no random numbers); refined runs record before/after scores, never worse."""
    base = base_result
    for when in ("last", "every"):
        cfg = ScopeConfig(refine=RefineConfig(steps=0, when=when, reweight=0.0), **SMALL)
        same = Scope(cfg).run_batch(events, seed=0)
        for k in ("poker", "tool"):
            assert torch.equal(same.poses[k].xzt, base.poses[k].xzt)
            assert torch.equal(same.poses[k].T_ee_obj, base.poses[k].T_ee_obj)
            assert torch.equal(same.particles[k], base.particles[k])
            assert torch.equal(same.contacts[k].points_world, base.contacts[k].points_world)
    for when, n_refined in (("last", 1), ("every", SMALL["n_os"])):
        rc = RefineConfig(steps=4, when=when, top_k=2, terms=FULL, reweight=5.0)
        res = Scope(ScopeConfig(refine=rc, **SMALL)).run_batch(events, seed=0)
        hs = [h for h in res.history if "refine_before" in h]
        assert len(hs) == n_refined
        for h in hs:
            assert h["refine_before"].shape == (2, 2)
            assert bool((h["refine_after"] <= h["refine_before"]).all())
            assert torch.allclose(h["weights"].sum(-1), torch.ones(2, dtype=D))
        est = res.estimate()
        for k in ("poker", "tool"):
            geo.check_transform(est[k])
            # the result's poses are the refined ones
            T = geo.se2_to_matrix(res.poses[k].xzt) @ res.nominal[k]
            assert torch.allclose(T, res.poses[k].T_ee_obj)
        res.to_dict()


def test_batched_refinement_equals_one_trial_at_a_time(events, base_result):
    res = base_result
    cfg = res.config
    contacts = PairContacts.from_beliefs(events, res.contacts)
    xzt = {k: res.poses[k].xzt for k in ("poker", "tool")}
    rc = RefineConfig(steps=4, terms=FULL)
    both = refine_pairs(events, xzt, contacts, cfg, rc)
    for b in range(2):
        cb = PairContacts.from_indices(
            events[b], {k: contacts.indices[k][b] for k in contacts.indices}
        )
        one = refine_pairs(events[b], {k: v[b] for k, v in xzt.items()}, cb, cfg, rc)
        assert torch.allclose(one.score_after, both.score_after[b], rtol=1e-9, atol=1e-12)
        for k in ("poker", "tool"):
            assert torch.allclose(one.xzt[k], both.xzt[k][b], rtol=0, atol=1e-12)


def test_eval_refine_and_format():
    res = eval_refine(trials=2, seed=1, refine_config=RefineConfig(steps=2), repeats=2, **SMALL)
    assert set(res) >= {"base", "refined", "time_ratio", "trials"}
    assert res["trials"] == 2
    for name in ("base", "refined"):
        assert math.isfinite(res[name]["e_agg"])
        assert set(res[name]) >= {"poker_trans_cm", "tool_rot_deg", "e_agg", "elapsed_s"}
    assert res["time_ratio"] > 0
    assert len(res["refined"]["elapsed_all_s"]) == 2
    assert res["refined"]["elapsed_s"] == min(res["refined"]["elapsed_all_s"])
    assert res["refine_score_after"] <= res["refine_score_before"]
    text = format_refine(res)
    assert "refined" in text and "E_agg" in text


def test_bad_inputs(events, base_result):
    with pytest.raises(ValueError, match="when"):
        RefineConfig(when="sometimes")
    with pytest.raises(ValueError, match="terms"):
        RefineConfig(terms=("contact", "magic"))
    with pytest.raises(ValueError, match="steps"):
        RefineConfig(steps=-1)
    with pytest.raises(ValueError, match="lr"):
        RefineConfig(lr=float("nan"))
    with pytest.raises(ValueError, match="top_k"):
        RefineConfig(top_k=0)
    with pytest.raises(ValueError, match="optimizer"):
        RefineConfig(optimizer="lbfgs")
    with pytest.raises(TypeError, match="RefineConfig"):
        ScopeConfig(refine=True)
    with pytest.raises(TypeError, match="RefineConfig"):
        eval_refine(trials=1, refine_config={"steps": 3})
    res = base_result
    contacts = PairContacts.from_beliefs(events, res.contacts)
    xzt = {k: res.poses[k].xzt for k in ("poker", "tool")}
    with pytest.raises(ValueError, match="shape"):
        pair_terms(events, {**xzt, "tool": xzt["tool"][0]}, contacts, res.config)
    bad = xzt["poker"].clone()
    bad[0, 0, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        pair_terms(events, {**xzt, "poker": bad}, contacts, res.config)
    with pytest.raises(TypeError, match="RefineConfig"):
        refine_pairs(events, xzt, contacts, res.config, refine_config="fast")

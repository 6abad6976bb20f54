"""Gradient refinement: finite-difference checks of every term, never-worse acceptance, the
SCOPE hook (off by default, a no-op with zero steps), batching, evaluation, bad inputs."""

import dataclasses
import math

import pytest
import torch
from helpers import SMALL_SCOPE

from scope_torch import geometry as geo
from scope_torch import sim
from scope_torch.losses import PAIR_LOSSES, PairLoss, register_pair_loss
from scope_torch.point_index import point_clusters
from scope_torch.refine import (
    DEFAULT_TERMS,
    REFINE_TERMS,
    PairContacts,
    RefineConfig,
    _box_chord,
    _cone_interval,
    _family_samples,
    family_means,
    pair_objective,
    pair_terms,
    refine_kept,
    refine_pairs,
    refine_terms,
)
from scope_torch.scope import Scope, ScopeConfig

D = torch.float64
FULL = ("penetration", "contact", "force", "cpf")


@pytest.fixture(scope="module")
def events():
    return sim.sample_dual_arm_events(2, seed=3)


@pytest.fixture(scope="module")
def base_result(events):
    return Scope(ScopeConfig(**SMALL_SCOPE)).run_batch(events, seed=0)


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
    cfg = ScopeConfig(**SMALL_SCOPE)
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
    cfg = ScopeConfig(**SMALL_SCOPE)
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
    """At SCOPE's chosen poses, the re-fitted beliefs are CPFGrasp's, and L_C, L_F are the kept
    pairs' losses: refinement starts from the pair SCOPE chose.

    The re-fit and CPFGrasp's final exact solve are two code paths (different summation orders
    in the whitened residual), so only the decisions are compared exactly: the same surface
    samples. The floats are compared with a tolerance argued from float64 arithmetic: a QP cost
    |W^1/2 (w - B a)|^2 of a few 1e4 carries a rounding error of about n_terms * eps * cost
    (~1e-13 relative; 9e-13 absolute was seen at 3e4 across releases), so rtol=1e-10 leaves
    three orders of margin while a wrong contact or force (a relative change >= 1e-6) fails.
    The points and forces inherit the same relative rounding; log-weights are costs scaled by
    spread / qp_scale and shifted by a logsumexp, hence an absolute tolerance of the same order.
    """
    res = base_result
    cfg = res.config
    contacts = PairContacts.from_beliefs(events, res.contacts)
    xzt = {k: res.poses[k].xzt for k in ("poker", "tool")}
    t = pair_terms(events, xzt, contacts, cfg, with_beliefs=True)
    for k in ("poker", "tool"):
        got, want = t["beliefs"][k], res.contacts[k]
        assert torch.equal(got.indices, want.indices), k  # the same particles (decisions)
        for f in ("costs", "points_world", "forces_world"):
            torch.testing.assert_close(
                getattr(got, f), getattr(want, f), rtol=1e-10, atol=1e-12, msg=f"{k}.{f}"
            )
        torch.testing.assert_close(got.log_weights, want.log_weights, rtol=0, atol=1e-9)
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
        cfg = ScopeConfig(
            refine=RefineConfig(steps=0, when=when, reweight=0.0, family_samples=0), **SMALL_SCOPE
        )
        same = Scope(cfg).run_batch(events, seed=0)
        for k in ("poker", "tool"):
            assert torch.equal(same.poses[k].xzt, base.poses[k].xzt)
            assert torch.equal(same.poses[k].T_ee_obj, base.poses[k].T_ee_obj)
            assert torch.equal(same.particles[k], base.particles[k])
            assert torch.equal(same.contacts[k].points_world, base.contacts[k].points_world)
    for when, n_refined in (("last", 1), ("every", SMALL_SCOPE["n_os"])):
        rc = RefineConfig(steps=4, when=when, top_k=2, terms=FULL, reweight=5.0)
        res = Scope(ScopeConfig(refine=rc, **SMALL_SCOPE)).run_batch(events, seed=0)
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


def test_family_samples_touch_the_contact(events, base_result):
    """Every accepted family pose puts its surface through the pair's contact point, inside the
    prior box, grasp-valid, normal within the friction cone; the parent is sample 0."""
    res = base_result
    cfg = res.config
    rc = RefineConfig(family_samples=32)
    q = torch.quasirandom.SobolEngine(2, scramble=True, seed=0).draw(32, dtype=D)
    for k in ("poker", "tool"):
        b = res.contacts[k]
        c_w = b.mean_point()
        f_w = (b.weights[..., None] * b.forces_world).sum(-2)
        u0 = res.poses[k].xzt
        u, ok, T, log_range, chord = _family_samples(events, k, u0, c_w, f_w, cfg, rc, q)
        assert u.shape == (2, cfg.n_opp, 33, 3) and ok.shape == (2, cfg.n_opp, 33)
        assert torch.isfinite(log_range).all() and bool((chord >= 0).all())
        assert bool(ok.any())
        m = getattr(events, k)
        c_e = geo.transform_points(geo.invert(m.T_world_ee)[:, None], c_w[..., None, :])
        c_o = geo.transform_points(geo.invert(T), c_e[..., None, :, :])[..., 0, :]
        d, _ = m.object.sdf(c_o)
        assert bool((d[ok].abs() < rc.family_tol).all())
        half = torch.tensor(cfg.init_box[k], dtype=D)
        assert bool(((u[ok] / half).abs() <= 1).all())
        T_chk = geo.se2_to_matrix(u) @ m.object.T_ee_obj_nominal.to(D)
        assert torch.allclose(T_chk, T)
        # the parent moved at most the Newton correction of its own contact point
        assert float((u[..., 0, :2] - u0[..., :2]).abs().max()) < 0.01


def test_box_chord_matches_brute_force():
    """The slide interval keeping ``pivot + s tang`` in the box equals a dense scan of s."""
    gen = torch.Generator().manual_seed(1)
    half = torch.tensor([0.03, 0.02], dtype=D)
    pivot = (2 * torch.rand(50, 2, dtype=D, generator=gen) - 1) * 0.05
    ang = torch.rand(50, dtype=D, generator=gen) * 2 * math.pi
    tang = torch.stack((ang.cos(), ang.sin()), -1)
    tang[0] = torch.tensor([1.0, 0.0], dtype=D)  # axis-aligned directions
    cap = torch.tensor(0.04, dtype=D)
    lo, hi = _box_chord(pivot, tang, half, cap)
    s = torch.linspace(-0.04, 0.04, 80001, dtype=D)
    inside = ((pivot[:, None] + s[:, None] * tang[:, None]).abs() <= half).all(-1)  # (50, S)
    step = float(s[1] - s[0])
    for i in range(50):
        if not bool(inside[i].any()):
            assert float(hi[i] - lo[i]) < 2 * step
            continue
        si = s[inside[i]]
        assert abs(float(si.min() - lo[i])) < 2 * step and abs(float(si.max() - hi[i])) < 2 * step


def test_cone_interval_matches_brute_force():
    """The closed-form turn interval equals a scan of the cone condition over alpha."""
    gen = torch.Generator().manual_seed(2)
    mu, A = 0.4, torch.full((200,), 0.7, dtype=D)
    g = torch.nn.functional.normalize(torch.randn(200, 3, dtype=D, generator=gen), dim=-1)
    f = torch.nn.functional.normalize(torch.randn(200, 3, dtype=D, generator=gen), dim=-1)
    f = torch.nn.functional.normalize(f - 2.5 * g, dim=-1)  # mostly against the normal
    T0 = geo.se2_to_matrix((torch.rand(200, 3, dtype=D, generator=gen) - 0.5) * 2)
    lo, hi = _cone_interval(T0, g, f, mu, A)
    a = torch.linspace(-0.7, 0.7, 14001, dtype=D)
    n = (T0[:, None, :3, :3] @ g[:, None, :, None])[..., 0]  # (200, 1, 3)
    R = geo.se2_to_matrix(torch.stack((0 * a, 0 * a, a), -1))[:, :3, :3]  # (S, 3, 3)
    nr = (R @ n[..., None])[..., 0]  # (200, S, 3)
    ok = -(nr * f[:, None]).sum(-1) >= math.cos(math.atan(mu))
    step = float(a[1] - a[0])
    checked = 0
    for i in range(200):
        if bool(ok[i].any()) and not bool(ok[i].all()):
            ai = a[ok[i]]
            assert abs(float(ai.min() - lo[i])) < 2 * step
            assert abs(float(ai.max() - hi[i])) < 2 * step
            checked += 1
        elif not bool(ok[i].any()):  # nothing keeps the cone: the whole range
            assert float(lo[i]) == -0.7 and float(hi[i]) == 0.7
    assert checked > 20


def test_deepest_point_matches_brute_force(events):
    """The culled penetration depth equals the SDF of every point (where the mask is set)."""
    gen = torch.Generator().manual_seed(0)
    pts = events.poker.object.surface_points.to(D)[::4]
    tool = events.tool.object
    xzt = (2 * torch.rand(3, 40, 3, dtype=D, generator=gen) - 1) * torch.tensor([0.06, 0.06, 1.0])
    T = geo.se2_to_matrix(xzt)
    T[..., :3, 3] += torch.tensor([0.0, 0.0, -0.05], dtype=D)  # the rod across the tool
    mask = torch.rand(3, 40, generator=gen) < 0.8
    got = point_clusters(pts).deepest(T, tool, mask)
    d, _ = tool.sdf(geo.transform_points(T, pts), compute_grad=False)
    want = torch.where(mask, (-d).clamp(min=0).amax(-1), torch.zeros_like(got))
    assert bool((want > 0).any()) and bool((want == 0).any())
    assert torch.allclose(got, want, rtol=0, atol=1e-12)


def test_family_mean_only_at_the_last_iteration(events):
    """With when="every", the family average replaces the kept pairs only in the last iteration
    (the filter runs on refined pairs, as without it); batched equals one trial at a time."""
    rc0 = RefineConfig(steps=2, family_samples=0)
    rc1 = RefineConfig(steps=2, family_samples=16)
    r0 = Scope(ScopeConfig(refine=rc0, **SMALL_SCOPE)).run_batch(events, seed=0)
    r1 = Scope(ScopeConfig(refine=rc1, **SMALL_SCOPE)).run_batch(events, seed=0)
    for h0, h1 in zip(r0.history[:-1], r1.history[:-1], strict=True):
        for k in ("poker", "tool"):
            assert torch.equal(h0[f"xzt_{k}"], h1[f"xzt_{k}"])
    moved = [
        not torch.equal(r0.history[-1][f"xzt_{k}"], r1.history[-1][f"xzt_{k}"])
        for k in ("poker", "tool")
    ]
    assert any(moved)
    for k in ("poker", "tool"):
        assert torch.equal(r1.poses[k].xzt, r1.history[-1][f"xzt_{k}"])
    # the hook with an explicit final flag, and batched vs per trial
    cfg = ScopeConfig(refine=rc1, **SMALL_SCOPE)
    xzt = {k: r0.poses[k].xzt for k in ("poker", "tool")}
    lw = r0.poses["poker"].log_weights
    x_no, _, _, res_no = refine_kept(events, xzt, r0.contacts, lw, cfg, final=False)
    x_yes, _, lw_yes, res = refine_kept(events, xzt, r0.contacts, lw, cfg, final=True)
    assert res_no.family_accepted is None and res.family_accepted is not None
    assert not torch.equal(x_yes["tool"], x_no["tool"])
    assert torch.allclose(lw_yes.exp().sum(-1), torch.ones(2, dtype=D))
    means, log_vol, acc = family_means(events, x_no, r0.contacts, cfg, rc1)
    for k in ("poker", "tool"):
        assert bool((acc[k] >= 1).all())
        for b in range(2):
            one, _, _ = family_means(
                events[b],
                {o: v[b] for o, v in x_no.items()},
                _belief_row(r0.contacts, b),
                cfg,
                rc1,
            )
            assert torch.allclose(one[k], means[k][b], rtol=0, atol=1e-10)


def test_family_anchor_moves_only_the_tools_contact(events, base_result):
    """``family_anchor = a`` is the plain family (``a = 0``) of a tool whose contact particles
    all sit ``a`` of the way to the poker's weighted contact point (both objects' means and the
    family volumes)."""
    res = base_result
    cfg = res.config
    xzt = {k: res.poses[k].xzt for k in ("poker", "tool")}
    rc0 = RefineConfig(family_samples=16, family_anchor=0.0)
    base, _, _ = family_means(events, xzt, res.contacts, cfg, rc0)
    tb = res.contacts["tool"]
    for a in (0.5, 1.0):
        got, lv, _ = family_means(
            events, xzt, res.contacts, cfg, dataclasses.replace(rc0, family_anchor=a)
        )
        off = a * (res.contacts["poker"].mean_point() - tb.mean_point())
        moved = dataclasses.replace(tb, points_world=tb.points_world + off[..., None, :])
        want, lv0, _ = family_means(events, xzt, {**res.contacts, "tool": moved}, cfg, rc0)
        for k in ("poker", "tool"):  # the poker's members are checked against the tool parent
            assert torch.allclose(got[k], want[k], rtol=0, atol=1e-12)
        assert torch.allclose(lv, lv0, rtol=0, atol=1e-12)
    assert not torch.equal(got["tool"], base["tool"])


def _belief_row(beliefs, b):
    from scope_torch.cpf import ContactBelief

    fields = ("indices", "points_obj", "points_ee", "points_world", "forces_contact")
    fields += ("forces_ee", "forces_world", "costs", "log_weights")
    return {k: ContactBelief(**{f: getattr(v, f)[b] for f in fields}) for k, v in beliefs.items()}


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
    with pytest.raises(ValueError, match="family_anchor"):
        RefineConfig(family_anchor=1.5)
    with pytest.raises(TypeError, match="RefineConfig"):
        ScopeConfig(refine=True)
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


def test_terms_are_the_pair_losses_of_the_registry_and_their_weights(events):
    """Every refinement term but the CPF evidence is the smooth stand-in of the registered pair
    loss of its name, weighed by that loss's ScopeConfig field unless RefineConfig overrides."""
    from scope_torch.losses import PAIR_LOSSES
    from scope_torch.refine import REFINE_TERMS

    assert [t for t in REFINE_TERMS if t != "cpf"] == ["penetration", "contact", "force"]
    assert all(t in PAIR_LOSSES for t in REFINE_TERMS if t != "cpf")
    K = 2
    contacts = _contacts(events, K)
    x0 = _pairs_near_truth(events, K, seed=2)
    for cfg, rc, w in (
        (ScopeConfig(**SMALL_SCOPE, eta_c=7.0, eta_f=3.0), RefineConfig(terms=FULL), (7.0, 3.0)),
        (ScopeConfig(**SMALL_SCOPE), RefineConfig(terms=FULL, eta_c=0.5, eta_f=0.25), (0.5, 0.25)),
    ):
        J, t = pair_objective(events, x0, contacts, cfg, rc)
        want = rc.grasp_weight * t["grasp"] + rc.eta_pen * t["penetration"]
        want = want + w[0] * t["contact"] + w[1] * t["force"] + rc.eta_cpf * t["cpf"]
        torch.testing.assert_close(J, want, rtol=1e-12, atol=0.0)


# ------------------------------------------------------------- pair losses with smooth variants
def _pair_cost(ctx):
    """A pair loss for SCOPE (every (i, j) pair): both beliefs' weighted NNLS costs."""
    cp = (ctx.belief_poker.weights * ctx.belief_poker.costs).sum(-1)
    ct = (ctx.belief_tool.weights * ctx.belief_tool.costs).sum(-1)
    return cp[..., :, None] + ct[..., None, :]


def _pair_cost_smooth(ctx):
    """Its smooth variant for the refinement (K pairs): the same of the re-fitted particles."""
    return sum((ctx.weights[k] * ctx.contacts[k]["costs"]).sum(-1) for k in ("poker", "tool"))


@dataclasses.dataclass
class _CostScopeConfig(ScopeConfig):
    eta_cost: float = 0.01


@dataclasses.dataclass
class _CostRefineConfig(RefineConfig):
    eta_cost_refine: float | None = None  # None: the ScopeConfig's eta_cost


@pytest.fixture
def pair_cost_loss():
    """The pair loss "pair_cost" with a smooth variant, registered for one test only."""
    loss = register_pair_loss(
        PairLoss(
            "pair_cost",
            "L_Q",
            "eta_cost",
            _pair_cost,
            smooth=_pair_cost_smooth,
            smooth_weight="eta_cost_refine",
        )
    )
    try:
        yield loss
    finally:
        PAIR_LOSSES.pop("pair_cost", None)
    assert "pair_cost" not in PAIR_LOSSES


def test_a_registered_smooth_loss_enters_the_score_and_the_refinement(events, pair_cost_loss):
    """One registration puts a loss into SCOPE's pair score and, through its smooth variant,
    into the refinement's objective: that objective changes by exactly its weight times the
    smooth value (the RefineConfig field ``smooth_weight`` names, else the ScopeConfig's
    weight), and at SCOPE's kept pairs the smooth value is SCOPE's own value of the loss."""
    assert "pair_cost" in refine_terms() and "pair_cost" not in REFINE_TERMS
    assert RefineConfig().terms == DEFAULT_TERMS  # the default is not the registry's
    with pytest.raises(ValueError, match="eta_cost_refine"):  # no such RefineConfig field
        RefineConfig(terms=("contact", "pair_cost"))
    # SCOPE: S_OPP with the new term, recorded per kept pair
    cfg = _CostScopeConfig(losses=("penetration", "contact", "force", "pair_cost"), **SMALL_SCOPE)
    res = Scope(cfg).run_batch(events, seed=0)
    h = res.history[-1]
    want = cfg.eta_p * h["penetration"] + cfg.eta_c * h["contact"] + cfg.eta_f * h["force"]
    assert torch.equal(h["score"], want + cfg.eta_cost * h["pair_cost"])
    assert bool((h["pair_cost"] > 0).all())
    xzt = {k: res.poses[k].xzt for k in ("poker", "tool")}
    at_kept = pair_terms(events, xzt, PairContacts.from_beliefs(events, res.contacts), cfg)
    torch.testing.assert_close(at_kept["pair_cost"], h["pair_cost"], rtol=1e-10, atol=0)
    # refinement: J changes by exactly w * the smooth value, which reads the re-fit
    K = 2
    contacts = _contacts(events, K)
    x0 = _pairs_near_truth(events, K, seed=3)
    J0, t0 = pair_objective(events, x0, contacts, cfg, _CostRefineConfig(terms=FULL))
    assert "pair_cost" not in t0
    for rc, w in (
        (_CostRefineConfig(terms=(*FULL, "pair_cost")), cfg.eta_cost),
        (_CostRefineConfig(terms=(*FULL, "pair_cost"), eta_cost_refine=2.0), 2.0),
    ):
        J, t = pair_objective(events, x0, contacts, cfg, rc, with_beliefs=True)
        assert all(torch.equal(t[n], t0[n]) for n in t0)
        assert torch.equal(J, J0 + w * t["pair_cost"])
        bel = t["beliefs"]
        assert torch.equal(
            t["pair_cost"], sum((bel[k].weights * bel[k].costs).sum(-1) for k in bel)
        )
    # it steers the refinement (differentiable), which never makes its own objective worse
    rc = _CostRefineConfig(terms=(*FULL, "pair_cost"), eta_cost_refine=1.0, steps=3)
    r = refine_pairs(events, xzt, PairContacts.from_beliefs(events, res.contacts), cfg, rc)
    r0 = refine_pairs(
        events,
        xzt,
        PairContacts.from_beliefs(events, res.contacts),
        cfg,
        dataclasses.replace(rc, terms=FULL),
    )
    assert bool((r.score_after <= r.score_before).all()) and bool(r.improved.any())
    assert not torch.equal(r.xzt["tool"], r0.xzt["tool"])
    assert torch.equal(r.terms_before["pair_cost"], at_kept["pair_cost"])


def test_a_pair_loss_without_smooth_variant_is_skipped_by_the_refinement(events):
    """A pair loss without a smooth variant (the registered "joint_contact", or a new one) is
    no refinement term: naming it in RefineConfig.terms is refused, and registering one changes
    neither the terms pair_terms computes nor any objective."""
    assert PAIR_LOSSES["joint_contact"].smooth is None
    assert "joint_contact" not in refine_terms()
    assert DEFAULT_TERMS == ("penetration", "contact", "force", "cpf") == RefineConfig().terms
    assert REFINE_TERMS == refine_terms() == DEFAULT_TERMS
    with pytest.raises(ValueError, match="'joint_contact'.*no smooth variant"):
        RefineConfig(terms=("contact", "joint_contact"))
    K = 2
    contacts = _contacts(events, K)
    x0 = _pairs_near_truth(events, K, seed=4)
    cfg = ScopeConfig(**SMALL_SCOPE)
    J0, t0 = pair_objective(events, x0, contacts, cfg)
    all0 = pair_terms(events, x0, contacts, cfg)

    def ones(ctx):
        return torch.ones(ctx.T_poker.shape[:-2] + ctx.T_tool.shape[-3:-2], dtype=D)

    register_pair_loss(PairLoss("rough", "L_R", "eta_c", ones))
    try:
        assert refine_terms() == DEFAULT_TERMS
        with pytest.raises(ValueError, match="'rough'.*no smooth variant"):
            RefineConfig(terms=("rough",))
        with pytest.raises(ValueError, match="no refinement term"):
            pair_terms(events, x0, contacts, cfg, which=("rough",))
        J1, t1 = pair_objective(events, x0, contacts, cfg)
        assert torch.equal(J1, J0) and t1.keys() == t0.keys()
        all1 = pair_terms(events, x0, contacts, cfg)
        assert all1.keys() == all0.keys()
        assert all(torch.equal(all1[n], all0[n]) for n in all0)
    finally:
        PAIR_LOSSES.pop("rough", None)

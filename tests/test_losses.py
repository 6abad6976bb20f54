"""The SCOPE losses against brute-force loops, and the pair-loss registry."""

import math

import pytest
import torch

from scope_torch import contact_model, losses
from scope_torch import geometry as geo

D = torch.float64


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


def test_penetrated_area_weights_and_threshold_against_loops():
    gen = torch.Generator().manual_seed(4)
    d = (torch.rand(3, 7, 50, dtype=D, generator=gen) - 0.7) * 0.004
    a = torch.rand(50, dtype=D, generator=gen)
    for tau in (0.0, 0.0011):
        got = losses.penetrated_area(d, a, tau)
        ref = torch.zeros(3, 7, dtype=D)
        for i in range(3):
            for j in range(7):
                ref[i, j] = sum(float(a[m]) for m in range(50) if float(d[i, j, m]) < tau)
        assert torch.allclose(got, ref, rtol=1e-12, atol=1e-12)  # same terms, summed in order
        assert torch.allclose(
            losses.penetration_loss(d, 1.5, a, tau), (ref - 1.5).clamp(min=0), atol=1e-12
        )
        # unit areas give the point count
        one = torch.ones(50, dtype=D)
        assert torch.equal(losses.penetrated_area(d, one, tau), losses.penetration_count(d, tau))


def test_penetration_smooth_with_areas_gradient():
    d = torch.tensor([[-0.001, 0.002, -0.0005, 0.01]], dtype=D, requires_grad=True)
    a = torch.tensor([2.0, 3.0, 5.0, 7.0], dtype=D)
    v = losses.penetration_smooth(d, 0.0, a)
    assert float(v.detach()) == pytest.approx(2.0 * 0.001 + 5.0 * 0.0005, rel=1e-12)
    v.sum().backward()
    # d/d(sdf) of sum a relu(-sdf): -a inside, 0 outside (pushes points out)
    assert d.grad.tolist() == [[-2.0, 0.0, -5.0, 0.0]]


class _HalfSpace:
    """A tool filling z < 0: exact SDF, no grid (every point gets queried)."""

    def sdf(self, p, compute_grad=True):
        return p[..., 2], None


@pytest.mark.parametrize("spacing", [0.0015, 0.0008])
def test_penetrated_area_of_a_sphere_cap_at_two_densities(spacing):
    """A sphere of radius R pushed h into a half-space has 2 pi R h of its surface inside: the
    area samples give that at any density, within the error of the cells that straddle the
    cap's rim (a Poisson-disk sample's Voronoi cell lies within ~one spacing of it, so at most a
    strip 2 spacings wide along the rim, 2 pi r_rim x 2 spacing, is misassigned)."""
    import trimesh

    from scope_torch.objects import _area_samples

    R = 0.01
    mesh = trimesh.creation.icosphere(subdivisions=6, radius=R)
    pts, w = _area_samples(mesh, spacing, seed=0)
    pts, w = torch.as_tensor(pts), torch.as_tensor(w)
    assert float(w.sum()) == pytest.approx(mesh.area, rel=1e-12)
    for h in (0.002, 0.005, 0.012):
        T = geo.make_transform(torch.eye(3, dtype=D), torch.tensor([0.0, 0.0, R - h], dtype=D))
        got, lp = losses.penetration_term(T, pts, w, _HalfSpace(), eps_pp=1e-5)
        exact = 2 * math.pi * R * h
        rim = 2 * math.pi * math.sqrt(max(R * R - (R - h) ** 2, 0.0))
        tol = rim * 2 * spacing + 0.01 * exact  # + the icosphere's polygon area error
        assert abs(float(got) - exact) < tol, (spacing, h, float(got), exact)
        assert float(lp) == pytest.approx(max(float(got) - 1e-5, 0.0), abs=1e-15)


def test_a_registered_pair_loss_enters_the_score():
    """A new pair loss is one registration (and a weight field): SCOPE computes it for every
    pair, records it, and its weight steers the kept pairs (here: a large penalty on odd tool
    hypotheses keeps only even ones)."""
    import dataclasses

    import torch

    from scope_torch import sim
    from scope_torch.scope import Scope, ScopeConfig

    @dataclasses.dataclass
    class Config(ScopeConfig):
        eta_odd: float = 1e3

    def odd_tool(ctx):
        nt = ctx.T_tool.shape[-3]
        odd = (torch.arange(nt) % 2).to(ctx.T_tool.dtype)
        return odd.expand(*ctx.T_poker.shape[:-2], nt)

    losses.register_pair_loss(losses.PairLoss("odd_tool", "L_odd", "eta_odd", odd_tool))
    try:
        with pytest.raises(ValueError, match="already registered"):
            losses.register_pair_loss(losses.PairLoss("odd_tool", "L_odd", "eta_odd", odd_tool))
        with pytest.raises(ValueError, match="weighed by ScopeConfig.eta_odd"):
            ScopeConfig(losses=("contact", "odd_tool"))
        cfg = Config(losses=("contact", "force", "odd_tool"), n_os=2, n_cs=4, n_opp=4)
        res = Scope(cfg).run(sim.sample_dual_arm_event(seed=3), seed=0)
        h = res.history[-1]
        assert "odd_tool" in h and float(h["odd_tool"].max()) == 0.0  # only even tools kept
        assert float(res.history[0]["odd_tool"].max()) == 0.0
    finally:
        losses.PAIR_LOSSES.pop("odd_tool", None)
    assert "odd_tool" not in losses.PAIR_LOSSES


def test_joint_contact_is_near_zero_at_the_truth_and_grows_away_from_it():
    """L_J on a simulated contact: at the true poses the surfaces touch (|gap| within the SDF
    grid's error bound) and one contact explains both wrenches (whitened QP residuals of a few
    units at most: the noise is the calibrated Sigma_m); moving either object 1 cm or 0.1 rad in
    the hand plane separates or interpenetrates the surfaces or misplaces the contact, and every
    such pair scores at least 50x higher. With the fast path off the numbers agree (1e-9)."""
    from scope_torch import fast, sim

    ev = sim.sample_dual_arm_event(seed=0)
    tr = ev.truth
    Tp, Tt = tr.T_ee_obj["poker"][None], tr.T_ee_obj["tool"][None]
    j = contact_model.joint_contact(ev, Tp, Tt, 0.4, 8, 1e-3)
    assert abs(float(j["gap"])) <= ev.tool.object.sdf_error_bound
    assert float(j["qp_tool"]) < 6.0 and float(j["qp_poker"]) < 6.0
    # the surfaces are tangent at the truth (normals opposite within the samples' resolution),
    # and the tangency term adds exactly |n_t + n_p|^2 / sigma^2
    assert float(j["tangency"]) < 0.1
    jt = contact_model.joint_contact(ev, Tp, Tt, 0.4, 8, 1e-3, 0.3)
    torch.testing.assert_close(jt["L_J"], j["L_J"] + j["tangency"] / 0.09, rtol=1e-12, atol=0)
    steps = torch.tensor(
        [[0.01, 0, 0], [-0.01, 0, 0], [0, 0.01, 0], [0, -0.01, 0], [0, 0, 0.1], [0, 0, -0.1]],
        dtype=torch.float64,
    )
    moved = geo.se2_to_matrix(steps)
    away_t = contact_model.joint_contact(ev, Tp, moved @ Tt, 0.4, 8, 1e-3)["L_J"]  # (1, 6)
    away_p = contact_model.joint_contact(ev, moved @ Tp, Tt, 0.4, 8, 1e-3)["L_J"]  # (6, 1)
    assert away_t.shape == (1, 6) and away_p.shape == (6, 1)
    assert float(torch.cat((away_t.flatten(), away_p.flatten())).min()) > 50 * float(j["L_J"])
    with fast.use_fast(False):
        eager = contact_model.joint_contact(ev, Tp, moved @ Tt, 0.4, 8, 1e-3)["L_J"]
    torch.testing.assert_close(eager, away_t, rtol=1e-9, atol=1e-9)
    # a full Sigma_m is used as a full weight, not cut to its diagonal: a diagonal matrix given
    # as full gives the same value (rounding only), a correlated one another value
    import dataclasses

    from scope_torch.events import ContactEvent

    def with_cov(cov):
        tool = dataclasses.replace(ev.tool, wrench_cov=cov)
        return ContactEvent(ev.poker, tool, None, {}, False)

    cov = ev.tool.wrench_cov.clone()
    same = contact_model.joint_contact(with_cov(cov + 0.0), Tp, moved @ Tt, 0.4, 8, 1e-3)["L_J"]
    torch.testing.assert_close(same, away_t, rtol=1e-9, atol=1e-9)
    corr = cov.clone()
    corr[0, 1] = corr[1, 0] = 0.5 * float((cov[0, 0] * cov[1, 1]).sqrt())
    other = contact_model.joint_contact(with_cov(corr), Tp, moved @ Tt, 0.4, 8, 1e-3)["L_J"]
    assert float((other - away_t).abs().max()) > 1e-6


def test_register_pair_loss_checks_the_smooth_variant():
    """A smooth variant must be callable, and a RefineConfig weight comes only with one; the
    paper's three losses have smooth variants weighed by eta_pen, eta_c, eta_f."""

    def zero(ctx):
        return torch.zeros(())

    with pytest.raises(TypeError, match="callable"):
        losses.register_pair_loss(losses.PairLoss("bad", "L_b", "eta_c", zero, smooth=1.0))
    with pytest.raises(ValueError, match="only with a smooth variant"):
        losses.register_pair_loss(losses.PairLoss("bad", "L_b", "eta_c", zero, smooth_weight="x"))
    assert "bad" not in losses.PAIR_LOSSES
    got = {n: (lo.smooth is not None, lo.smooth_weight) for n, lo in losses.PAIR_LOSSES.items()}
    assert got["penetration"] == (True, "eta_pen")
    assert got["contact"] == (True, "eta_c") and got["force"] == (True, "eta_f")


def test_joint_contact_with_both_normals_fits_the_truth_at_edges():
    """Where the poker's smooth tip or rod meets an edge of the tool, the physical contact
    normal is the poker's and the tool SDF's gradient is tens of degrees off it: the
    tool-normal model then scores the true pose pair far above its noise. With
    ``normals="both"`` every hit of these touches fits at the truth within the whitened noise
    (L_J below 10: two friction-cone fits of a few units each plus the gap), and the value is
    never above the tool-normal model's (it keeps the better explanation)."""
    from scope_torch import sim

    n = 0
    for seed, touches in ((99001, (None,)), (33002, (None, 17))):
        rig = sim.TouchRig(tool="wrench", poker="poker", seed=seed)
        for i in touches:
            ev = rig.touch(i)
            if ev.miss:
                continue
            T = ev.truth.T_ee_obj
            args = (ev, T["poker"][None], T["tool"][None], 0.4, 8, 1e-3, 0.3, (0.05, 0.002))
            tool = contact_model.joint_contact(*args, pairwise=True)
            both = contact_model.joint_contact(*args, pairwise=True, normals="both")
            assert float(both["L_J"]) <= float(tool["L_J"]) + 1e-9
            assert float(both["L_J"]) < 10.0, (seed, i, float(both["L_J"]))
            n += 1
    assert n >= 2
    with pytest.raises(ValueError, match="normals must be 'tool' or 'both'"):
        contact_model.joint_contact(*args, normals="poker")


def test_a_prepared_joint_contact_model_on_a_batch_scores_each_trial_as_alone():
    """contact_model.JointContact, built once on a batch of two events and called on many
    hypotheses per trial, gives each trial what joint_contact gives on that trial's event
    alone (another batch layout of the same per-placement model: 1e-12 relative), for the
    table and the pairwise form; it refuses hypotheses in another dtype or with NaN."""
    from scope_torch import sim
    from scope_torch.events import stack_events

    evs = [sim.sample_dual_arm_event(seed=s) for s in (0, 1)]
    ev = stack_events(evs)
    steps = torch.tensor([[0.0, 0, 0], [0.004, -0.002, 0.03], [-0.003, 0.001, -0.05]])
    moved = geo.se2_to_matrix(steps.double())
    Tp = torch.stack([moved @ e.truth.T_ee_obj["poker"] for e in evs])  # (2, 3, 4, 4)
    Tt = torch.stack([moved.flip(0) @ e.truth.T_ee_obj["tool"] for e in evs])
    args = (0.4, 8, 1e-3, 0.3, (0.05, 0.002))
    for normals in ("tool", "both"):
        model = contact_model.JointContact(ev, *args, normals)
        for pairwise in (False, True):
            got = model(Tp, Tt, pairwise=pairwise)
            assert got["L_J"].shape == ((2, 3) if pairwise else (2, 3, 3))
            for b, e in enumerate(evs):
                want = contact_model.joint_contact(e, Tp[b], Tt[b], *args, pairwise, normals)
                for k in ("L_J", "gap", "qp_tool", "qp_poker"):
                    torch.testing.assert_close(got[k][b], want[k], rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match=r"T_poker must be torch.float64"):
        model(Tp.float(), Tt.float())
    bad = Tt.clone()
    bad[0, 1, 0, 3] = float("nan")
    with pytest.raises(ValueError, match="T_tool contains NaN"):
        model(Tp, bad)

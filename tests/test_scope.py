"""SCOPE end to end on the simulator: behaviour, invariances, determinism, gradients, errors."""

import dataclasses
import math
import warnings

import pytest
import torch

from scope_torch import contact_model, losses, metrics, point_index, sim
from scope_torch import geometry as geo
from scope_torch.cpf import NoContactError
from scope_torch.events import ArmMeasurement, ContactEvent, GroundTruth
from scope_torch.pose_search import PoseSearchConfig
from scope_torch.scope import Scope, ScopeConfig, best_pairs

D = torch.float64
FAST = dict(n_os=6, n_cs=12)


@pytest.fixture(scope="module")
def event():
    return sim.sample_dual_arm_event(seed=3)


def test_best_pairs_against_sorting():
    gen = torch.Generator().manual_seed(0)
    S = torch.rand(3, 5, 5, dtype=D, generator=gen)
    ip, jt, kept = best_pairs(S, 5)
    for b in range(3):
        ref = sorted((float(S[b, i, j]), i, j) for i in range(5) for j in range(5))[:5]
        assert kept[b].tolist() == pytest.approx([r[0] for r in ref])
        assert list(zip(ip[b].tolist(), jt[b].tolist(), strict=True)) == [r[1:] for r in ref]


def test_result_shapes_and_estimate(event):
    cfg = ScopeConfig(**FAST)
    res = Scope(cfg).run(event, seed=0)
    est = res.estimate()
    assert set(est) == {"poker", "tool"}
    for k in est:
        assert est[k].shape == (4, 4)
        geo.check_transform(est[k])
        assert res.poses[k].xzt.shape == (cfg.n_opp, 3)
        assert torch.allclose(res.poses[k].weights.sum(), torch.tensor(1.0, dtype=D))
        assert res.contacts[k].points_world.shape == (cfg.n_opp, cfg.n_clp, 3)
    assert len(res.history) == cfg.n_os
    for h in res.history:
        assert h["score"].shape == (cfg.n_opp,)
        # kept pairs are the best ones: scores sorted ascending
        assert torch.all(h["score"][1:] >= h["score"][:-1])
    d = res.to_dict()
    assert set(d["estimate"]) == {"poker", "tool"}
    assert len(d["history"]) == cfg.n_os


def test_contact_found_and_errors_fall_below_initial_spread():
    """Over a few default-noise events the contact is localised and the pose particles move
    towards the truth (a single contact leaves the tool's pose partly ambiguous, so the test
    is on the batch mean, not on every trial)."""
    from scope_torch.viz import particle_errors

    events = sim.sample_dual_arm_events(4, seed=5)
    res = Scope(ScopeConfig()).run_batch(events, seed=1)
    c_err = (res.contact_point() - events.truth.contact_point).norm(dim=-1)
    assert float(c_err.max()) < 0.015
    for k in ("poker", "tool"):
        t0, r0 = particle_errors(
            res.history[0][f"xzt_{k}"], res.nominal[k], events.truth.T_ee_obj[k]
        )
        t1, r1 = particle_errors(
            res.history[-1][f"xzt_{k}"], res.nominal[k], events.truth.T_ee_obj[k]
        )
        rg = 100 * res.radius_of_gyration[k]
        before = t0.mean() + rg * torch.deg2rad(r0.mean())
        after = t1.mean() + rg * torch.deg2rad(r1.mean())
        assert float(after) < float(before), k


def _move_rig(ev: ContactEvent, T: torch.Tensor) -> ContactEvent:
    def arm(m: ArmMeasurement) -> ArmMeasurement:
        return dataclasses.replace(m, T_world_ee=T @ m.T_world_ee)

    R = T[:3, :3]
    truth = GroundTruth(
        ev.truth.T_ee_obj,
        geo.transform_points(T, ev.truth.contact_point[None])[0],
        R @ ev.truth.contact_force,
    )
    return ContactEvent(arm(ev.poker), arm(ev.tool), truth, ev.info)


def test_invariant_to_moving_the_whole_rig(event):
    T = geo.make_transform(
        geo.rotation_from_z(torch.tensor([0.3, -0.5, 0.8], dtype=D)),
        torch.tensor([1.0, -2.0, 0.5], dtype=D),
    )
    moved = _move_rig(event, T)
    cfg = ScopeConfig(**FAST)
    a = Scope(cfg).run(event, seed=7)
    b = Scope(cfg).run(moved, seed=7)
    for k in ("poker", "tool"):
        assert torch.allclose(a.estimate()[k], b.estimate()[k], atol=1e-9)
    pa = geo.transform_points(T, a.contact_point()[None])[0]
    assert torch.allclose(pa, b.contact_point(), atol=1e-9)


def test_determinism_and_seed_sensitivity(event):
    cfg = ScopeConfig(**FAST)
    a = Scope(cfg).run(event, seed=11)
    b = Scope(cfg).run(event, seed=11)
    c = Scope(cfg).run(event, seed=12)
    for k in ("poker", "tool"):
        assert torch.equal(a.poses[k].xzt, b.poses[k].xzt)
    assert not torch.equal(a.poses["tool"].xzt, c.poses["tool"].xzt)


def test_run_batch(event):
    events = sim.sample_dual_arm_events(3, seed=20)
    cfg = ScopeConfig(**FAST)
    res = Scope(cfg).run_batch(events, seed=0)
    assert res.estimate()["tool"].shape == (3, 4, 4)
    errs = metrics.pose_errors(res, events.truth)
    assert errs["tool"]["trans_cm"].shape == (3,)
    assert torch.isfinite(errs["e_agg"]).all()
    # each trial's contact particles sit on its own tool, carried by its own hand pose
    for k in ("poker", "tool"):
        bel, T_ee = res.contacts[k], res.poses[k].T_ee_obj  # (3, n_opp, ...)
        T_w = getattr(events, k).T_world_ee[:, None] @ T_ee  # (3, n_opp, 4, 4)
        expect = geo.transform_points(T_w, bel.points_obj)
        assert torch.allclose(bel.points_world, expect, atol=1e-12), k
    with pytest.raises(ValueError, match="one batch dimension"):
        Scope(cfg).run_batch(event)


def test_init_from_previous_particles(event):
    """init=particles (no memory), and init=result with rejuvenation off: the first iteration
    starts from the given particles, so every kept pose is one of them moved by at most one
    step of the pose noise."""
    cfg = ScopeConfig(**FAST, rejuvenate=0)
    first = Scope(cfg).run(event, seed=0)
    half = torch.tensor(cfg.pose_noise, dtype=D)
    for kw in ({"particles": first.particles}, {"init": first}):
        second = Scope(cfg).run(event, seed=1, **kw)
        assert len(second.events) == (1 if "particles" in kw else 2)
        for k in ("poker", "tool"):
            kept = second.history[0][f"xzt_{k}"]  # (n_opp, 3)
            gap = (kept[:, None, :] - first.particles[k][None, :, :]).abs()  # (kept, init, 3)
            assert bool((gap <= half + 1e-12).all(-1).any(-1).all()), k
    with pytest.raises(ValueError, match=r"particles\['poker'\] must have shape"):
        Scope(cfg).run(event, particles={"poker": torch.zeros(3, 3), "tool": torch.zeros(3, 3)})
    nan = {k: v.clone() for k, v in first.particles.items()}
    nan["tool"][0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"particles\['tool'\] contains NaN"):
        Scope(cfg).run(event, particles=nan)
    with pytest.raises(TypeError, match="init must be a previous ScopeResult"):
        Scope(cfg).run(event, init=first.particles)
    with pytest.raises(ValueError, match="not both"):
        Scope(cfg).run(event, init=first, particles=first.particles)


def test_smooth_loss_gradients_wrt_pose_parameters(event):
    """Penetration (smooth) and contact consistency as functions of the tool's [x, z, theta]."""
    tool = event.tool.object
    poker = event.poker.object
    pk_pts = poker.surface_points[::7]
    T_wp = event.poker.T_world_ee @ event.truth.T_ee_obj["poker"]
    c_world = event.truth.contact_point
    tool_contacts = tool.surface_points[:5]
    w = torch.full((5,), 0.2, dtype=D)

    def f(xzt):
        T_wt = event.tool.T_world_ee @ geo.se2_to_matrix(xzt)
        pts = geo.transform_points(geo.invert(T_wt) @ T_wp, pk_pts)
        d, _ = tool.sdf(pts)
        pen = losses.penetration_smooth(d, margin=0.002)
        pc = geo.transform_points(T_wt, tool_contacts)
        lc = losses.contact_consistency(c_world[None], torch.ones(1, dtype=D), pc, w)
        return torch.stack((pen, lc))

    x0 = geo.matrix_to_se2(event.truth.T_ee_obj["tool"]) + torch.tensor(
        [0.001, -0.002, 0.05], dtype=D
    )
    x0 = x0.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (x0,), eps=1e-7, atol=1e-5, rtol=1e-3)


def test_bad_inputs(event):
    with pytest.raises(ValueError, match="n_opp"):
        ScopeConfig(n_opp=0)
    with pytest.raises(ValueError, match="losses"):
        ScopeConfig(losses=("contact", "magic"))
    with pytest.raises(TypeError, match="ContactEvent"):
        Scope().run(event.tool)
    zero = dataclasses.replace(event.tool, wrench=torch.zeros(6, dtype=D))
    with pytest.raises(NoContactError, match="no contact"):
        Scope().run(ContactEvent(event.poker, zero, event.truth))
    not_obj = dataclasses.replace(event.tool, object="wrench")
    with pytest.raises(TypeError, match="ObjectModel"):
        Scope().run(ContactEvent(event.poker, not_obj, event.truth))


def test_initialisation_refuses_a_box_with_almost_no_valid_grasp(event):
    far = {"poker": (0.3, 0.3, 3.0), "tool": (0.3, 0.3, 3.0)}
    with pytest.raises(ValueError, match="could not initialise the .* pose particles"):
        Scope(ScopeConfig(init_box=far, min_acceptance=0.5, **FAST)).run(event, seed=0)


def test_penetration_counter_equals_querying_every_point(event):
    """N_PP from the clustered counter (far points are never queried) equals the count over
    a query of every point, on placements that overlap the tool by various amounts."""
    poker, tool = event.poker.object, event.tool.object
    pts = poker.surface_points.to(D)
    g = torch.Generator().manual_seed(0)
    # place the poker's points around the tool's surface: random rotations about y, offsets
    # that put the tip region in, near and far from the tool
    n = 60
    th = (2 * torch.rand(n, generator=g, dtype=D) - 1) * 3.0
    tip = pts[poker.contact_region].mean(0)
    target = tool.surface_points[torch.randint(tool.surface_points.shape[0], (n,), generator=g)]
    R = geo.rot_y(th)
    shift = target - (R @ tip) + 0.01 * torch.randn(n, 3, generator=g, dtype=D)
    T = geo.make_transform(R, shift).reshape(6, 10, 4, 4)
    got = point_index.point_clusters(pts).count_inside(T, tool)
    d, _ = tool.sdf(geo.transform_points(T, pts), compute_grad=False)
    ref = losses.penetration_count(d)
    assert torch.equal(got, ref)
    assert int((ref > 0).sum()) > 10 and int((ref == 0).sum()) > 5  # both cases occur
    # and SCOPE's L_P from it
    assert torch.equal((got - 3.0).clamp(min=0), losses.penetration_loss(d, 3.0))


def test_all_pairs_equals_broadcast_losses():
    g = torch.Generator().manual_seed(1)
    a = torch.randn(2, 4, 7, 3, generator=g, dtype=D)
    b = torch.randn(2, 5, 6, 3, generator=g, dtype=D)
    wa = torch.softmax(torch.randn(2, 4, 7, generator=g, dtype=D), -1)
    wb = torch.softmax(torch.randn(2, 5, 6, generator=g, dtype=D), -1)
    got = losses.all_pairs(a, wa, b, wb)
    ref = losses.contact_consistency(
        a[:, :, None], wa[:, :, None], b[:, None], wb[:, None]
    )  # (2, 4, 5)
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-14)
    ref_f = losses.force_alignment(a[:, :, None], wa[:, :, None], -b[:, None], wb[:, None])
    torch.testing.assert_close(losses.all_pairs(a, wa, b, wb), ref_f, rtol=1e-12, atol=1e-14)


def test_cost_tables_do_not_change_scope(event):
    """SCOPE with CPFGrasp's cost tables equals SCOPE with per-particle QPs."""
    out = {}
    for mode in ("table", "particles"):
        res = Scope(ScopeConfig(cpf_evaluate=mode, n_os=4, n_cs=10)).run(event, seed=2)
        out[mode] = res
    a, b = out["table"], out["particles"]
    for k in ("poker", "tool"):
        torch.testing.assert_close(a.poses[k].xzt, b.poses[k].xzt, rtol=1e-12, atol=1e-12)
        assert torch.equal(a.contacts[k].indices, b.contacts[k].indices)
    torch.testing.assert_close(a.history[-1]["score"], b.history[-1]["score"])
    with pytest.raises(ValueError, match="cpf_evaluate"):
        ScopeConfig(cpf_evaluate="gpu")


def test_penetrated_area_clustered_equals_every_point_with_a_threshold(event):
    """The clustered area below a threshold > 0 (the pruning pads the box by one grid cell plus
    the threshold) equals the area summed over a query of every point."""
    poker, tool = event.poker.object, event.tool.object
    pts, w = poker.area_samples(0.001)
    w = w * 1e6
    g = torch.Generator().manual_seed(1)
    n = 60
    th = (2 * torch.rand(n, generator=g, dtype=D) - 1) * 3.0
    tip = pts[pts[:, 2] > 0.09].mean(0)
    target = tool.surface_points[torch.randint(tool.surface_points.shape[0], (n,), generator=g)]
    R = geo.rot_y(th)
    shift = target - (R @ tip) + 0.01 * torch.randn(n, 3, generator=g, dtype=D)
    T = geo.make_transform(R, shift).reshape(6, 10, 4, 4)
    d, _ = tool.sdf(geo.transform_points(T, pts), compute_grad=False)
    for tau in (0.0, 0.0011, 0.004):
        got, lp = losses.penetration_term(T, pts, w, tool, eps_pp=20.0, threshold=tau)
        ref = losses.penetrated_area(d, w, tau)
        # the same terms, summed in another order: float64 rounding only
        assert torch.allclose(got, ref, rtol=1e-12, atol=1e-9)
        assert torch.allclose(lp, (ref - 20.0).clamp(min=0), rtol=1e-12, atol=1e-9)
        assert int((ref > 0).sum()) > 10 and int((ref == 0).sum()) > 3  # both cases occur


def test_penetrated_area_does_not_depend_on_the_sampling_density():
    """N_PP (mm^2) at the true poses of 12 trials, from area samples 1 mm and 0.5 mm apart and
    from the authors' kind of voxel band: the means agree within the quantisation (a sample's
    area, <= ~2 mm^2, times the ~20 samples along the near region's rim, over sqrt(12))."""
    ev = sim.sample_dual_arm_events(12, seed=11)
    poker, tool = ev.poker.object, ev.tool.object
    T_wp = ev.poker.T_world_ee @ ev.truth.T_ee_obj["poker"]
    T_wt = ev.tool.T_world_ee @ ev.truth.T_ee_obj["tool"]
    T_rel = geo.invert(T_wt) @ T_wp
    means = []
    sets = (poker.area_samples(0.001), poker.area_samples(0.0005), poker.voxel_band_samples())
    for pts, w in sets:
        a, _ = losses.penetration_term(T_rel, pts, w * 1e6, tool, threshold=0.0011)
        means.append(float(a.mean()))
    # a 4 mm tip touching a face has 2 pi R h = 27.6 mm^2 within h = 1.1 mm of it
    assert all(15.0 < m < 40.0 for m in means), means
    assert max(means) - min(means) < 2.0 * 20 / math.sqrt(12), means


def test_scope_records_n_pp_and_l_p_from_it(event):
    cfg = ScopeConfig(eps_pp=5.0, **FAST)
    res = Scope(cfg).run(event, seed=0)
    for h in res.history:
        assert torch.equal(h["penetration"], (h["n_pp"] - 5.0).clamp(min=0))
        assert bool((h["n_pp"] >= 0).all())


def test_penetration_config_ranges():
    for bad in (
        dict(penetration_threshold=-0.001),
        dict(penetration_spacing=0.0),
        dict(eps_pp=-1.0),
        dict(eta_p=-0.1),
    ):
        name = next(iter(bad))
        with pytest.raises(ValueError, match=f"ScopeConfig.{name}"):
            ScopeConfig(**bad)
    with pytest.raises(ValueError, match="penetration_set"):
        ScopeConfig(penetration_set="points")
    c = ScopeConfig()
    assert (c.eps_pp, c.eta_p, c.penetration_threshold) == (48.0, 0.015, 0.0011)


# ---------------------------------------------------------------------------------------------
# several touches: memory
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def touches():
    """Three touches of one grasp: events at the nominal grasps (the same true in-hand poses)
    with different hand poses and contacts."""
    evs = sim.sample_dual_arm_events(
        3, seed=50, tool_spread=(0.0, 0.0, 0.0), poker_spread=(0.0, 0.0, 0.0)
    )
    return [evs[i] for i in range(3)]


def _same_result(a, b):
    for k in ("poker", "tool"):
        assert torch.equal(a.poses[k].xzt, b.poses[k].xzt)  # one code path: bit for bit
        assert torch.equal(a.particles[k], b.particles[k])
        assert torch.equal(a.contacts[k].indices, b.contacts[k].indices)


def test_memory_with_one_event_is_single_touch_scope(touches):
    cfg = ScopeConfig(**FAST)
    one = Scope(cfg).run(touches[0], seed=4)
    seq = Scope(cfg).run_sequence([touches[0]], seed=4)
    _same_result(one, seq)
    assert len(one.events) == 1 and one.events[0] is touches[0] and one.touch_contacts is None


def test_memory_keeps_every_touch_and_is_deterministic(touches):
    cfg = ScopeConfig(**FAST)
    a = Scope(cfg).run_sequence(touches, seed=1)
    b = Scope(cfg).run_sequence(touches, seed=1)
    _same_result(a, b)
    assert [e is t for e, t in zip(a.events, touches, strict=True)] == [True] * 3
    # the online loop gives the same result as the recorded list
    g = torch.Generator().manual_seed(1)
    r = None
    for e in touches:
        r = Scope(cfg).run(e, init=r, generator=g)
    _same_result(a, r)
    assert a.touch_contacts["tool"].indices.shape == (3, cfg.n_opp, cfg.n_clp)
    # the last touch's contacts are the result's contacts
    assert torch.equal(a.touch_contacts["tool"].indices[-1], a.contacts["tool"].indices)
    assert not torch.equal(
        a.poses["tool"].xzt, Scope(cfg).run(touches[-1], seed=1).poses["tool"].xzt
    )


def test_score_over_touches_is_the_sum_of_per_touch_scores(touches):
    """The stacked (touches x pairs) scoring equals scoring each touch on its own with the same
    contact beliefs (brute force over touches), for every loss."""
    cfg = ScopeConfig(n_opp=4, n_clp=6, n_cs=3)
    sc = Scope(cfg)
    ev = sc._stack_touches(touches)  # batch (K,)
    g = torch.Generator().manual_seed(0)
    xzt = {
        k: (2 * torch.rand(4, 3, generator=g, dtype=D) - 1) * torch.tensor([0.003, 0.003, 0.05])
        for k in ("poker", "tool")
    }
    nominal = {k: getattr(ev, k).object.T_ee_obj_nominal.to(D) for k in ("poker", "tool")}
    T = {k: (geo.se2_to_matrix(xzt[k]) @ nominal[k]).expand(3, 4, 4, 4) for k in xzt}
    bel = dict(
        zip(
            ("poker", "tool"),
            sc.cpf.run_many([ev.poker, ev.tool], T_ee_obj=[T["poker"], T["tool"]], generator=g),
            strict=True,
        )
    )
    pen = point_index.point_clusters(*sc._penetration_set(ev.poker.object, D))
    L = sc._pair_losses(ev, T["poker"], T["tool"], bel["poker"], bel["tool"], pen)
    from scope_torch.scope import _touch_belief

    for t, e in enumerate(touches):
        one = sc._pair_losses(
            e,
            T["poker"][t],
            T["tool"][t],
            _touch_belief(bel["poker"], t, 0),
            _touch_belief(bel["tool"], t, 0),
            pen,
        )
        for name in ("contact", "force", "penetration", "n_pp"):
            # the same arithmetic on a slice of the batch: rounding only (float64)
            torch.testing.assert_close(L[name][t], one[name], rtol=1e-12, atol=1e-12)
    S = losses.scope_score(L["penetration"], L["contact"], L["force"], 0.015, 20.0, 1.0)
    total = S.sum(0)
    brute = sum(
        losses.scope_score(L["penetration"][t], L["contact"][t], L["force"][t], 0.015, 20.0, 1.0)
        for t in range(3)
    )
    torch.testing.assert_close(total, brute, rtol=1e-12, atol=1e-12)


def _miss_through_tool(event):
    """A miss whose stroke drives the poker 2 cm through where the tool truly is."""
    p = event.poker
    approach = p.T_world_ee[:3, 2]  # the poker's axis: E's z
    steps = torch.linspace(-0.03, 0.02, 6, dtype=D)
    path = p.T_world_ee.expand(6, 4, 4).clone()
    path[:, :3, 3] = p.T_world_ee[:3, 3] + steps[:, None] * approach
    poker = dataclasses.replace(p, path=path, T_world_ee=path[-1], series=None)
    return ContactEvent(poker, event.tool, None, {}, True)


def test_a_miss_penalises_the_poses_it_would_have_hit(touches):
    cfg = ScopeConfig(n_opp=3)
    sc = Scope(cfg)
    miss = _miss_through_tool(touches[0])
    ev = sc._stack_touches([touches[1], miss])  # batch (2,): a hit and the miss
    far = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=D)
    xzt_t = torch.tensor([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0], [-0.03, 0.03, 0.0]], dtype=D)
    nominal = {k: getattr(ev, k).object.T_ee_obj_nominal.to(D) for k in ("poker", "tool")}
    T = {
        "poker": (geo.se2_to_matrix(far) @ nominal["poker"]).expand(2, 3, 4, 4),
        "tool": (geo.se2_to_matrix(xzt_t) @ nominal["tool"]).expand(2, 3, 4, 4),
    }
    pen = point_index.point_clusters(*sc._penetration_set(ev.poker.object, D))
    free = sc._free_space(ev, T, torch.as_tensor(ev.miss), pen)  # (3, 3)
    assert free.shape == (3, 3)
    # at the true tool pose the stroke goes through the tool: a large penetrated area
    assert float(free[0, 0]) > 50.0
    # the hit touch contributes nothing (only misses count)
    hit_only = sc._free_space(ev, T, torch.tensor([False, False]), pen)
    assert float(hit_only.abs().max()) == 0.0
    # end to end: after a hit near the truth, a miss through the true tool pose pushes the
    # pose pairs out of the stroke: pairs it would have hit get lower weights, and the kept
    # pairs' penetrated area along the stroke falls more than fivefold
    first = Scope(ScopeConfig(**FAST)).run(touches[0])
    res = Scope(ScopeConfig(**FAST, rejuvenate=0)).run(miss, init=first)
    h0, h1 = res.history[0], res.history[-1]
    hit_by_stroke = h0["free_space"] > 0
    assert bool(hit_by_stroke.any()) and bool((~hit_by_stroke).any())
    assert float(h0["weights"][hit_by_stroke].max()) < float(h0["weights"][~hit_by_stroke].min())
    assert float(h1["free_space"].sum()) < 0.2 * float(h0["free_space"].sum())


def test_the_approach_of_a_hit_is_free_space(touches):
    """ScopeConfig.eta_approach: a hit's stroke before its stop pose is free space too. A
    stroke that would have driven the poker through the true tool before stopping penetrates
    at the true pose on its approach poses only; the term is off by default (no key, the same
    result) and, switched on, recorded per kept pair."""
    cfg = ScopeConfig(n_opp=3)
    sc = Scope(cfg)
    through = _miss_through_tool(touches[0])
    through = ContactEvent(through.poker, through.tool, None, {}, False)  # flagged a hit
    ev = sc._stack_touches([touches[1], through])
    P = ev.poker.path.shape[-3]
    zero = torch.zeros(3, 3, dtype=D)
    nominal = {k: getattr(ev, k).object.T_ee_obj_nominal.to(D) for k in ("poker", "tool")}
    T = {k: (geo.se2_to_matrix(zero) @ nominal[k]).expand(2, 3, 4, 4) for k in nominal}
    pen = point_index.point_clusters(*sc._penetration_set(ev.poker.object, D))
    before = torch.arange(P) < P - 1
    approach = torch.stack((torch.zeros(P, dtype=torch.bool), before))  # (K, P)
    free = sc._free_space(ev, T, approach, pen)
    assert float(free[0, 0]) > 50.0  # the true poses: the approach went through the tool
    only_stop = torch.stack((torch.zeros(P, dtype=torch.bool), ~before))
    stop = sc._free_space(ev, T, only_stop, pen)
    assert float(free[0, 0]) > float(stop[0, 0])  # the stop pose is not what counts
    plain = Scope(ScopeConfig(**FAST)).run_sequence(touches[:2], seed=3)
    off = Scope(ScopeConfig(**FAST, eta_approach=0.0)).run_sequence(touches[:2], seed=3)
    _same_result(plain, off)
    assert "approach_space" not in plain.history[-1]
    on = Scope(ScopeConfig(**FAST, eta_approach=0.015)).run_sequence(touches[:2], seed=3)
    a = on.history[-1]["approach_space"]
    assert a.shape == on.history[-1]["score"].shape and bool((a >= 0).all())


def test_sequence_bad_inputs(touches):
    sc = Scope(ScopeConfig(**FAST))
    with pytest.raises(ValueError, match="non-empty list"):
        sc.run_sequence([])
    other = sim.sample_dual_arm_event(tool="hex_key", seed=2)
    with pytest.raises(ValueError, match=r"events\[1\]\.tool holds 'hex_key' but events\[0\]"):
        sc.run_sequence([touches[0], other])
    wide = dataclasses.replace(touches[1].tool, gripper_width=touches[1].tool.gripper_width + 0.004)
    with pytest.raises(ValueError, match=r"events\[1\]\.tool's gripper width differs .* 4\.00 mm"):
        sc.run_sequence([touches[0], ContactEvent(touches[1].poker, wide)])
    blind = ContactEvent(touches[1].poker, touches[1].tool, None, {}, True)
    with pytest.raises(ValueError, match=r"events\[1\] is a miss but has no poker\.path"):
        sc.run_sequence([touches[0], blind])
    with pytest.raises(TypeError, match=r"events\[1\] must be a ContactEvent"):
        sc.run_sequence([touches[0], "touch"])
    quiet = dataclasses.replace(touches[2].tool, wrench=torch.zeros(6, dtype=D))
    refuse = Scope(ScopeConfig(**FAST, soft_touch="refuse"))
    with pytest.raises(NoContactError, match=r"no contact on events\[1\]\.tool"):
        refuse.run_sequence([touches[0], ContactEvent(touches[2].poker, quiet)])
    with pytest.raises(ValueError, match=r"ScopeConfig\.soft_touch must be one of"):
        ScopeConfig(soft_touch="ignore")


def test_refinement_and_priors_keep_working_with_memory(touches):
    """A two-touch run with refinement (on the latest touch) and with an explicit prior: the
    refinement's before/after scores are recorded and never worse; the prior path gives the
    same result as the default (both are the paper's box)."""
    from scope_torch.pose_prior import UniformBoxPrior
    from scope_torch.refine import RefineConfig

    cfg = ScopeConfig(refine=RefineConfig(steps=2, top_k=2), **FAST)
    sc = Scope(cfg)
    res = sc.run_sequence(touches[:2], seed=3)
    h = res.history[-1]
    assert len(res.events) == 2 and "refine_after" in h
    assert bool((h["refine_after"] <= h["refine_before"] + 1e-9).all())
    plain = Scope(ScopeConfig(**FAST)).run_sequence(touches[:2], seed=3)
    boxed = Scope(
        ScopeConfig(**FAST), prior=UniformBoxPrior.from_config(ScopeConfig())
    ).run_sequence(touches[:2], seed=3)
    _same_result(plain, boxed)


def test_a_miss_as_the_first_touch_then_a_hit(touches):
    """A first poke that misses (the rig's standard poke can) gives the prior's particles scored
    on free space alone; the next touch continues from it with both touches in memory."""
    miss = _miss_through_tool(touches[0])
    sc = Scope(ScopeConfig(**FAST))
    first = sc.run(miss, seed=0)
    assert first.events == [miss] and "free_space" in first.history[0]
    assert "contact" not in first.history[0] or float(first.history[0]["contact"].abs().max()) == 0
    second = sc.run(touches[1], init=first, seed=1)
    assert len(second.events) == 2 and second.touch_contacts["tool"].indices.shape[0] == 2
    assert bool(torch.isfinite(second.estimate()["tool"]).all())


# ------------------------------------------------------------------------------ ScopeConfig
@pytest.mark.parametrize(
    "field,value",
    [
        ("mu", 0.0),
        ("mu", -0.4),
        ("mu", math.nan),
        ("eta_p", -1.0),
        ("eta_c", -20.0),
        ("eta_f", -1e-9),
        ("eta_q", -1.0),
        ("eta_prior", -1.0),
        ("eps_pp", -1.0),
        ("spread", 0.0),
        ("spread", 0.5),
        ("qp_scale", 0.0),
        ("contact_step", -0.001),
        ("grasp_tol", 0.0),
        ("min_acceptance", 1.5),
        ("pose_noise", (0.001, 0.001)),
        ("pose_noise", (0.001, -0.001, 0.01)),
        ("penetration_points", 0),
        ("use_contact_region", "yes"),
        ("n_clp", 0),
        ("n_os", 2.5),
        ("num_threads", 0),
        ("cpf_init", "magic"),
        ("init_box", {"poker": (0.01, 0.01, -0.1), "tool": (0.03, 0.03, 0.7)}),
    ],
)
def test_scope_config_refuses_every_out_of_range_field(field, value):
    with pytest.raises(ValueError, match=rf"ScopeConfig\.{field}"):
        ScopeConfig(**{field: value})


def test_scope_config_defaults_and_boundaries_are_accepted():
    ScopeConfig()
    ScopeConfig(eta_p=0.0, eta_c=0.0, eps_pp=0.0, contact_step=0.0, min_acceptance=0.0)
    ScopeConfig(pose_noise=(0.0, 0.0, 0.0), penetration_points=1, min_acceptance=1.0)


# ------------------------------------------------------------------------------ no contact
@pytest.mark.parametrize("arm", ["poker", "tool"])
def test_no_contact_error_names_the_arm(event, arm):
    quiet = dataclasses.replace(getattr(event, arm), wrench=torch.zeros(6, dtype=D))
    arms = {"poker": event.poker, "tool": event.tool, arm: quiet}
    with pytest.raises(NoContactError, match=rf"no contact on event\.{arm} \(the {arm} arm\)"):
        Scope().run(ContactEvent(arms["poker"], arms["tool"]), seed=0)


# ------------------------------------------------------------------------------ soft touches
#: a short search (the properties tested hold for any search budget)
SOFT = dict(FAST, search=PoseSearchConfig(iterations=4, chain_steps=40))


def _soft(e, arm="tool"):
    """``e`` with ``arm``'s wrench replaced by noise-level values: a whitened force norm of
    0.5 * sqrt(3) < min_force_sigma (3), as when a light push hides in that arm's noise."""
    m = getattr(e, arm)
    sd = torch.diagonal(m.wrench_cov, dim1=-2, dim2=-1).sqrt()
    quiet = dataclasses.replace(m, wrench=0.5 * sd)
    arms = {"poker": e.poker, "tool": e.tool, arm: quiet}
    return ContactEvent(arms["poker"], arms["tool"], e.truth, e.info, e.miss)


def _summed_joint_contact(cfg, result, events):
    """``sum_k L_J^(k)`` of the pairs (poker i, tool i) of ``result.poses`` over ``events``,
    from contact_model.joint_contact on each touch alone (no stacking)."""
    s = cfg.search
    T = {k: result.poses[k].T_ee_obj for k in ("poker", "tool")}
    return sum(
        contact_model.joint_contact(
            e,
            T["poker"],
            T["tool"],
            cfg.mu,
            cfg.n_f,
            s.gap_sigma,
            s.tangency_sigma,
            (s.force_sigma, s.lever_sigma),
            pairwise=True,
            normals=s.normals,
        )["L_J"]
        for e in events
    )


def test_a_soft_touch_is_used_by_the_search_and_skipped_on_request(touches):
    """A touch whose holding-arm force is within noise: "use" (default) keeps the sequence and
    the pose search scores it (the posterior samples' scores are the summed joint contact
    loss of both touches, recomputed touch by touch); "skip" warns naming it and gives the
    result of the sequence without it; "refuse" raises; alone it is refused."""
    t0, soft = touches[0], _soft(touches[1])
    cfg = ScopeConfig(**SOFT)
    assert not bool(Scope(cfg).cpf.detected(soft.tool)) and bool(
        Scope(cfg).cpf.detected(soft.poker)
    )
    used = Scope(cfg).run_sequence([t0, soft], seed=2)
    assert len(used.events) == 2 and bool(used.posterior.used)
    both = _summed_joint_contact(cfg, used, [t0, soft])
    first = _summed_joint_contact(cfg, used, [t0])
    torch.testing.assert_close(used.posterior.score, both, rtol=1e-6, atol=1e-6)
    assert bool((both > first).all())  # the soft touch's own L_J is in the score (and > 0)

    skip = ScopeConfig(**SOFT, soft_touch="skip")
    with pytest.warns(UserWarning, match=r"events\[1\].*left out.*soft_touch='skip'"):
        skipped = Scope(skip).run_sequence([t0, soft, touches[2]], seed=2)
    _same_result(skipped, Scope(skip).run_sequence([t0, touches[2]], seed=2))
    with pytest.warns(UserWarning, match=r"events\[1\].*left out"):
        online = Scope(skip).run(soft, init=Scope(skip).run(t0, seed=2), seed=2)
    assert len(online.events) == 1  # the previous belief, unchanged

    with pytest.raises(NoContactError, match=r"no contact on events\[1\]\.tool"):
        Scope(ScopeConfig(**SOFT, soft_touch="refuse")).run_sequence([t0, soft], seed=2)
    for policy in ("use", "skip"):  # the paper's SCOPE needs both arms' wrenches
        with pytest.raises(NoContactError, match=r"no contact on event\.tool"):
            Scope(ScopeConfig(**SOFT, soft_touch=policy)).run(soft, seed=2)
        with pytest.raises(NoContactError), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "skip" first warns that it leaves it out
            Scope(ScopeConfig(**SOFT, soft_touch=policy)).run_sequence([soft], seed=2)


def test_a_soft_first_touch_and_a_touch_neither_arm_detects(touches):
    """The soft touch may come first (the filter scores it by its geometry, the next touch
    completes it); a hit neither arm detects is left out with a warning."""
    cfg = ScopeConfig(**SOFT)
    soft = _soft(touches[0], "poker")
    r = Scope(cfg).run_sequence([soft, touches[1]], seed=5)
    assert len(r.events) == 2 and bool(r.posterior.used)
    assert all(bool(torch.isfinite(r.estimate()[k]).all()) for k in ("poker", "tool"))
    dead = _soft(_soft(touches[2], "poker"), "tool")
    with pytest.warns(UserWarning, match=r"events\[1\].*neither arm.*left out"):
        r2 = Scope(cfg).run_sequence([touches[0], dead, touches[1]], seed=5)
    _same_result(r2, Scope(cfg).run_sequence([touches[0], touches[1]], seed=5))
    with (
        pytest.warns(UserWarning, match="left out"),
        pytest.raises(NoContactError, match="no touch of the sequence is usable"),
    ):
        Scope(cfg).run_sequence([dead, dead], seed=5)


def test_a_soft_touch_in_one_trial_of_a_batch(touches):
    """Batched trials may differ: the soft touch is scored as such in its trial only."""
    from scope_torch.events import stack_events

    cfg = ScopeConfig(**SOFT)
    seq = [stack_events([touches[0], touches[2]]), stack_events([touches[1], _soft(touches[1])])]
    r = Scope(cfg).run_sequence(seq, seed=1)
    assert r.posterior.used.tolist() == [True, True]
    roles = Scope(cfg)._touch_roles(seq)
    assert roles["full"].tolist() == [[True, True], [True, False]]
    assert roles["geo"].tolist() == [[False, False], [False, True]]

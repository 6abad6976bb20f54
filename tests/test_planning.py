"""Touch planning from the belief (scope_torch.planning.plan_touches): realisable, aimed at the
belief's tool surface, guarded strokes that cover the belief, blind to the truth."""

from __future__ import annotations

import ast
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import scope_torch as st
from scope_torch import geometry as geo
from scope_torch.planning import PlanConfig, plan_touches, posterior_spread, touch_done
from scope_torch.sim.collision import collision_report
from scope_torch.stroke import axis_angle, line_contact, stroke_contact

K = 8


@pytest.fixture(scope="module")
def setup():
    """Two rigs with the same seed (the same arms and fixed candidates) and other truths, each
    after its standard first poke, and a plan from the first one's belief."""
    cfg = st.ScopeConfig(n_os=4)
    rigs, results = [], []
    for ts in (11, 12):
        rig = st.sim.TouchRig(seed=4100, truth_seed=ts, n_candidates=K)
        ev = rig.touch(None)
        rigs.append(rig)
        results.append(st.Scope(cfg).run(ev, seed=0))
    plan = plan_touches(results[0], k=K, seed=3)
    return rigs, results, plan


def test_planned_pokes_are_realisable(setup):
    """IK reaches every commanded pose (forward kinematics), within the joint limits, and
    the whole stroke is collision-free by the simulator's own checks (its arm primitives'
    surface grid against the other arm's volumes, the table, and the holding hand's
    keep-out), with the belief mean's objects."""
    rigs, results, c = setup
    ctx = rigs[0]._ctx
    arm = ctx.arms["poker"]
    q = c.q_path.reshape(-1, 7)
    T = arm.T_world_base @ arm.robot.forward_kinematics(q)
    T_cmd = c.T_world_ee_path.reshape(-1, 4, 4)
    assert (T[:, :3, 3] - T_cmd[:, :3, 3]).norm(dim=-1).max() < 1e-6  # m
    dR = T[:, :3, :3].transpose(-1, -2) @ T_cmd[:, :3, :3]
    ang = torch.acos(((dR.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
    assert ang.max() < 1e-5  # rad (acos near 1 loses digits)
    assert bool(((q >= arm.robot.lower) & (q <= arm.robot.upper)).all())
    est = results[0].estimate()
    n = q.shape[0]
    T_w_to = c.T_world_ee_tool @ est["tool"]
    tl = geo.transform_points(T_w_to, ctx.tool_pts).expand(n, -1, -1)
    pk = geo.transform_points((T_cmd @ est["poker"])[:, None], ctx.poker_pts).reshape(n, -1, 3)
    rep = collision_report(
        ctx.geometry["tool"],
        c.q_tool.expand(n, 7),
        ctx.geometry["poker"],
        q,
        tl,
        pk,
        ctx.table_top,
        0.003,  # below the planner's 5 mm clearance: the grid test is coarser
    )
    for reason, bad in rep.items():
        assert not bool(bad.any()), reason
    # the poker (belief mean) clear of the holding hand's hardware by most of the margin
    x_te = geo.transform_points(geo.invert(c.T_world_ee_tool) @ T_cmd @ est["poker"], ctx.poker_pts)
    margin = PlanConfig().keepout_margin
    assert not bool(ctx.keepout["tool"].inside(x_te.reshape(-1, 3), shrink=-0.5 * margin).any())


def test_planned_pokes_aim_at_the_belief_tool_surface(setup):
    """The target lies on the tool surface where the belief mean places it (SDF ~ 0), and
    under the mean the stroke's first contact is that target."""
    rigs, results, c = setup
    est = results[0].estimate()
    tool, poker = rigs[0].tool, rigs[0].poker
    x_o = geo.transform_points(geo.invert(est["tool"]), c.target_ee)
    d, _ = tool.sdf(x_o.to(tool.surface_points.dtype), compute_grad=False)
    assert d.abs().max() < tool.sdf_error_bound + 1e-4
    sc = stroke_contact(
        poker, tool, c.T_world_ee_path, est["poker"], c.T_world_ee_tool, est["tool"]
    )
    assert bool(sc.hit.all())
    c_e = geo.transform_points(est["tool"], sc.contact_tool[:, None])[:, 0]
    assert (c_e - c.target_ee).norm(dim=-1).max() < PlanConfig().target_tol + 1e-3
    # a guarded stroke: the travel covers the belief, the standoff starts in free space
    assert bool((c.standoff >= PlanConfig().standoff_min - 1e-12).all())
    assert bool((c.travel > 0).all()) and bool((c.travel <= PlanConfig().travel_max + 1e-12).all())
    span = (c.T_world_ee_path[:, -1, :3, 3] - c.T_world_ee_path[:, 0, :3, 3]).norm(dim=-1)
    assert torch.allclose(span, c.standoff + c.travel, atol=1e-9)


def test_plan_reads_no_truth(setup):
    """The same result with another rig's truth and info in its events gives the same plan,
    to the bit (the planner's decisions and its float path are the same)."""
    rigs, results, c = setup
    r0 = results[0]
    other = rigs[1].restart().touch(None)
    evs = [replace(e, truth=other.truth, info=dict(other.info)) for e in r0.events]
    c2 = plan_touches(replace(r0, events=evs), k=K, seed=3)
    assert c2.part == c.part
    assert torch.equal(c2.T_world_ee_path, c.T_world_ee_path)
    assert torch.equal(c2.q_path, c.q_path)


def _long_line(c, cfg):
    """Each candidate's commanded stroke extended to the planner's long one (``standoff_max``
    before the target to ``travel_max`` past it): start, unit direction, length."""
    path = c.T_world_ee_path
    d = path[:, -1, :3, 3] - path[:, 0, :3, 3]
    d = d / d.norm(dim=-1, keepdim=True)
    A = path[:, 0].clone()
    A[:, :3, 3] -= (cfg.standoff_max - c.standoff)[:, None] * d
    return A, d, cfg.standoff_max + cfg.travel_max


def test_planned_strokes_cover_every_kept_pairs_contact(setup):
    """A guarded stroke covers the belief: under every kept pose pair of the result that the
    long line through a candidate meets (an independent search: every surface sample both
    ways, positions 1 mm apart, bisected), the first contact lies inside the commanded stroke,
    past its start (the standoff starts in free space) and before its end (the travel). The
    planner bounds the stroke by its own prediction (sample subsets) plus ``travel_margin``
    (5 mm), far more than the subsets' contact error."""
    rigs, results, c = setup
    r, cfg = results[0], PlanConfig()
    A, d, span = _long_line(c, cfg)
    n = int(round(span / 0.001)) + 1
    u = torch.linspace(0, 1, n, dtype=A.dtype)
    line = A[:, None].expand(-1, n, 4, 4).clone()
    line[..., :3, 3] = A[:, None, :3, 3] + u[None, :, None] * span * d[:, None]
    sc = stroke_contact(
        rigs[0].poker,
        rigs[0].tool,
        line[:, None],  # (K, 1, n, 4, 4) x the pairs
        r.poses["poker"].T_ee_obj[None],
        c.T_world_ee_tool,
        r.poses["tool"].T_ee_obj[None],
        substeps=1,
        n_bisect=10,
    )
    dist = -cfg.standoff_max + sc.s / (n - 1) * span  # (K, pairs) m past the target
    assert int(sc.hit.sum()) >= sc.hit.numel() // 2  # the belief mostly meets the strokes
    past_start = dist > -c.standoff[:, None]
    before_end = dist <= c.travel[:, None]
    assert bool((past_start | ~sc.hit).all()), dist[sc.hit & ~past_start]
    assert bool((before_end | ~sc.hit).all()), dist[sc.hit & ~before_end]


def _one_touch_draws(r, n, seed):
    """``n`` pose pairs of the one-touch error's scale about the estimate of ``r`` (per-axis
    normal with PlanConfig's ``filter_floor`` / ``filter_floor_poker`` standard deviations,
    clipped to the prior box): the test's own draws, not the planner's."""
    cfg = PlanConfig()
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, (t, a) in (("tool", cfg.filter_floor), ("poker", cfg.filter_floor_poker)):
        m = r.estimate_xzt()[k].double()
        x = m + torch.tensor([t, t, a], dtype=torch.float64) * torch.randn(
            n, 3, generator=g, dtype=torch.float64
        )
        half = torch.tensor(r.config.init_box[k], dtype=torch.float64)
        x = torch.maximum(torch.minimum(x, half), -half)
        out[k] = geo.se2_to_matrix(x) @ r.nominal[k].double()
    return out


def test_after_one_touch_the_pokes_meet_the_widened_belief(setup):
    """After one touch the filter's kept pairs are far narrower than their error; the planned
    strokes must meet the tool wherever the one-touch error's scale allows it to be. Under 64
    pose pairs of that scale (the test's own draws, run by stroke_contact on the commanded
    strokes: another method than the planner's line_contact on its own 48 draws), the planned
    strokes meet the tool in most of them: the planner keeps pokes that meet ``min_hit``
    (0.8) of its own draws, or the best it can realise (here ~0.6: on this rig few pokes are
    realisable), and the pokes planned from the kept pairs alone (the planner before the
    one-touch floors) met 0.30 of these same draws, so the mean over the K candidates is held
    to 0.5 (a binomial error of ~0.06 at 64 draws). And where a draw meets the long line,
    its first contact lies before the commanded travel's end for nearly all of them (the
    travel covers the widened belief's latest predicted contact plus 5 mm; a draw of ours
    beyond the planner's 48 may reach past it), unless the travel stops short of the holding
    hand's hardware (where the tool is not met the poker runs to the end)."""
    rigs, results, c = setup
    r, cfg = results[0], PlanConfig()
    assert r.posterior is None  # a one-touch belief: the filter's kept pairs
    dr = _one_touch_draws(r, 64, seed=5)
    sc = stroke_contact(
        rigs[0].poker,
        rigs[0].tool,
        c.T_world_ee_path[:, None],  # (K, 1, P, 4, 4) x the draws
        dr["poker"][None],
        c.T_world_ee_tool,
        dr["tool"][None],
    )
    share = sc.hit.double().mean(-1)  # (K,)
    assert float(share.mean()) >= 0.5, share
    A, d, span = _long_line(c, cfg)
    E = A.clone()
    E[:, :3, 3] += span * d
    lc = line_contact(
        rigs[0].poker,
        rigs[0].tool,
        A[:, None],
        E[:, None],
        dr["poker"][None],
        c.T_world_ee_tool,
        dr["tool"][None],
        step=0.002,
        n_bisect=8,
    )
    dist = -cfg.standoff_max + lc.s * span  # (K, draws) m past the target
    met = lc.hit & (lc.s > 0)
    assert int(met.sum()) > 0
    beyond = (met & (dist > c.travel[:, None])).double().mean(-1)  # (K,)
    # the travel stops short only where going on would bring the poker (the mean's) within
    # the margin of the holding hand's hardware, or the tool of the poking hand's: then, by
    # the simulator's keep-out (inflated by the margin: a superset of the planner's test),
    # within one step of the planner's provisional path (at most 11 cm / 9) past the travel
    ctx = rigs[0]._ctx
    est = r.estimate()
    step = (cfg.standoff_max + cfg.travel_max) / (cfg.path_poses - 1)
    s_ = c.travel[:, None] + torch.linspace(0, step + 1e-3, 16, dtype=torch.float64)
    T_ = c.T_world_ee_path[:, :1].expand(-1, 16, 4, 4).clone()
    T_[..., :3, 3] = (
        c.T_world_ee_path[:, :1, :3, 3] + (c.standoff[:, None] + s_)[..., None] * d[:, None]
    )
    x_te = geo.transform_points(
        (geo.invert(c.T_world_ee_tool) @ T_ @ est["poker"])[..., None, :, :], ctx.poker_pts
    )
    m = cfg.keepout_margin
    stop = ctx.keepout["tool"].inside(x_te, shrink=-m).flatten(1).any(-1)
    x_pe = geo.transform_points(
        (geo.invert(T_) @ c.T_world_ee_tool @ est["tool"])[..., None, :, :], ctx.tool_pts
    )
    stop |= ctx.keepout["poker"].inside(x_pe, shrink=-m).flatten(1).any(-1)
    assert bool(((beyond <= 0.05) | stop).all()), (beyond, stop)


def test_after_one_touch_rim_pokes_stay_in_the_tool_plane(setup):
    """After one touch the belief's errors are in-plane motions of each hand's plane (x, z,
    theta), so a poke whose line lies in the holding hand's plane, with the poking hand's
    plane parallel to it, stays in the tool's plane wherever the belief puts the tool. With
    ``plane_share = 1`` every planned poke aimed at a rim point (the target's tool normal
    within ``rim_angle`` of the plane, from the mesh's nearest sample) approaches in the
    holding hand's plane (|d . y| ~ 0: the projection is exact to rounding), and every such
    tip poke has the poking hand's y parallel to the holding hand's (the closed-form roll;
    the poker's E y is perpendicular to its axis, so the best roll reaches 1)."""
    rigs, results, _ = setup
    r, cfg = results[0], PlanConfig()
    c = plan_touches(r, k=K, seed=4, plane_share=1.0)
    tool = rigs[0].tool
    est = r.estimate()["tool"]
    y_t = c.T_world_ee_tool[:3, 1]
    x_o = geo.transform_points(geo.invert(est), c.target_ee)
    j = torch.cdist(x_o, tool.surface_points.double()).argmin(-1)
    n_o = tool.surface_normals.double()[j]
    y_o = est[:3, :3].T @ torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    rim = (n_o @ y_o).abs() <= math.sin(cfg.rim_angle) + 1e-9
    d_w = c.T_world_ee_tool[:3, :3] @ c.direction_ee.T  # (3, K)
    off_plane = (y_t @ d_w).abs()
    parallel = (c.T_world_ee_path[:, 0, :3, 1] @ y_t).abs()
    tip = torch.tensor([p == "tip" for p in c.part])
    assert bool(rim.any())  # the planner prefers rim targets (rim_share 3/4)
    assert float(off_plane[rim].max()) < 1e-6, off_plane
    assert bool((parallel[rim & tip] > 0.999).all()), parallel


def test_line_contact_matches_a_fine_stroke_search(setup):
    """stroke.line_contact (conservative advancement, 4 mm floor) against stroke_contact on
    positions ~1 mm apart, both with every surface sample both ways, on the planned strokes'
    long lines x the kept pairs: the same hits except grazing ones (the fine search's closest
    approach within 1 mm), the same stops within the bisections' brackets (1 mm / 2^10 for
    the fine search, 4 mm / 2^12 here)."""
    rigs, results, c = setup
    r, cfg = results[0], PlanConfig()
    A, d, span = _long_line(c, cfg)
    E = A.clone()
    E[:, :3, 3] += span * d
    args = (r.poses["poker"].T_ee_obj[None], c.T_world_ee_tool, r.poses["tool"].T_ee_obj[None])
    lc = line_contact(rigs[0].poker, rigs[0].tool, A[:, None], E[:, None], *args, n_bisect=12)
    n = int(round(span / 0.001)) + 1
    u = torch.linspace(0, 1, n, dtype=A.dtype)
    line = A[:, None].expand(-1, n, 4, 4).clone()
    line[..., :3, 3] = A[:, None, :3, 3] + u[None, :, None] * span * d[:, None]
    sc = stroke_contact(rigs[0].poker, rigs[0].tool, line[:, None], *args, substeps=1, n_bisect=10)
    same = lc.hit == sc.hit
    assert bool((same | (sc.distance.abs() < 1e-3)).all())
    assert int(lc.hit.sum()) > 0
    both = lc.hit & sc.hit
    ds = (lc.s * span - sc.s / (n - 1) * span)[both].abs()
    assert float(ds.max()) < 0.001 / 2**10 + 0.004 / 2**12 + 1e-9
    with pytest.raises(ValueError, match="same rotation"):
        E[:, :3, :3] = E[:, :3, :3] @ axis_angle(torch.tensor([0.0, 0.0, 0.1], dtype=E.dtype))
        line_contact(rigs[0].poker, rigs[0].tool, A[:, None], E[:, None], *args)


def test_touch_rig_executes_a_planned_candidate(setup):
    rigs, _, c = setup
    rig = rigs[0]
    ev = rig.touch(c[0])
    assert ev.info["candidate"] is None and ev.info["part"] == c.part[0]
    assert torch.allclose(ev.poker.path[0], c.T_world_ee_path[0, 0], atol=1e-9)
    assert rig.touch(1).info["candidate"] == 1  # an index keeps working on rig.candidates
    with pytest.raises(TypeError, match="one candidate"):
        rig.touch(c)
    moved = replace(c[0], T_world_ee_tool=c.T_world_ee_tool + 0.01)
    with pytest.raises(ValueError, match="another holding-hand pose"):
        rig.touch(moved)


def test_plan_touches_refuses_bad_input(setup):
    _, results, _ = setup
    with pytest.raises(ValueError, match="k must be an integer >= 1"):
        plan_touches(results[0], k=0)
    with pytest.raises(ValueError, match="at least one touch"):
        plan_touches(replace(results[0], events=[]))
    with pytest.raises(ValueError, match="standoff_min"):
        PlanConfig(standoff_min=0.06)
    with pytest.raises(ValueError, match="proposals"):
        PlanConfig(proposals=0)
    with pytest.raises(ValueError, match="shortlist <= pool"):
        PlanConfig(pool=1.5, shortlist=2.0)
    with pytest.raises(ValueError, match="PlanConfig.pool must be a number >= 1"):
        PlanConfig(pool=0.5)
    # the tip/shaft mix (PokeMix, shared with the touch rig) names the config it is part of
    with pytest.raises(ValueError, match=r"PlanConfig.shaft_offset must satisfy 0 <= low"):
        PlanConfig(shaft_offset=(0.02, 0.01))
    with pytest.raises(ValueError, match=r"PlanConfig.tip_tilt must be an angle in \[0, pi/2\)"):
        PlanConfig(tip_tilt=2.0)
    with pytest.raises(ValueError, match=r"PlanConfig.min_hit must be a number in \[0, 1\]"):
        PlanConfig(min_hit=1.5)
    with pytest.raises(ValueError, match=r"PlanConfig.filter_share must be a number in \[0, 1\]"):
        PlanConfig(filter_share=-0.1)
    with pytest.raises(ValueError, match=r"PlanConfig.filter_floor must be \(m >= 0, rad >= 0\)"):
        PlanConfig(filter_floor=(0.02,))
    with pytest.raises(ValueError, match=r"PlanConfig.filter_floor_poker must be"):
        PlanConfig(filter_floor_poker=(-0.01, 0.1))
    with pytest.raises(ValueError, match="PlanConfig.filter_draws must be an integer >= 0"):
        PlanConfig(filter_draws=-1)
    with pytest.raises(ValueError, match="filter_draws"):
        PlanConfig(filter_draws=0)  # filter_share 1.0 would weigh draws there are none of
    with pytest.raises(ValueError, match=r"PlanConfig.plane_share must be a number in \[0, 1\]"):
        PlanConfig(plane_share=2)
    with pytest.raises(ValueError, match="PlanConfig.plane_weight must be a finite number >= 0"):
        PlanConfig(plane_weight=-1.0)
    with pytest.raises(ValueError, match="filter_shortlist <= pool"):
        PlanConfig(filter_shortlist=4.0)


def test_posterior_spread_of_kept_pairs_and_the_stop_rule(setup):
    """Without chains the spread is the kept pairs' weighted sd (numpy, by hand); the stop
    rule needs a posterior (the filter's pairs are not one) and honours the budget."""
    _, results, _ = setup
    r = results[0]
    sd = posterior_spread(r)["tool"].numpy()
    x = r.poses["tool"].xzt.double().numpy()
    w = r.poses["tool"].weights.double().numpy()
    w = w / w.sum()
    m = (w[:, None] * x[:, :2]).sum(0)
    assert np.allclose(sd[:2], np.sqrt((w[:, None] * (x[:, :2] - m) ** 2).sum(0)), atol=1e-12)
    R = abs((w * np.exp(1j * x[:, 2])).sum())
    assert math.isclose(sd[2], math.sqrt(-2 * math.log(min(R, 1.0))), abs_tol=1e-9)
    assert r.posterior is None and not bool(touch_done(r, sd_trans=1.0, sd_rot=1.0))
    assert bool(touch_done(r, budget=1))


def test_planning_stroke_and_selection_never_import_sim():
    root = Path(st.__file__).parent
    for name in ("planning.py", "stroke.py", "active.py"):
        tree = ast.parse((root / name).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                mod = node.module or ""
                assert not (mod == "sim" or mod.startswith("sim.")), (name, mod)
                assert "scope_torch.sim" not in mod, (name, mod)
            elif isinstance(node, ast.Import):
                assert all("scope_torch.sim" not in a.name for a in node.names), name

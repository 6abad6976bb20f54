"""The touch rig (scope_torch.sim.TouchRig) and the stroke geometry (stroke.stroke_contact),
checked against the simulator's own ground truth, the objects' surfaces and brute force."""

from __future__ import annotations

import math

import pytest
import torch

from scope_torch import geometry as geo
from scope_torch import sim
from scope_torch.events import stack_events
from scope_torch.stroke import interpolate_path, push_direction, stroke_contact

SEED = 3


@pytest.fixture(scope="module")
def rig(one_thread):
    return sim.TouchRig(tool="wrench", poker="poker", seed=SEED)


@pytest.fixture(scope="module")
def rig_other(one_thread):
    """Same arm/candidate seed, another hidden truth, exact sensors."""
    return sim.TouchRig(seed=SEED, truth_seed=SEED + 100, noise=sim.SensorNoise.noiseless())


@pytest.fixture(scope="module")
def touches(rig):
    return [rig.touch(i) for i in range(len(rig.candidates))]


def _cand_fields(c):
    return {k: getattr(c, k) for k in sim.TouchCandidates._BATCHED}


def _gap(obj_a, T_w_a, obj_b, T_w_b):
    """Smallest signed distance of b's surface samples in a's SDF and vice versa (brute)."""
    pb = geo.transform_points(geo.invert(T_w_a) @ T_w_b, obj_b.surface_points)
    pa = geo.transform_points(geo.invert(T_w_b) @ T_w_a, obj_a.surface_points)
    return min(float(obj_a.sdf(pb)[0].min()), float(obj_b.sdf(pa)[0].min()))


# The contact normal is an SDF grid's gradient (trilinear, resolution h) at the contact: the
# gradient of the interpolant over the contact's cell, whose 8 nodes each take the distance to
# their nearest surface point, at most a cell diagonal (sqrt(3) h) plus the contact's own SDF
# value beyond the contact's distance from it. So the faces that can shape the normal lie
# within 2 sqrt(3) h + |sdf(c)| of the contact. On a face the SDF is linear and the gradient
# exact; where nodes see different faces the interpolation mixes their normals, which leaves
# the gradient in their cone up to the mixing weights' own variation: measured <= 0.13 deg on
# the hits of seeds 3 and 5 (and 10-25 deg outside the cone of the body whose normal it is
# not); 2 deg leaves a wide margin for rounding that picks other samples on another CPU.
CONE_TOL_DEG = 2.0


def _normal_cone_angle(obj, T_obj_world, c_w, n_w) -> float:
    """Angle (deg) from the unit normal ``n_w`` to the cone spanned by the outward normals of
    ``obj``'s mesh faces within ``2 sqrt(3) h + |sdf|`` of the point ``c_w`` (both world; the
    cone's nearest direction by non-negative least squares); 90 where no face is that near."""
    import numpy as np
    import trimesh
    from scipy.optimize import nnls

    c = geo.transform_points(T_obj_world, c_w[None])[0]
    n = geo.transform_vectors(T_obj_world, n_w[None])[0].numpy()
    d = float(obj.sdf(c[None].to(obj.dtype))[0][0])
    rho = 2.0 * math.sqrt(3.0) * obj.resolution + abs(d)
    tri = obj.mesh.triangles
    near = trimesh.triangles.closest_point(tri, np.repeat(c.numpy()[None], len(tri), 0))
    N = obj.mesh.face_normals[np.linalg.norm(near - c.numpy(), axis=1) <= rho]
    if len(N) == 0:
        return 90.0
    lam, _ = nnls(N.T, n)
    proj = N.T @ lam
    if np.linalg.norm(proj) == 0:
        return 90.0
    cos = float(proj @ n / (np.linalg.norm(proj) * np.linalg.norm(n)))
    return math.degrees(math.acos(min(1.0, max(-1.0, cos))))


def test_candidates_never_read_the_truth(rig, rig_other):
    assert not torch.equal(rig.truth.T_ee_obj["tool"], rig_other.truth.T_ee_obj["tool"])
    assert not torch.equal(rig.truth.T_ee_obj["poker"], rig_other.truth.T_ee_obj["poker"])
    a, b = rig.candidates, rig_other.candidates
    assert a.part == b.part
    for k, v in _cand_fields(a).items():
        assert torch.equal(v, getattr(b, k)), k
    assert torch.equal(a.T_world_ee_tool, b.T_world_ee_tool)
    for k, v in _cand_fields(rig.first).items():
        assert torch.equal(v, getattr(rig_other.first, k)), k


def test_candidates_are_realisable_and_aimed_at_the_nominal_tool(rig):
    c = rig.candidates
    K = len(c)
    P = rig.config.path_poses
    assert K == rig.config.n_candidates >= 16
    assert c.T_world_ee_path.shape == (K, P, 4, 4) and c.q_path.shape == (K, P, 7)
    assert {"tip", "shaft"} <= set(c.part)
    arm = rig._ctx.arms["poker"]
    lo, hi = arm.robot.lower.double(), arm.robot.upper.double()
    assert bool(((c.q_path > lo) & (c.q_path < hi)).all())
    # the joints realise the commanded poses (IK tolerance 1e-7; FK in float64)
    T = arm.T_world_base @ arm.robot.forward_kinematics(c.q_path.reshape(-1, 7))
    assert float((T - c.T_world_ee_path.reshape(-1, 4, 4)).abs().max()) < 1e-6
    # straight strokes along the approach: consecutive poses differ by a translation only
    d_w = geo.transform_vectors(c.T_world_ee_tool, c.direction_ee)
    step = c.T_world_ee_path[:, 1:, :3, 3] - c.T_world_ee_path[:, :-1, :3, 3]
    L = (c.standoff + c.travel) / (P - 1)
    assert torch.allclose(step, L[:, None, None] * d_w[:, None], atol=1e-12)
    assert torch.equal(c.T_world_ee_path[:, 1:, :3, :3], c.T_world_ee_path[:, :-1, :3, :3])
    # targets on the nominal tool's surface (surface samples: within the SDF grid's error),
    # approached against its outward normal
    T_nom = rig.tool.T_ee_obj_nominal
    tgt = geo.transform_points(geo.invert(T_nom), c.target_ee)
    d, g = rig.tool.sdf(tgt)
    assert float(d.abs().max()) <= rig.tool.sdf_error_bound
    n_ee = geo.transform_vectors(T_nom, g / g.norm(dim=-1, keepdim=True))
    cos = (c.direction_ee * n_ee).sum(-1)
    assert float(cos.max()) < -math.cos(rig.config.tip_tilt) + 0.1
    # shaft pokes: the rod lies across the approach; tip pokes lead with the axis
    shaft = torch.tensor([p == "shaft" for p in c.part])
    ax_dot = (c.axis_ee * c.direction_ee).sum(-1)
    assert float(ax_dot[shaft].abs().max()) < 1e-9
    assert float((ax_dot[~shaft] - 1).abs().max()) < 1e-9


def test_a_hit_touches_both_true_surfaces_and_pushes_in_the_cone(rig, touches):
    hits = [e for e in touches if not e.miss]
    assert len(hits) >= 3  # the hit rate depends on the hidden grasps (seed 3: 10 of 24)
    mu = rig.config.sim.mu
    lo, hi = rig.config.sim.force_range
    T_te = rig.T_world_ee_tool
    T_w_to = T_te @ rig.truth.T_ee_obj["tool"]
    for e in hits:
        assert torch.equal(e.truth.T_ee_obj["tool"], rig.truth.T_ee_obj["tool"])
        T_w_po = e.poker.T_world_ee @ rig.truth.T_ee_obj["poker"]
        c = e.truth.contact_point
        # on the tool: projected along the SDF gradient (bisection gap < 1 um, grid curvature)
        d_t, g_t = rig.tool.sdf(geo.transform_points(geo.invert(T_w_to), c[None]))
        assert abs(float(d_t[0])) < 2e-4
        # on the poker: a surface sample moved by at most that gap (SDF grid error bound)
        d_p, _ = rig.poker.sdf(geo.transform_points(geo.invert(T_w_po), c[None]))
        assert abs(float(d_p[0])) <= rig.poker.sdf_error_bound
        # touching but not interpenetrating where the hand stopped (brute force, all samples)
        assert _gap(rig.tool, T_w_to, rig.poker, T_w_po) > -2e-4
        # the force presses into the true tool inside the friction cone, 2-8 N (x1.5 repeats)
        f = e.truth.contact_force
        n_sdf = geo.transform_vectors(T_w_to, g_t / g_t.norm())[0]
        n = torch.tensor(e.info["contact_normal"], dtype=torch.float64)
        # inside the cone of the contact normal used (exact), pressing into the tool by its SDF
        assert float(-(f @ n) / f.norm()) >= math.cos(math.atan(mu)) - 1e-9
        assert float(f @ n_sdf) < 0
        # that normal is one body's surface normal at the contact: the tool's outward normal
        # (a poker sample met the tool) or the poker's inward one (a tool sample met the
        # poker). At an edge or corner (many hits: the wrench's 10 mm faces, the poker's tip)
        # any normal in the cone of the faces meeting there is valid, so the test is that cone
        # (from the mesh), not an angle to the SDF gradient
        a_tool = _normal_cone_angle(rig.tool, geo.invert(T_w_to), c, n)
        a_poker = _normal_cone_angle(rig.poker, geo.invert(T_w_po), c, -n)
        assert min(a_tool, a_poker) <= CONE_TOL_DEG, (a_tool, a_poker)
        F = float(f.norm()) / 1.5 ** e.info["remeasured"]
        assert lo - 1e-9 <= F <= hi + 1e-9
        assert e.poker.path.shape == (rig.config.record_poses, 4, 4)
        assert torch.equal(e.poker.path[-1], e.poker.T_world_ee)


def test_wrenches_are_the_truth_force_carried_to_each_hand(rig_other):
    e = rig_other.touch(None)
    assert not e.miss
    f, c = e.truth.contact_force, e.truth.contact_point
    for arm, sign in (("tool", 1.0), ("poker", -1.0)):
        T = getattr(e, arm).T_world_ee
        R, p = T[:3, :3], T[:3, 3]
        want = torch.cat((R.T @ (sign * f), R.T @ torch.linalg.cross(c - p, sign * f)))
        got = getattr(e, arm).wrench
        # exact sensors: only float64 rounding through the joint torques and back (J^T and its
        # inverse, condition ~1e3: ~1e-13 relative; 1e-15 measured), so 1e-9 |f| has margin
        # while a wrong frame, sign or lever arm (>= 1e-3 |f|) fails
        assert torch.allclose(got, want, rtol=0, atol=1e-9 * float(f.norm())), arm


def test_the_path_is_free_space_up_to_the_stop(rig, touches):
    T_w_to = rig.T_world_ee_tool @ rig.truth.T_ee_obj["tool"]
    for e in touches[:8]:
        for T in e.poker.path[:-1]:
            assert _gap(rig.tool, T_w_to, rig.poker, T @ rig.truth.T_ee_obj["poker"]) > -1e-6


def test_a_miss_is_reported_as_one(rig, touches, rig_other):
    misses = [(i, e) for i, e in enumerate(touches) if e.miss]
    assert misses, "seed 3 has misses among its candidates"
    for i, e in misses:
        assert e.info["miss"] and e.info["candidate"] == i
        assert torch.equal(e.truth.contact_force, torch.zeros(3, dtype=torch.float64))
        assert e.info["min_distance_m"] > 0
        # the hand went to the end of the commanded stroke, and nothing touched on the way
        end = rig.candidates.T_world_ee_path[i, -1]
        assert float((e.poker.T_world_ee - end).abs().max()) < 1e-6
    # a tool moved far away: every poke misses, the wrenches are noise only
    far = sim.RigTruth(
        {
            "poker": rig_other.truth.T_ee_obj["poker"],
            "tool": geo.make_transform(
                torch.eye(3, dtype=torch.float64),
                torch.tensor([0.0, 0.0, 0.3], dtype=torch.float64),
            ),
        },
        rig_other.truth.xzt,
        rig_other.truth.T_cal,
    )
    saved = rig_other.truth
    rig_other.truth = far
    try:
        e = rig_other.touch(0)
    finally:
        rig_other.truth = saved
    assert e.miss and e.info["miss"]
    assert float(e.tool.wrench.abs().max()) < 1e-6 and float(e.poker.wrench.abs().max()) < 1e-6


def test_determinism(rig, touches):
    again = sim.TouchRig(tool="wrench", poker="poker", seed=SEED)
    for k, v in _cand_fields(rig.candidates).items():
        assert torch.equal(v, getattr(again.candidates, k)), k
    for k in ("poker", "tool"):
        assert torch.equal(rig.truth.T_ee_obj[k], again.truth.T_ee_obj[k])
    for i in range(3):
        e = again.touch(i)
        a = touches[i]
        assert e.miss == a.miss
        for arm in ("poker", "tool"):
            assert torch.equal(getattr(e, arm).wrench, getattr(a, arm).wrench)
            assert torch.equal(getattr(e, arm).wrench_cov, getattr(a, arm).wrench_cov)
        assert torch.equal(e.poker.path, a.poker.path)
        assert torch.equal(e.truth.contact_point, a.truth.contact_point)


def test_events_stack(touches):
    batch = stack_events(touches[:4])
    assert batch.miss.shape == (4,)
    assert batch.poker.path.shape[:2] == (4, touches[0].poker.path.shape[0])
    # the info: what the four share at the top, each touch's own entries in order (not the
    # first touch's metadata for all); events with one info keep it as it is
    info = batch.info
    assert info["seed"] == touches[0].info["seed"] and "candidate" not in info
    assert [e["candidate"] for e in info["events"]] == [t.info["candidate"] for t in touches[:4]]
    for e, t in zip(info["events"], touches[:4], strict=True):
        assert {**{k: v for k, v in info.items() if k != "events"}, **e} == t.info
    same = stack_events([touches[0], touches[0]])
    assert same.info == touches[0].info and "events" not in same.info


def test_bad_input(rig):
    K = len(rig.candidates)
    with pytest.raises(IndexError, match=rf"i = {K} is out of range.*0 \.\. {K - 1}"):
        rig.touch(K)
    with pytest.raises(IndexError, match="i = -1"):
        rig.touch(-1)
    with pytest.raises(TypeError, match="i must be an integer"):
        rig.touch(1.5)
    with pytest.raises(ValueError, match="n_candidates must be an integer >= 1"):
        sim.TouchRig(n_candidates=0)
    with pytest.raises(ValueError, match=r"TouchRigConfig.shaft_fraction must be in \[0, 1\]"):
        sim.TouchRig(shaft_fraction=1.5)
    with pytest.raises(ValueError, match="seed"):
        sim.TouchRig(seed=-1)
    with pytest.raises(TypeError, match="unknown option"):
        sim.TouchRig(stroke=0.1)


def _brute_first_contact(rig, path, T_pe_po, T_te_to, ds=1e-4):
    """First stroke distance (m) at which any sample of either object reaches the other's
    surface, by dense stepping along a straight path; None for a miss."""
    T_w_to = rig.T_world_ee_tool @ T_te_to
    p0, p1 = path[0, :3, 3], path[-1, :3, 3]
    L = float((p1 - p0).norm())
    n = int(L / ds) + 1
    for k in range(n):
        T = path[0].clone()
        T[:3, 3] = p0 + (p1 - p0) * (k * ds / L)
        if _gap(rig.tool, T_w_to, rig.poker, T @ T_pe_po) <= 0:
            return k * ds
    return None


def test_stroke_contact_batched_matches_brute_force(rig):
    c = rig.candidates
    idx = torch.tensor([0, 1, 2])
    hyp_po = torch.stack((rig.poker.T_ee_obj_nominal, rig.truth.T_ee_obj["poker"]))
    hyp_to = torch.stack((rig.tool.T_ee_obj_nominal, rig.truth.T_ee_obj["tool"]))
    path = c.T_world_ee_path[idx]
    sc = stroke_contact(rig.poker, rig.tool, path[:, None], hyp_po, c.T_world_ee_tool, hyp_to)
    assert sc.hit.shape == (3, 2) and sc.contact_point.shape == (3, 2, 3)
    P = path.shape[1]
    for a in range(3):
        for h in range(2):
            one = stroke_contact(
                rig.poker, rig.tool, path[a], hyp_po[h], c.T_world_ee_tool, hyp_to[h]
            )
            assert bool(one.hit) == bool(sc.hit[a, h])
            assert torch.allclose(one.contact_point, sc.contact_point[a, h], atol=1e-12)
            L = float((path[a, -1, :3, 3] - path[a, 0, :3, 3]).norm())
            brute = _brute_first_contact(rig, path[a], hyp_po[h], hyp_to[h])
            assert (brute is not None) == bool(sc.hit[a, h])
            if brute is not None:
                # the bisection's stop is at most one brute step (0.1 mm) after the brute one
                s_m = float(sc.s[a, h]) / (P - 1) * L
                assert brute - 1e-4 <= s_m <= brute + 1e-4 + 1e-6
    # the nominal hypothesis meets the target (the candidates' definition)
    c_te = geo.transform_points(rig.tool.T_ee_obj_nominal, sc.contact_tool[:, 0])
    assert float((c_te - c.target_ee[idx]).norm(dim=-1).max()) <= rig.config.target_tol


def test_stroke_contact_fast_options_keep_every_hit_and_stop(rig):
    """The prediction path's options (``indexed_detail``, ``reverse_margin``) against the
    exhaustive search on the same strokes: every candidate under 40 pose pairs drawn from the
    prior box (many miss, many hit), in float32 as predict_touches runs it. Hits and the
    bisected stops are discrete decisions from the same gap values: equal. Contact points and
    normals come from the same samples evaluated by the fused kernel or the eager SDF: within
    float32 rounding of SDF values (1e-5 m; 1e-4 on unit normals)."""
    from scope_torch.active import _reverse_margin, _subset

    g = torch.Generator().manual_seed(4)
    box = torch.tensor([0.01, 0.01, 0.5], dtype=torch.float64)
    x = {k: (2 * torch.rand(40, 3, generator=g, dtype=torch.float64) - 1) * box for k in "pt"}
    T_po = geo.se2_to_matrix(x["p"]) @ rig.poker.T_ee_obj_nominal
    T_to = geo.se2_to_matrix(x["t"]) @ rig.tool.T_ee_obj_nominal
    c = rig.candidates
    f = torch.float32
    args = (
        rig.poker,
        rig.tool,
        c.T_world_ee_path[:, None].to(f),
        T_po[None].to(f),
        c.T_world_ee_tool.to(f),
        T_to[None].to(f),
    )
    kw = dict(
        substeps=2,
        n_bisect=6,
        poker_points=_subset(rig.poker.surface_points, 150, f),
        tool_points=_subset(rig.tool.surface_points, 300, f),
    )
    full = stroke_contact(*args, **kw)
    margin = _reverse_margin(rig.poker, rig.tool, 150)
    fast = stroke_contact(*args, **kw, indexed_detail=True, reverse_margin=margin)
    hit = full.hit
    assert 0.2 < float(hit.double().mean()) < 0.9  # both outcomes are exercised
    assert torch.equal(fast.hit, hit) and torch.equal(fast.s, full.s)
    torch.testing.assert_close(fast.T_world_ee_stop, full.T_world_ee_stop, rtol=0, atol=0)
    torch.testing.assert_close(fast.contact_point[hit], full.contact_point[hit], rtol=0, atol=1e-5)
    torch.testing.assert_close(fast.normal[hit], full.normal[hit], rtol=0, atol=1e-4)
    for bad in (-1e-3, float("nan"), True):
        with pytest.raises(ValueError, match="reverse_margin must be None or a finite number"):
            stroke_contact(*args, **kw, reverse_margin=bad)


def test_reverse_margin_bounds_the_reverse_test(rig):
    """The margin's claim: a forward gap (the tested poker samples in the tool's SDF) above it
    means no tool sample is inside the poker. Checked on 4000 placements of the poker near the
    tool (random turns, offsets up to 2 cm from a contact); among them are placements that only
    the reverse test finds in contact (forward gap > 0, reverse <= 0), so the bound is tested
    where it matters, and their forward gaps stay below the margin."""
    from scope_torch.active import _reverse_margin, _subset
    from scope_torch.sim._common import axis_angle

    g = torch.Generator().manual_seed(2)
    n = 4000
    pp = _subset(rig.poker.surface_points, 150, torch.float64)
    tp = _subset(rig.tool.surface_points, 300, torch.float64)
    # the poker's tip on a random tool surface sample, then a random turn and offset
    j = torch.randint(tp.shape[0], (n,), generator=g)
    tip = torch.as_tensor(rig.poker.surface_points, dtype=torch.float64)
    apex = tip[tip[:, 2].argmax()]
    R = axis_angle(torch.randn(n, 3, generator=g, dtype=torch.float64) * 1.2)
    off = (2 * torch.rand(n, 3, generator=g, dtype=torch.float64) - 1) * 0.02
    p = tp[j] + off - (R @ apex[:, None])[..., 0]
    T = geo.make_transform(R, p)  # poker -> tool frame
    fwd, _ = rig.tool.min_sdf(T, pp)
    rev, _ = rig.poker.min_sdf(geo.invert(T), tp)
    margin = _reverse_margin(rig.poker, rig.tool, 150)
    only_rev = (fwd > 0) & (rev <= 0)
    assert int(only_rev.sum()) > 0
    assert bool((rev[fwd > margin] > 0).all())
    assert float(fwd[only_rev].max()) < margin


def test_interpolate_path_ends_and_midpoints(rig):
    path = rig.candidates.T_world_ee_path[0]
    P = path.shape[0]
    s = torch.arange(P, dtype=torch.float64)
    assert torch.allclose(interpolate_path(path, s), path, atol=1e-12)
    mid = interpolate_path(path, torch.tensor(0.5, dtype=torch.float64))
    assert torch.allclose(mid[:3, 3], 0.5 * (path[0, :3, 3] + path[1, :3, 3]), atol=1e-12)


def test_push_direction_cone():
    g = torch.Generator().manual_seed(0)
    n = torch.nn.functional.normalize(torch.randn(200, 3, generator=g, dtype=torch.float64), dim=-1)
    d = torch.nn.functional.normalize(torch.randn(200, 3, generator=g, dtype=torch.float64), dim=-1)
    mu = 0.3
    u = push_direction(d, n, mu)
    cos_d = -(d * n).sum(-1)
    cos_u = -(u * n).sum(-1)
    inside = cos_d >= math.cos(math.atan(mu))
    assert torch.allclose(u[inside], d[inside], atol=1e-12)
    # outside: on the cone's boundary, in the plane of the push and the normal
    assert torch.allclose(cos_u[~inside], torch.full_like(cos_u[~inside], math.cos(math.atan(mu))))
    plane = torch.linalg.cross(d, n)
    assert float((u[~inside] * plane[~inside]).sum(-1).abs().max()) < 1e-12


def test_restart_replays_the_touch_stream(rig):
    a = rig.restart().touch(None)
    rig.touch(0)
    b = rig.restart().touch(None)
    assert torch.equal(a.tool.wrench, b.tool.wrench) and torch.equal(a.poker.wrench, b.poker.wrench)
    assert rig.n_touches == 1


def test_culled_collision_checks_match_brute_force(rig):
    """The rig's checks cull by bounding spheres (sim.collision): on placements that collide
    and that do not (the candidates' strokes, jittered by up to 0.6 rad / 4 cm), they give the
    answers of testing every point against every primitive (gripper.points_in_primitives)."""
    from scope_torch.sim import collision as col
    from scope_torch.sim.gripper import points_in_primitives

    ctx = rig._ctx
    g = torch.Generator().manual_seed(7)
    ga, gb = ctx.geometry["tool"], ctx.geometry["poker"]
    q = rig.candidates.q_path[:, ::5].reshape(-1, 7)
    n = q.shape[0]
    q = q + (torch.rand(n, 7, generator=g, dtype=torch.float64) * 2 - 1) * 0.6
    arm = ctx.arms["poker"].robot
    q = torch.minimum(torch.maximum(q, arm.lower.double()), arm.upper.double())
    q_a = rig.q_tool.expand(n, 7)
    T_w_to = rig.T_world_ee_tool @ rig.tool.T_ee_obj_nominal.double()
    tl = geo.transform_points(T_w_to, ctx.tool_pts).expand(n, -1, -1)
    T_w_pe = ctx.arms["poker"].T_world_base @ arm.forward_kinematics(q)
    pk = geo.transform_points(T_w_pe @ rig.poker.T_ee_obj_nominal.double(), ctx.poker_pts)
    rep = col.collision_report(ga, q_a, gb, q, tl, pk, ctx.table_top, 0.005)
    # reference: every sample of every row against every primitive
    Ta, Tb = ga.world_primitives(q_a), gb.world_primitives(q)
    Sa, Sb = ga.world_samples(Ta), gb.world_samples(Tb)
    ia, ib = geo.invert(Ta), geo.invert(Tb)
    aa = points_in_primitives(Sa, ib, gb.kind, gb.size, -0.005).any(-1)
    aa |= points_in_primitives(Sb, ia, ga.kind, ga.size, -0.005).any(-1)
    oa = points_in_primitives(tl, ib, gb.kind, gb.size, 0.0).any(-1)
    oa |= points_in_primitives(pk, ia, ga.kind, ga.size, 0.0).any(-1)
    assert torch.equal(rep["arm_arm"], aa) and torch.equal(rep["object_arm"], oa)
    assert 0 < int(aa.sum()) < n and 0 < int(oa.sum()) < n, (int(aa.sum()), int(oa.sum()))
    # the keep-out test of a rigid point set at many placements (the poker near the hand)
    ko = ctx.keepout["tool"]
    paths = rig.candidates.T_world_ee_path.reshape(-1, 4, 4)
    T = geo.invert(rig.T_world_ee_tool) @ paths @ rig.poker.T_ee_obj_nominal.double()
    T = T.clone()
    T[:, :3, 3] += (torch.rand(len(T), 3, generator=g, dtype=torch.float64) * 2 - 1) * 0.04
    pts = ctx.poker_pts[::3]
    got = col.any_placed_point_in_primitives(
        pts, T, ko.T_prim_ee, ko.kind, ko.size, -0.01, col.point_groups(pts, 0.015)
    )
    ref = ko.inside(geo.transform_points(T, pts), shrink=-0.01).any(-1)
    assert torch.equal(got, ref) and 0 < int(ref.sum()) < len(T), int(ref.sum())
    # and the world-point form, groups by default
    got = col.any_point_in_primitives(
        geo.transform_points(T, pts), ko.T_prim_ee, ko.kind, ko.size, -0.01
    )
    assert torch.equal(got, ref)

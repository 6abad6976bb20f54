"""CPFGrasp: measurement model, motion model, filter behaviour, batching, bad input."""

import math

import pytest
import torch

from scope_torch import geometry as geo
from scope_torch.cone import FrictionCone, friction_cone_edges
from scope_torch.cpf import CPFConfig, CPFGrasp, NoContactError, grasp_wrench_fit
from scope_torch.cpf_tables import SurfaceSnapper, cost_table, lockstep_tables, surface_tables
from scope_torch.events import ArmMeasurement
from scope_torch.objects import load_object

D = torch.float64
ATI = torch.tensor([0.05, 0.05, 0.05, 0.002, 0.002, 0.002], dtype=D) ** 2


@pytest.fixture(scope="module")
def hex_key():
    return load_object("hex_key")


def make_measurement(
    obj, k, T_ee_obj=None, force=5.0, tangential=(0.3, 0.1), var=ATI, T_world_ee=None
):
    """An exact wrench of a push at surface sample k (object frame) inside the cone."""
    T_ee_obj = torch.eye(4, dtype=D) if T_ee_obj is None else T_ee_obj
    r_o, n_o = obj.surface_points[k], obj.surface_normals[k]
    R_c = geo.rotation_from_z(n_o)
    f_c = torch.tensor([tangential[0], tangential[1], -1.0], dtype=D)
    f_c = force * f_c / f_c.norm()
    f_e = T_ee_obj[:3, :3] @ (R_c @ f_c)
    r_e = T_ee_obj[:3, :3] @ r_o + T_ee_obj[:3, 3]
    w = torch.cat((f_e, torch.linalg.cross(r_e, f_e)))
    T_we = (
        geo.make_transform(
            geo.rot_y(torch.tensor(0.4, dtype=D)), torch.tensor([0.5, 0.1, 0.4], dtype=D)
        )
        if T_world_ee is None
        else T_world_ee
    )
    return (
        ArmMeasurement(
            T_world_ee=T_we,
            wrench=w,
            wrench_cov=torch.diag(var),
            object=obj,
            gripper_width=obj.grasp_width,
        ),
        r_e,
        f_e,
    )


def test_true_contact_has_zero_cost_and_far_point_large(hex_key):
    k = 200
    m, r_e, f_e = make_measurement(hex_key, k)
    edges = friction_cone_edges(0.8, 8, dtype=D)
    R = geo.rotation_from_z(hex_key.surface_normals)
    weight = 1.0 / ATI
    _, f_c, cost = grasp_wrench_fit(R, hex_key.surface_points, m.wrench, weight, edges)
    assert cost[k] < 1e-12
    assert torch.allclose(R[k] @ f_c[k], f_e, atol=1e-9)
    # a point contact's wrench fixes the force's line of action; points off it cannot explain it
    fhat = f_e / f_e.norm()
    off_line = torch.linalg.cross(
        hex_key.surface_points - r_e, fhat.expand_as(r_e.expand(hex_key.surface_points.shape))
    ).norm(dim=-1)
    far = off_line > 0.01
    assert float(cost[far].min()) > 100.0  # far worse than the noise explains


def test_snapper_matches_brute_force(hex_key):
    pts = hex_key.surface_points
    snap = SurfaceSnapper(pts)
    gen = torch.Generator().manual_seed(0)
    base = pts[torch.randint(0, pts.shape[0], (5000,), generator=gen)]
    x = base + (2 * torch.rand(5000, 3, dtype=D, generator=gen) - 1) * 0.005
    got = snap.snap(x)
    d_got = (pts[got] - x).norm(dim=-1)
    d_best = torch.cdist(x, pts).min(-1).values
    assert float((d_got - d_best).max()) < 1e-3
    assert float((d_got <= d_best + 1e-12).to(D).mean()) > 0.97


def test_filter_concentrates_on_true_contact(hex_key):
    errs = []
    for k in (150, 420, 780):
        m, r_e, _ = make_measurement(hex_key, k)
        bel = CPFGrasp(CPFConfig()).run(m, generator=torch.Generator().manual_seed(k))
        assert bel.points_world.shape == (40, 3)
        assert torch.allclose(bel.weights.sum(-1), torch.tensor(1.0, dtype=D))
        r_w = geo.transform_points(m.T_world_ee, r_e[None])[0]
        errs.append(float((bel.mean_point() - r_w).norm()))
    assert max(errs) < 0.004, errs


def test_batched_hypotheses_equal_one_at_a_time(hex_key):
    m, _, _ = make_measurement(hex_key, 400)
    cpf = CPFGrasp(CPFConfig(n_particles=16, n_steps=5))
    T = geo.se2_to_matrix(
        torch.tensor([[0.0, 0.0, 0.0], [0.01, -0.005, 0.2], [0.0, 0.01, -0.3]], dtype=D)
    )
    draws = cpf.draw((3,), torch.Generator().manual_seed(5))
    batched = cpf.run(m, T_ee_obj=T, draws=draws)
    for i in range(3):
        single = cpf.run(m, T_ee_obj=T[i : i + 1], draws=draws.select(slice(i, i + 1)))
        assert torch.equal(single.indices[0], batched.indices[i])
        assert torch.allclose(single.costs[0], batched.costs[i], rtol=1e-12, atol=0)


def test_batch_of_trials_with_hypotheses(hex_key):
    m1, _, _ = make_measurement(hex_key, 300)
    m2, _, _ = make_measurement(hex_key, 650)
    mb = ArmMeasurement(
        torch.stack([m1.T_world_ee, m2.T_world_ee]),
        torch.stack([m1.wrench, m2.wrench]),
        torch.stack([m1.wrench_cov, m2.wrench_cov]),
        hex_key,
        hex_key.grasp_width,
    )
    T = torch.eye(4, dtype=D).expand(2, 5, 4, 4)
    bel = CPFGrasp(CPFConfig(n_particles=8, n_steps=3)).run(
        mb, T_ee_obj=T, generator=torch.Generator().manual_seed(0)
    )
    assert bel.points_world.shape == (2, 5, 8, 3)
    assert bel.forces_world.shape == (2, 5, 8, 3)
    with pytest.raises(ValueError, match=r"\(\*B, \*H, 4, 4\)"):
        CPFGrasp().run(mb, T_ee_obj=torch.eye(4, dtype=D).expand(3, 4, 4))


def test_forces_are_consistent_across_frames(hex_key):
    m, _, f_e = make_measurement(hex_key, 700)
    bel = CPFGrasp().run(m, generator=torch.Generator().manual_seed(2))
    R_we = m.T_world_ee[:3, :3]
    assert torch.allclose(bel.forces_world, bel.forces_ee @ R_we.T, atol=1e-12)
    best = bel.log_weights.argmax()
    assert float((bel.forces_ee[best] - f_e).norm()) < 0.2  # N


def test_contact_region_restricts_particles():
    poker = load_object("poker")
    tab = surface_tables(poker, True)
    assert tab["points"].shape[0] == int(poker.contact_region.sum())
    k = int(torch.nonzero(poker.contact_region)[0])
    m, _, _ = make_measurement(poker, k)
    bel = CPFGrasp(CPFConfig(n_steps=3)).run(m, generator=torch.Generator().manual_seed(0))
    assert bool(poker.contact_region[bel.indices].all())


def test_bad_inputs(hex_key):
    m, _, _ = make_measurement(hex_key, 100)
    W = hex_key.grasp_width
    with pytest.raises(ValueError, match="NaN"):
        ArmMeasurement(m.T_world_ee, torch.full((6,), math.nan, dtype=D), m.wrench_cov, hex_key, W)
    with pytest.raises(ValueError, match="singular|positive definite"):
        ArmMeasurement(
            m.T_world_ee,
            m.wrench,
            torch.diag(ATI * torch.tensor([1, 1, 1, 1, 1, 0.0], dtype=D)),
            hex_key,
            W,
        )
    asym = torch.diag(ATI).clone()
    asym[0, 1] = 1e-4
    with pytest.raises(ValueError, match="symmetric"):
        ArmMeasurement(m.T_world_ee, m.wrench, asym, hex_key, W)
    with pytest.raises(ValueError, match=r"wrench must have shape"):
        ArmMeasurement(m.T_world_ee, m.wrench[:5], m.wrench_cov, hex_key, W)
    zero = ArmMeasurement(m.T_world_ee, torch.zeros(6, dtype=D), m.wrench_cov, hex_key, W)
    with pytest.raises(NoContactError, match="no contact"):
        CPFGrasp().run(zero)
    with pytest.raises(TypeError, match="ArmMeasurement"):
        CPFGrasp().run(m.wrench)
    with pytest.raises(ValueError, match="n_particles"):
        CPFConfig(n_particles=0)


def test_measurement_refuses_a_non_rigid_hand_pose(hex_key):
    m, _, _ = make_measurement(hex_key, 100)
    W = hex_key.grasp_width
    bad = m.T_world_ee.clone()
    bad[:3, :3] *= 1.1  # a scaled rotation block: not a pose
    with pytest.raises(ValueError, match="T_world_ee is not a rigid transform"):
        ArmMeasurement(bad, m.wrench, m.wrench_cov, hex_key, W)


# ------------------------------------------------------------------ cost tables and lock-step
def _hypotheses(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    xzt = (2 * torch.rand(n, 3, generator=g, dtype=D) - 1) * torch.tensor(
        [0.01, 0.01, 0.3], dtype=D
    )
    return geo.se2_to_matrix(xzt)


@pytest.mark.parametrize("init", ["uniform", "scored"])
def test_cost_table_mode_equals_per_particle_mode(hex_key, init):
    """The table only changes how costs are computed: same particles, same outputs."""
    m, _, _ = make_measurement(hex_key, 300, var=ATI * 4)
    T = _hypotheses(6)
    out = {}
    for mode in ("table", "particles"):
        cfg = CPFConfig(n_particles=30, n_steps=8, evaluate=mode, init=init)
        out[mode] = CPFGrasp(cfg).run(m, T_ee_obj=T, generator=torch.Generator().manual_seed(3))
    a, b = out["table"], out["particles"]
    assert torch.equal(a.indices, b.indices)
    torch.testing.assert_close(a.costs, b.costs, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(a.log_weights, b.log_weights, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(a.forces_world, b.forces_world, rtol=1e-12, atol=1e-12)


def test_cost_table_matches_the_exact_fit_for_every_sample(hex_key):
    """cost_table (object-frame Gram form) against cone_nnls_from_frame, sample by sample,
    with a diagonal and with a full (correlated) noise covariance."""
    tab = lockstep_tables([hex_key], False)
    pts, frames = tab["points"], tab["frames"]
    T = _hypotheses(4, seed=1)
    m, _, _ = make_measurement(hex_key, 120)
    edges = FrictionCone(0.8, 8, dtype=D)  # as CPFGrasp passes it (the fused table needs it)
    A = torch.randn(6, 6, dtype=D, generator=torch.Generator().manual_seed(0))
    full = torch.diag(1.0 / ATI) + 0.2 * (A @ A.T) * (1.0 / ATI).sqrt().outer((1.0 / ATI).sqrt())
    full = 0.5 * (full + full.T)
    for weight in (1.0 / ATI, full):
        wt = weight.expand(4, 1, *weight.shape)
        table = cost_table(tab, T[:, None], m.wrench.expand(4, 1, 6), wt, edges, 1)
        R = T[:, None, :3, :3] @ frames
        r = (T[:, None, :3, :3] @ pts[..., None])[..., 0] + T[:, None, :3, 3]
        _, _, ref = grasp_wrench_fit(R, r, m.wrench, weight, edges)
        torch.testing.assert_close(table, ref, rtol=1e-9, atol=1e-9)


def test_best_costs_is_the_exact_fit_minimised_over_the_region(hex_key):
    """CPFGrasp.best_costs against grasp_wrench_fit at every region sample (the exact
    per-contact QP), minimised by hand; and at the true contact it finds a near-zero cost."""
    m, _, _ = make_measurement(hex_key, 120)
    cpf = CPFGrasp(CPFConfig(mu=0.8))
    T = _hypotheses(4, seed=1)
    got = cpf.best_costs(m, T)  # (4,)
    tab = lockstep_tables([hex_key], CPFConfig().use_contact_region)
    pts, frames = tab["points"], tab["frames"]
    R = T[:, None, :3, :3] @ frames
    r = (T[:, None, :3, :3] @ pts[..., None])[..., 0] + T[:, None, :3, 3]
    edges = friction_cone_edges(0.8, 8, dtype=D)
    _, _, ref = grasp_wrench_fit(R, r, m.wrench, 1.0 / torch.diagonal(m.wrench_cov), edges)
    torch.testing.assert_close(got, ref.amin(-1), rtol=1e-9, atol=1e-9)
    at_truth = cpf.best_costs(m, torch.eye(4, dtype=D)[None])  # the measurement's own grasp
    assert float(at_truth[0]) < 1e-6 * float(got.max()) + 1e-9
    with pytest.raises(ValueError, match="T_ee_obj must have shape"):
        cpf.best_costs(m, torch.eye(3, dtype=D))


def test_run_many_equals_runs_one_after_another(hex_key):
    poker = load_object("poker")
    m1, _, _ = make_measurement(hex_key, 300)
    m2, _, _ = make_measurement(poker, int(torch.nonzero(poker.contact_region)[5]))
    T = _hypotheses(5, seed=2)
    cpf = CPFGrasp(CPFConfig(n_particles=16, n_steps=6, mu=0.4))
    g = torch.Generator().manual_seed(9)
    seq = [cpf.run(m1, T_ee_obj=T, generator=g), cpf.run(m2, T_ee_obj=T, generator=g)]
    both = cpf.run_many([m1, m2], T_ee_obj=[T, T], generator=torch.Generator().manual_seed(9))
    for a, b in zip(seq, both, strict=True):
        assert torch.equal(a.indices, b.indices)
        torch.testing.assert_close(a.costs, b.costs, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(a.points_world, b.points_world)


def test_multi_snapper_equals_each_objects_snapper(hex_key):
    poker = load_object("poker")
    tab = lockstep_tables([hex_key, poker], True)
    g = torch.Generator().manual_seed(4)
    x = torch.stack(
        [
            tab["points"][s : s + n][torch.randint(n, (7, 50), generator=g)]
            + 0.006 * torch.randn(7, 50, 3, generator=g, dtype=D)
            for s, n in zip(tab["starts"], tab["sizes"], strict=True)
        ],
        1,
    )  # (7, 2, 50, 3): object axis before the particle axis
    got = tab["snapper"].snap(x)
    for o, (obj, st) in enumerate(zip((hex_key, poker), tab["starts"], strict=True)):
        own = surface_tables(obj, True)["snapper"].snap(x[:, o])
        assert torch.equal(got[:, o], own + st)
    got32 = tab["snapper"].snap(x.float())
    assert (got32 == got).float().mean() > 0.99  # float32 queries: ties may flip


def test_bad_evaluate_mode():
    with pytest.raises(ValueError, match="evaluate"):
        CPFConfig(evaluate="fast")


def test_run_many_bad_input(hex_key):
    m, _, _ = make_measurement(hex_key, 300)
    cpf = CPFGrasp(CPFConfig(n_particles=8, n_steps=2))
    assert cpf.run_many([]) == []
    with pytest.raises(ValueError, match="one obj, T_ee_obj and draws entry"):
        cpf.run_many([m, m], T_ee_obj=[None])
    with pytest.raises(TypeError, match="ArmMeasurement"):
        cpf.run_many([m, "wrench"])
    # different hypothesis batches are filtered one after the other (same results as run)
    T = _hypotheses(3)
    a, b = cpf.run_many([m, m], T_ee_obj=[T, T[:2]], generator=torch.Generator().manual_seed(1))
    g = torch.Generator().manual_seed(1)
    a1, b1 = cpf.run(m, T_ee_obj=T, generator=g), cpf.run(m, T_ee_obj=T[:2], generator=g)
    assert torch.equal(a.indices, a1.indices) and torch.equal(b.indices, b1.indices)

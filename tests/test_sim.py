"""Physical invariants of the simulated rig (scope_torch.sim), not snapshots."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from scipy import stats

from scope_torch import geometry as geo
from scope_torch import sim
from scope_torch.events import check_covariance
from scope_torch.grasp import finger_penetration, grasp_valid
from scope_torch.io.npz import load_events, load_poke_events, save_events, save_poke_events
from scope_torch.sim._common import load_rig_cached, rig_arms
from scope_torch.sim.approach import ContactPlan, first_clear
from scope_torch.sim.measure import wrench_map

N_EVENTS = 10
N_POKE = 6
# two-sided chi-square bounds at this total false-alarm probability over all axes tested
ALPHA = 1e-6


@pytest.fixture(scope="module")
def arms():
    return rig_arms(load_rig_cached())


@pytest.fixture(scope="module")
def clean():
    return sim.sample_dual_arm_events(N_EVENTS, seed=11, noise=sim.SensorNoise.noiseless())


@pytest.fixture(scope="module")
def noisy():
    return sim.sample_dual_arm_events(N_EVENTS, seed=12)


@pytest.fixture(scope="module")
def poke_clean():
    return sim.sample_poke_events(N_POKE, seed=21, noise=sim.SensorNoise.noiseless())


@pytest.fixture(scope="module")
def poke_noisy():
    return sim.sample_poke_events(N_POKE, seed=22)


def _wrench_about_origin(T_world_ee, point_w, force_w):
    """[f; m] of a point force in the hand frame, about the hand origin (written out)."""
    R = T_world_ee[..., :3, :3]
    r = point_w - T_world_ee[..., :3, 3]
    f = (R.transpose(-1, -2) @ force_w[..., None])[..., 0]
    m = (R.transpose(-1, -2) @ torch.linalg.cross(r, force_w)[..., None])[..., 0]
    return torch.cat((f, m), -1)


def _chi2_bounds(dof: int, n_tests: int) -> tuple[float, float]:
    a = ALPHA / n_tests
    return stats.chi2.ppf(a / 2, dof) / dof, stats.chi2.ppf(1 - a / 2, dof) / dof


# ---------------------------------------------------------------------------------------------
# geometry of the contact
# ---------------------------------------------------------------------------------------------
def test_contact_lies_on_both_surfaces(clean, noisy):
    for ev in (clean, noisy):
        for arm in ("tool", "poker"):
            m = getattr(ev, arm)
            T_w_obj = m.T_world_ee @ ev.truth.T_ee_obj[arm]
            c = geo.transform_points(geo.invert(T_w_obj), ev.truth.contact_point[:, None])[:, 0]
            d, _ = m.object.sdf(c)
            assert float(d.abs().max()) < 1e-3, arm


def test_poke_contact_on_both_surfaces(poke_clean):
    ev = poke_clean
    m = ev.measurement
    T_w_obj = m.T_world_ee @ ev.truth.T_ee_obj
    c_obj = geo.transform_points(geo.invert(T_w_obj), ev.truth.contact_point[:, None])[:, 0]
    torch.testing.assert_close(c_obj, ev.truth.contact_point_obj, atol=1e-9, rtol=0)
    d, _ = m.object.sdf(c_obj)
    assert float(d.abs().max()) < 1e-3
    poker = sim._common.resolve_object("poker", "poker")
    # the fixed poker's E frame is 0.025 m above the sensor frame
    T_w_pe = ev.T_world_sensor @ geo.make_transform(
        torch.eye(3, dtype=torch.float64), torch.tensor([0.0, 0.0, 0.025], dtype=torch.float64)
    )
    c_p = geo.transform_points(geo.invert(T_w_pe), ev.truth.contact_point[:, None])[:, 0]
    d, _ = poker.sdf(c_p)
    assert float(d.abs().max()) < 1e-3


def test_no_overlap_between_objects(noisy):
    ev = noisy
    T_wt = ev.tool.T_world_ee @ ev.truth.T_ee_obj["tool"]
    T_wp = ev.poker.T_world_ee @ ev.truth.T_ee_obj["poker"]
    tool, poker = ev.tool.object, ev.poker.object
    p_w = geo.transform_points(T_wp, poker.surface_points)
    d, _ = tool.sdf(geo.transform_points(geo.invert(T_wt), p_w))
    assert float(d.min()) >= -5e-4 - 1e-12
    t_w = geo.transform_points(T_wt, tool.surface_points)
    d, _ = poker.sdf(geo.transform_points(geo.invert(T_wp), t_w))
    assert float(d.min()) >= -5e-4 - 1e-12


def test_grasps_valid_and_fingers_clear(clean, noisy, arms):
    for ev in (clean, noisy):
        for arm in ("tool", "poker"):
            m = getattr(ev, arm)
            T = ev.truth.T_ee_obj[arm]
            assert bool(grasp_valid(m.object, T, m.gripper_width).all()), arm
        m = ev.tool
        pads = arms["tool"].robot.finger_pad_points(m.object.grasp_width).reshape(-1, 3)
        pen = finger_penetration(m.object, ev.truth.T_ee_obj["tool"], pads)
        assert float(pen.max()) <= 2e-4
        # in-hand poses within the paper's spread
        xzt = geo.matrix_to_se2(ev.truth.T_ee_obj["tool"] @ geo.invert(m.object.T_ee_obj_nominal))
        assert float(xzt[:, :2].abs().max()) <= 0.03 + 1e-9
        assert float(xzt[:, 2].abs().max()) <= math.radians(45) + 1e-9


def test_force_inside_friction_cone_and_range(clean):
    ev = clean
    f = ev.truth.contact_force
    mag = f.norm(dim=-1)
    assert float(mag.min()) >= 2.0 - 1e-9 and float(mag.max()) <= 8.0 + 1e-9
    T_wt = ev.tool.T_world_ee @ ev.truth.T_ee_obj["tool"]
    idx = torch.tensor([e["tool_point_index"] for e in ev.info["events"]])
    n_w = (T_wt[:, :3, :3] @ ev.tool.object.surface_normals[idx][..., None])[..., 0]
    normal = -(f * n_w).sum(-1)  # pushing into the tool
    tangential = (f + normal[:, None] * n_w).norm(dim=-1)
    assert bool((normal > 0).all())
    assert bool((tangential <= 0.3 * normal + 1e-9).all())


# ---------------------------------------------------------------------------------------------
# wrenches, torques, kinematics (noiseless)
# ---------------------------------------------------------------------------------------------
def test_noiseless_wrenches_are_the_contact_force(clean):
    ev = clean
    c, f = ev.truth.contact_point, ev.truth.contact_force
    w_tool = _wrench_about_origin(ev.tool.T_world_ee, c, f)
    w_poker = _wrench_about_origin(ev.poker.T_world_ee, c, -f)
    torch.testing.assert_close(ev.tool.wrench, w_tool, atol=1e-9, rtol=0)
    torch.testing.assert_close(ev.poker.wrench, w_poker, atol=1e-9, rtol=0)
    # equal and opposite in the world frame
    torch.testing.assert_close(
        ev.tool.force_world + ev.poker.force_world, torch.zeros_like(f), atol=1e-9, rtol=0
    )


def test_noiseless_joint_torques_and_kinematics(clean, arms):
    ev = clean
    for arm in ("tool", "poker"):
        m = getattr(ev, arm)
        robot = arms[arm].robot
        T_wb = arms[arm].T_world_base
        torch.testing.assert_close(
            T_wb @ robot.forward_kinematics(m.q), m.T_world_ee, atol=1e-9, rtol=0
        )
        assert bool(((m.q >= robot.lower) & (m.q <= robot.upper)).all())
        # tau_ext = J^T w_base, with the wrench rotated into the base frame
        J = robot.jacobian(m.q)
        R = robot.forward_kinematics(m.q)[..., :3, :3]
        w_base = torch.cat(
            ((R @ m.wrench[..., :3, None])[..., 0], (R @ m.wrench[..., 3:, None])[..., 0]), -1
        )
        tau = (J.transpose(-1, -2) @ w_base[..., None])[..., 0]
        torch.testing.assert_close(m.tau_ext, tau, atol=1e-9, rtol=0)


def test_noiseless_covariance_is_the_floor(clean):
    noise = sim.SensorNoise.noiseless()
    for arm in ("tool", "poker"):
        cov = getattr(clean, arm).wrench_cov
        check_covariance(cov)
        torch.testing.assert_close(
            cov.diagonal(dim1=-2, dim2=-1),
            noise.floor_var.expand(N_EVENTS, 6),
            atol=1e-12,
            rtol=1e-6,
        )


def test_poke_noiseless_wrench(poke_clean):
    ev = poke_clean
    m = ev.measurement
    w = _wrench_about_origin(m.T_world_ee, ev.truth.contact_point, ev.truth.contact_force)
    torch.testing.assert_close(m.wrench, w, atol=1e-9, rtol=0)
    torch.testing.assert_close(
        m.T_world_ee @ ev.truth.T_ee_obj,
        m.T_world_ee @ m.object.T_ee_obj_nominal.expand(N_POKE, 4, 4),
    )
    check_covariance(m.wrench_cov)


# ---------------------------------------------------------------------------------------------
# noise calibration (chi-square bounds)
# ---------------------------------------------------------------------------------------------
def test_ati_sigma_matches_configured_noise(noisy):
    """Per-axis variance fitted on the steady window vs the exact variance in E: the sensor's
    white noise (diag in its frame) carried through the wrench adjoint."""
    noise = sim.SensorNoise()
    m = noisy.poker
    win = sim.WindowConfig()
    dof = win.n_steady - 1
    lo, hi = _chi2_bounds(dof, N_EVENTS * 6)
    var_s = noise.ft_std**2
    for i in range(N_EVENTS):
        A = geo.wrench_adjoint(m.series["T_ee_sensor"][i])
        expect = (A @ torch.diag(var_s) @ A.T).diagonal()
        ratio = (m.wrench_cov[i].diagonal() - noise.floor_var) / expect
        assert bool(((ratio > lo) & (ratio < hi)).all()), ratio


def test_franka_sigma_matches_configured_noise(noisy, arms):
    noise = sim.SensorNoise()
    m = noisy.tool
    win = sim.WindowConfig()
    lo, hi = _chi2_bounds(win.n_steady - 1, N_EVENTS * 6)
    sig2 = torch.tensor(noise.joint_torque_std, dtype=torch.float64) ** 2
    stds = []
    for i in range(N_EVENTS):
        P = wrench_map(arms["tool"], m.q[i])
        expect = (P @ torch.diag(sig2) @ P.T).diagonal()
        stds.append(expect.sqrt())
        ratio = (m.wrench_cov[i].diagonal() - noise.floor_var) / expect
        assert bool(((ratio > lo) & (ratio < hi)).all()), ratio
    # "of order 0.5 N and 0.05 N m" (see SensorNoise): a factor-3 band around it
    med = torch.stack(stds).median(0).values
    assert bool(((med[:3] > 0.5 / 3) & (med[:3] < 0.5 * 3)).all()), med
    assert bool(((med[3:] > 0.05 / 3) & (med[3:] < 0.05 * 3)).all()), med


def test_measured_wrench_within_a_few_sigma(noisy):
    ev = noisy
    c, f = ev.truth.contact_point, ev.truth.contact_force
    for arm, w_true in (
        ("tool", _wrench_about_origin(ev.tool.T_world_ee, c, f)),
        ("poker", _wrench_about_origin(ev.poker.T_world_ee, c, -f)),
    ):
        m = getattr(ev, arm)
        sigma = m.wrench_cov.diagonal(dim1=-2, dim2=-1).sqrt()
        z = (m.wrench - w_true) / sigma
        assert float(z.abs().max()) < 4.0, (arm, z)


def test_single_sample_reduction_is_noisier_but_consistent():
    ev = sim.sample_dual_arm_events(4, seed=31, reduce="sample", n_steady=400)
    c, f = ev.truth.contact_point, ev.truth.contact_force
    w_true = _wrench_about_origin(ev.tool.T_world_ee, c, f)
    sigma = ev.tool.wrench_cov.diagonal(dim1=-2, dim2=-1).sqrt()
    assert float(((ev.tool.wrench - w_true) / sigma).abs().max()) < 6.0
    idx = ev.tool.series["sample_index"]
    a, b = sim.WindowConfig(n_steady=400).contact
    assert bool(((idx >= a) & (idx < b)).all())


def test_poke_full_covariance(poke_noisy):
    ev = poke_noisy
    m = ev.measurement
    noise = sim.SensorNoise()
    check_covariance(m.wrench_cov)
    off = m.wrench_cov - torch.diag_embed(m.wrench_cov.diagonal(dim1=-2, dim2=-1))
    assert float(off.abs().max()) > 0  # the sensor is far from E: correlated in E
    # the sensor-frame variances fitted on the raw signal are chi-square consistent
    lo, hi = _chi2_bounds(sim.WindowConfig().n_steady - 1, N_POKE * 6)
    for i in range(N_POKE):
        A = geo.wrench_adjoint(m.series["T_ee_sensor"][i])
        var_s = torch.linalg.solve(
            A, torch.linalg.solve(A, m.wrench_cov[i] - torch.diag(noise.floor_var)).T
        ).diagonal()
        ratio = var_s / noise.ft_std**2
        assert bool(((ratio > lo) & (ratio < hi)).all()), ratio
    w = _wrench_about_origin(m.T_world_ee, ev.truth.contact_point, ev.truth.contact_force)
    # Mahalanobis distance of the window mean is far below that of one sample
    d = m.wrench - w
    md = (d[..., None, :] @ torch.linalg.solve(m.wrench_cov, d[..., None]))[..., 0, 0]
    assert float(md.max()) < stats.chi2.ppf(1 - 1e-6, 6)


# ---------------------------------------------------------------------------------------------
# determinism, batching, files
# ---------------------------------------------------------------------------------------------
def test_determinism_and_seed_sensitivity(noisy):
    a = sim.sample_dual_arm_event(seed=12)
    b = sim.sample_dual_arm_event(seed=12)
    c = sim.sample_dual_arm_event(seed=13)
    for arm in ("tool", "poker"):
        assert torch.equal(getattr(a, arm).wrench, getattr(b, arm).wrench)
        assert torch.equal(getattr(a, arm).T_world_ee, getattr(b, arm).T_world_ee)
        assert not torch.equal(getattr(a, arm).wrench, getattr(c, arm).wrench)
    assert torch.equal(a.truth.contact_point, b.truth.contact_point)
    # event 0 of a batch is the single event of the same seed
    torch.testing.assert_close(a.tool.wrench, noisy.tool.wrench[0], atol=1e-12, rtol=0)
    torch.testing.assert_close(a.truth.contact_point, noisy.truth.contact_point[0])
    p1 = sim.sample_poke_event(seed=5)
    p2 = sim.sample_poke_event(seed=5)
    assert torch.equal(p1.measurement.wrench, p2.measurement.wrench)


def test_global_rng_untouched():
    torch.manual_seed(0)
    state = torch.get_rng_state()
    sim.sample_dual_arm_event(seed=1)
    assert torch.equal(state, torch.get_rng_state())


def test_batch_shapes_and_series(noisy):
    ev = noisy
    assert len(ev) == N_EVENTS
    win = sim.WindowConfig()
    assert ev.tool.series["wrench"].shape == (N_EVENTS, win.length, 6)
    assert ev.tool.series["tau"].shape == (N_EVENTS, win.length, 7)
    assert ev.poker.series["wrench_sensor"].shape == (N_EVENTS, win.length, 6)
    st = ev.info["stats"]
    assert 0 < st["grasp_acceptance_tool"] <= 1 and 0 < st["ik_success_poker"] <= 1
    # the event wrench is the bias-corrected window mean of the recorded series
    a, b = win.contact
    s, e = win.steady
    w = ev.tool.series["wrench"]
    expect = w[:, a:b].mean(1) - w[:, s:e].mean(1)
    torch.testing.assert_close(ev.tool.wrench, expect, atol=1e-12, rtol=0)


def test_save_load_round_trip(noisy, poke_noisy, tmp_path):
    path = tmp_path / "events.npz"
    save_events(path, noisy)
    back = load_events(path, objects={"tool": noisy.tool.object, "poker": noisy.poker.object})
    for arm in ("tool", "poker"):
        a, b = getattr(noisy, arm), getattr(back, arm)
        for f in ("T_world_ee", "wrench", "wrench_cov", "gripper_width", "q", "tau_ext"):
            assert torch.equal(getattr(a, f), getattr(b, f)), f
        assert torch.equal(a.series["wrench"], b.series["wrench"])
    for k in ("tool", "poker"):
        assert torch.equal(noisy.truth.T_ee_obj[k], back.truth.T_ee_obj[k])
    assert torch.equal(noisy.truth.contact_force, back.truth.contact_force)
    assert back.info["stats"] == noisy.info["stats"]
    # by name (objects reloaded from objects/)
    back2 = load_events(path)
    assert back2.tool.object.name == "wrench"
    p = tmp_path / "poke.npz"
    save_poke_events(p, poke_noisy)
    pb = load_poke_events(p)
    assert torch.equal(pb.measurement.wrench, poke_noisy.measurement.wrench)
    assert torch.equal(pb.truth.contact_point_obj, poke_noisy.truth.contact_point_obj)
    assert torch.equal(pb.T_world_sensor, poke_noisy.T_world_sensor)
    assert pb[0].measurement.wrench.shape == (6,)


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------
def test_unknown_object():
    with pytest.raises(ValueError, match="unknown object"):
        sim.sample_dual_arm_event(tool="no_such_tool")


def test_non_watertight_mesh(tmp_path):
    mesh = trimesh.creation.box((0.05, 0.01, 0.02))
    mesh.faces = mesh.faces[:-2]  # open a hole
    path = tmp_path / "broken.obj"
    mesh.export(path)
    with pytest.raises(ValueError, match="watertight"):
        sim.sample_dual_arm_event(tool=str(path))


def test_object_too_large_for_the_gripper(tmp_path):
    path = tmp_path / "cube.stl"
    trimesh.creation.box((0.1, 0.1, 0.1)).export(path)
    with pytest.raises(ValueError, match="too thick"):
        sim.sample_dual_arm_event(tool=str(path))
    with pytest.raises(ValueError, match="too thick"):
        sim.sample_poke_event(obj=str(path))


def test_unplaceable_contact_raises_after_bounded_tries():
    with pytest.raises(sim.SimulationError, match="max_tries=1"):
        sim.sample_dual_arm_event(seed=0, max_tries=1, approach_cone=1e-6)
    with pytest.raises(sim.SimulationError, match="max_tries=1"):
        sim.sample_poke_event(seed=0, max_tries=1, approach_cone=1e-6)


def test_bad_options():
    with pytest.raises(TypeError, match="unknown option"):
        sim.sample_dual_arm_event(no_such_option=1)
    with pytest.raises(ValueError):
        sim.sample_dual_arm_event(force_range=(5.0, 1.0))
    with pytest.raises(ValueError):
        sim.sample_dual_arm_event(seed=-1)
    with pytest.raises(ValueError):
        sim.SensorNoise(ft_force_std=-1.0)


def test_user_mesh_with_default_grasp(tmp_path):
    """A mesh without metadata: grasped at its centre of mass, fingers across its thinnest
    axis (load_object's defaults)."""
    path = tmp_path / "bar.stl"
    mesh = trimesh.creation.box((0.08, 0.012, 0.02))
    mesh.apply_transform(trimesh.transformations.rotation_matrix(0.3, [0, 0, 1]))
    mesh.export(path)
    ev = sim.sample_dual_arm_event(tool=str(path), seed=2, noise=sim.SensorNoise.noiseless())
    assert ev.tool.object.grasp_width == pytest.approx(0.012, abs=1e-6)
    assert bool(grasp_valid(ev.tool.object, ev.truth.T_ee_obj["tool"], 0.012))
    np.testing.assert_allclose(
        ev.tool.wrench.numpy(),
        _wrench_about_origin(
            ev.tool.T_world_ee, ev.truth.contact_point, ev.truth.contact_force
        ).numpy(),
        atol=1e-9,
    )


def test_a_touch_hidden_by_noise_is_repeated_harder_until_both_arms_detect_it():
    """A contact force inside the holding arm's noise would make CPFGrasp refuse the event
    (NoContactError): the simulator repeats such a touch pushing 1.5x harder, so every event
    it returns is detected by both arms, with the force that was finally applied as truth."""
    ev = sim.sample_dual_arm_events(3, seed=7, force_range=(0.2, 0.2))
    for i, inf in enumerate(ev.info["events"]):
        assert inf["remeasured"] >= 1  # 0.2 N is far inside the Franka's noise
        f = ev.truth.contact_force[i]
        assert float(f.norm()) == pytest.approx(0.2 * 1.5 ** inf["remeasured"], rel=1e-9)
        assert inf["force_N"] == pytest.approx(float(f.norm()), rel=1e-12)
        for arm in (ev.tool, ev.poker):
            var = torch.diagonal(arm.wrench_cov[i])[:3]
            assert float((arm.wrench[i, :3].square() / var).sum().sqrt()) >= 3.0
    with pytest.raises(sim.SimulationError, match="within 3.0 sigma .* after 0 harder repeats"):
        sim.sample_dual_arm_events(1, seed=7, force_range=(0.2, 0.2), max_remeasure=0)


def test_the_planning_loop_keeps_each_plans_first_passing_and_first_clear_candidates():
    """The samplers' shared loop on hand-made outcomes: the geometric checks run in chunks
    of 16 in draw order until ik_per_try pass; the arm checks give each plan its first IK
    solution that no reason rejects, trying its next one only after a rejection."""

    class Cfg:
        ik_per_try, ik_starts = 4, 1

    class Ctx:
        cfg = Cfg()

    plan = ContactPlan(Ctx(), seed=0, index=0)
    # every third candidate passes: 0, 3, ..., 15 in the first chunk (6 >= 4), so the second
    # chunk is never checked
    idx = plan.first_passing(40, lambda sel: sel[sel % 3 == 0])
    assert idx.tolist() == [0, 3, 6, 9]
    assert plan.stats["contacts_drawn"] == 16 and plan.stats["contacts_geometric_ok"] == 6
    # only 17 and 33 pass: all three chunks are checked, both kept
    plan2 = ContactPlan(Ctx(), seed=0, index=1)
    idx = plan2.first_passing(40, lambda sel: sel[(sel == 17) | (sel == 33)])
    assert idx.tolist() == [17, 33] and plan2.stats["contacts_drawn"] == 40
    # IK rows: plan 0 has solutions 0, 1, 2 (row 0 collides with the table, row 1 is clear);
    # plan 1 has 3 (no IK), 4 (arm-arm); plan 2 has 5 (clear)
    plans = [ContactPlan(Ctx(), 0, i) for i in range(3)]
    rows = [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (2, 0)]
    ok = [True, True, True, False, True, True]
    bad = {"table": {0}, "arm_arm": {4}}
    passes = []

    def report(sel):
        passes.append(list(sel))
        return {k: torch.tensor([r in v for r in sel]) for k, v in bad.items()}

    first_clear(plans, rows, ok, report, lambda r: ("row", r))
    assert passes == [[0, 4, 5], [1]]  # one row per plan and pass; row 2 is never needed
    assert [p.done for p in plans] == [("row", 1), None, ("row", 5)]
    assert plans[0].stats["rejected_table"] == 1 and plans[1].stats["rejected_arm_arm"] == 1

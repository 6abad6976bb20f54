"""Tests for scope_torch.cpf_robot: surface samples, contact Jacobians, the nearest-sample grid,
the filter on noiseless and noisy contacts, batching and bad inputs."""

from __future__ import annotations

import math

import pytest
import torch

from scope_torch.cpf import NoContactError
from scope_torch.cpf_robot import (
    EVAL_LINKS,
    RobotCPF,
    RobotCPFConfig,
    TrialGrid,
    _body_poses,
    _residual_series,
    _sample_contacts,
    contact_jacobians,
    default_eval_config,
    eval_robot_cpf,
    format_robot_cpf,
    primitive_sdf,
    robot_surface,
    sample_primitive_surface,
)
from scope_torch.dynamics import dynamics_model
from scope_torch.observer import window_residual
from scope_torch.sim import noise as nz

D = torch.float64
SMALL = RobotCPFConfig(n_particles=50, n_init=1000, n_steps=15)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def surf(panda):
    return robot_surface(panda)


@pytest.mark.parametrize(
    "kind,params",
    [
        ("capsule", {"radius": 0.05, "length": 0.1}),
        ("cylinder", {"radius": 0.03, "length": 0.08}),
        ("box", {"size": (0.04, 0.06, 0.02)}),
        ("sphere", {"radius": 0.02}),
    ],
)
def test_primitive_samples_on_surface(kind, params):
    p, n = sample_primitive_surface(kind, params, 0.003)
    p, n = torch.as_tensor(p), torch.as_tensor(n)
    assert torch.allclose(n.norm(dim=-1), torch.ones(len(n), dtype=D))
    assert float(primitive_sdf(kind, params, p).abs().max()) < 1e-12
    # outward: a step along the normal leaves the primitive, a step against it enters
    assert bool((primitive_sdf(kind, params, p + 1e-4 * n) > 0).all())
    assert bool((primitive_sdf(kind, params, p - 1e-4 * n) < 0).all())
    d = torch.cdist(p, p)
    d.fill_diagonal_(math.inf)
    nn = d.amin(1)
    assert 0.4 * 0.003 < float(nn.median()) < 1.3 * 0.003
    p2, _ = sample_primitive_surface(kind, params, 0.003)
    assert torch.equal(torch.as_tensor(p2), p)  # deterministic


def test_primitive_sdf_values():
    x = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.0, 0.2]], dtype=D)
    cap = primitive_sdf("capsule", {"radius": 0.05, "length": 0.2}, x)
    assert torch.allclose(cap, torch.tensor([-0.05, 0.05, 0.05], dtype=D))
    box = primitive_sdf("box", {"size": (0.1, 0.1, 0.1)}, x)
    assert torch.allclose(box, torch.tensor([-0.05, 0.05, 0.15], dtype=D))
    cyl = primitive_sdf("cylinder", {"radius": 0.05, "length": 0.2}, x)
    assert torch.allclose(cyl, torch.tensor([-0.05, 0.05, 0.1], dtype=D))
    with pytest.raises(ValueError, match="unknown primitive"):
        primitive_sdf("mesh", {}, x)


def test_robot_surface(panda, surf):
    assert surf.link_names[:7] == [f"panda_link{i}" for i in range(1, 8)]
    assert {"panda_hand", "panda_leftfinger", "panda_rightfinger"} <= set(surf.link_names)
    assert torch.allclose(surf.normals.norm(dim=-1), torch.ones(len(surf.normals), dtype=D))
    assert torch.allclose(surf.frames[..., 2], surf.normals)
    # every sample is on one primitive of its body and inside none of the others
    for b, kind, par, T in surf.prims:
        if b < 0:
            continue
        Tt = torch.as_tensor(T)
        sel = surf.body == b
        xl = (surf.points[sel] - Tt[:3, 3]) @ Tt[:3, :3]
        assert float(primitive_sdf(kind, par, xl).min()) > -1e-9
    bodies = surf.body.tolist()
    assert bodies == sorted(bodies)  # contiguous per body
    assert robot_surface(panda) is surf  # cached


def test_contact_jacobians_match_point_jacobian(panda, surf):
    dyn = dynamics_model(panda)
    q = panda.sample_configurations(3, generator=torch.Generator().manual_seed(0))
    R, p, z = _body_poses(dyn, q)
    for link, pt in (("panda_link4", (0.02, 0.05, -0.01)), ("panda_hand", (0.01, 0.02, 0.03))):
        T = dyn.link_pose(q, link)
        x = (T[..., :3, :3] @ torch.tensor(pt, dtype=D)) + T[..., :3, 3]
        body = torch.full((3,), dyn.link_body[link])
        JT = contact_jacobians(z, p, x, body)
        assert torch.allclose(JT, dyn.point_jacobian(q, link, pt).transpose(-1, -2), atol=1e-12)


def test_trial_grid_is_exact(panda):
    g = torch.Generator().manual_seed(1)
    X = torch.rand(2, 3000, 3, generator=g, dtype=D) * 0.2
    valid = torch.rand(2, 3000, generator=g) > 0.3
    grid = TrialGrid(X, valid, 0.02)
    # queries within a cell of a valid sample
    src = torch.multinomial(valid.double(), 400, replacement=True, generator=g)
    xq = (
        X[torch.arange(2)[:, None], src]
        + (2 * torch.rand(2, 400, 3, generator=g, dtype=D) - 1) * 0.01
    )
    idx, found = grid.query(xq)
    assert bool(found.all())
    d = torch.cdist(xq, X).masked_fill(~valid[:, None, :], math.inf)
    assert torch.equal(idx, d.argmin(-1))
    # far away: not found
    _, f2 = grid.query(torch.full((2, 1, 3), 5.0, dtype=D))
    assert not bool(f2.any())


@pytest.fixture(scope="module")
def noiseless(panda):
    """Six contacts on well-observed links, essentially noise-free torques."""
    g = torch.Generator().manual_seed(3)
    q, links, x, nrm, f, tau = _sample_contacts(
        panda, 6, g, ("panda_link6", "panda_link7", "panda_hand"), (5.0, 15.0), 0.5, 0.08
    )
    return q, links, x, f, tau


def test_concentrates_on_true_link_and_point(panda, noiseless):
    q, links, x, f, tau = noiseless
    bel = RobotCPF(SMALL).run(panda, q, tau, 1e-3, generator=torch.Generator().manual_seed(0))
    assert bel.points.shape == (6, 50, 3)
    err = (bel.mean_point() - x).norm(dim=-1)
    print("noiseless errors (mm):", [round(float(e) * 1000, 2) for e in err])
    assert float(err.median()) < 0.005
    assert float(err.max()) < 0.03
    map_link = [bel.link_names[int(i)] for i in bel.map_link()]
    assert sum(m == t for m, t in zip(map_link, links, strict=True)) >= 5
    # the estimated force explains the torques: close to the true push
    ferr = (bel.mean_force() - f).norm(dim=-1) / f.norm(dim=-1)
    assert float(ferr.median()) < 0.05
    probs = bel.link_probabilities()
    assert torch.allclose(probs.sum(-1), torch.ones(6, dtype=D))


def test_batched_equals_one_at_a_time_and_reproducible(panda, noiseless):
    q, _, _, _, tau = noiseless
    cpf = RobotCPF(RobotCPFConfig(n_particles=20, n_init=200, n_steps=4))
    draws = cpf.draw((3,), torch.Generator().manual_seed(7))
    bel = cpf.run(panda, q[:3], tau[:3], 0.05, draws=draws)
    for i in range(3):
        one = cpf.run(panda, q[i], tau[i], 0.05, draws=draws.select(i))
        assert torch.equal(one.indices, bel.indices[i])
        assert torch.allclose(one.log_weights, bel.log_weights[i], atol=1e-12)
    again = cpf.run(panda, q[:3], tau[:3], 0.05, draws=draws)
    assert torch.equal(again.indices, bel.indices)
    # a 2-D batch of trials
    b2 = cpf.run(
        panda,
        q[:2].reshape(2, 1, 7),
        tau[:2].reshape(2, 1, 7),
        0.05,
        generator=torch.Generator().manual_seed(1),
    )
    assert b2.points.shape == (2, 1, 20, 3) and b2.link.shape == (2, 1, 20)


def test_noisy_contacts_stay_close(panda):
    """Franka-like torque noise on links 5-7 and the hand: one noisy residual sample gives a
    few centimetres at most; the simulator's 100-sample contact window well under one."""
    res = eval_robot_cpf(trials=8, seed=0, config=SMALL, measurement="sample")
    print(format_robot_cpf(res))
    assert res["trials"] == 8 and set(res["per_link"]) <= set(EVAL_LINKS)
    assert res["median_error_cm"] < 3.0
    text = format_robot_cpf(res)
    assert "mean (cm)" in text and "all" in text and "one residual sample" in text
    cfg = RobotCPFConfig(**{**SMALL.__dict__, "qp_scale": 1.0, "gain_std": 0.02})
    win = eval_robot_cpf(trials=8, seed=0, config=cfg)
    print(format_robot_cpf(win))
    assert win["measurement"] == "window" and "contact window" in format_robot_cpf(win)
    assert win["median_error_cm"] < 1.0
    with pytest.raises(ValueError, match="measurement must be one of"):
        eval_robot_cpf(trials=2, measurement="mean")
    assert default_eval_config("window").qp_scale == 1.0
    assert default_eval_config("sample") == RobotCPFConfig()
    assert default_eval_config("window", window_sigma="std") == RobotCPFConfig()


def test_window_measurement_matches_the_simulator(panda):
    """The evaluation's batched residual series, reduced by window_residual, has the noise of
    the simulator's own holding arm (``sim.noise.simulate_joint_torques`` + ``reduce_window``
    on its steady-window bias), and both match sigma * sqrt(1/n_contact + 1/n_steady).
    1000 windows x 7 joints pooled: standard error of the rms 1 %, tolerance 5 %."""
    noise = nz.SensorNoise(joint_gain_std=0.0)  # bias and white noise only
    win = nz.WindowConfig()
    sig = torch.tensor(noise.joint_torque_std, dtype=D)
    tau = torch.tensor([3.0, -2.0, 1.5, -1.0, 0.4, 0.2, -0.1], dtype=D)
    M = 1000
    g = torch.Generator().manual_seed(5)
    sim = torch.stack([nz.simulate_joint_torques(tau, win, noise, g) for _ in range(M)])
    a, b = win.steady
    sim_evt = nz.reduce_window(sim, sim[:, a:b].mean(1), win)
    series, t = _residual_series(panda, tau.expand(M, 7), win, noise, sig, g, "white", 50.0)
    assert series.shape == sim.shape and t.shape == (win.length,)
    rw = window_residual(series, win.steady, win.contact, t=t)
    want = sig * math.sqrt(1 / win.n_contact + 1 / win.n_steady)

    def rms(e):
        return float((e / want).square().mean().sqrt())

    assert abs(rms(sim_evt - tau) - 1) < 0.05
    assert abs(rms(rw.tau_ext - tau) - 1) < 0.05
    assert abs(float((rw.sem / want).square().mean().sqrt()) - 1) < 0.05
    # the simulator's gain error is not in the calibrated noise: a 2 % share of |tau| on top
    g2 = torch.Generator().manual_seed(6)
    ser2, _ = _residual_series(
        panda, tau.expand(M, 7), win, nz.SensorNoise(), sig, g2, "white", 50.0
    )
    err2 = window_residual(ser2, win.steady, win.contact).tau_ext - tau
    tot = (want.square() + (0.02 * tau).square()).sqrt()
    assert abs(float((err2 / tot).square().mean().sqrt()) - 1) < 0.05


def test_gain_std_inflates_the_noise(panda, noiseless):
    q, _, _, _, tau = noiseless
    _, _, s0 = RobotCPF(SMALL)._check(panda, q, tau, 0.05)
    _, _, s1 = RobotCPF(RobotCPFConfig(gain_std=0.1))._check(panda, q, tau, 0.05)
    assert torch.allclose(s0, torch.full_like(tau, 0.05))
    assert torch.allclose(s1, (0.05**2 + (0.1 * tau) ** 2).sqrt())
    with pytest.raises(ValueError):
        RobotCPFConfig(gain_std=-0.01)


def test_series_of_equal_samples_is_run(panda, noiseless):
    """run_series on T identical samples makes the same T updates as run with n_steps = T."""
    q, _, _, _, tau = noiseless
    cpf = RobotCPF(RobotCPFConfig(n_particles=20, n_init=200, n_steps=5))
    draws = cpf.draw((3,), torch.Generator().manual_seed(4))
    a = cpf.run(panda, q[:3], tau[:3], 0.05, draws=draws)
    b = cpf.run_series(panda, q[:3], tau[:3, None].expand(3, 5, 7), 0.05, draws=draws)
    assert torch.equal(a.indices, b.indices)
    assert torch.allclose(a.log_weights, b.log_weights, atol=1e-9)
    # a series of another length needs draws with that many updates
    with pytest.raises(ValueError, match="draws do not match"):
        cpf.run_series(panda, q[:3], tau[:3, None].expand(3, 4, 7), 0.05, draws=draws)
    d4 = cpf.draw((3,), torch.Generator().manual_seed(4), n_updates=4)
    assert cpf.run_series(
        panda, q[:3], tau[:3, None].expand(3, 4, 7), 0.05, draws=d4
    ).points.shape == (3, 20, 3)


def test_series_concentrates_on_true_point(panda, noiseless):
    """One update per sample of a (nearly) noiseless residual series: on the true point."""
    q, links, x, f, tau = noiseless
    T = 15
    g = torch.Generator().manual_seed(2)
    series = tau[:, None] + 1e-3 * torch.randn(6, T, 7, generator=g, dtype=D)
    t = torch.arange(T, dtype=D) * 1e-3
    bel = RobotCPF(SMALL).run_series(panda, q, series, 1e-3, generator=g, t=t)
    err = (bel.mean_point() - x).norm(dim=-1)
    print("series noiseless errors (mm):", [round(float(e) * 1000, 2) for e in err])
    assert float(err.median()) < 0.005
    assert float(err.max()) < 0.03
    map_link = [bel.link_names[int(i)] for i in bel.map_link()]
    assert sum(m == t for m, t in zip(map_link, links, strict=True)) >= 5


def test_series_bad_inputs(panda, noiseless):
    q, _, _, _, tau = noiseless
    run = RobotCPF(RobotCPFConfig(n_particles=10, n_init=50, n_steps=2)).run_series
    ser = tau[:2, None].expand(2, 6, 7).clone()
    with pytest.raises(ValueError, match="batch shape of q"):
        run(panda, q[:3], ser, 0.1)
    with pytest.raises(ValueError, match=r"\(\.\.\., T, 7\)"):
        run(panda, q[0], tau[0], 0.1)
    bad = ser.clone()
    bad[1, 4, 3] = float("nan")
    with pytest.raises(ValueError, match="gamma contains NaN or inf \\(first at sample 4\\)"):
        run(panda, q[:2], bad, 0.1)
    t = torch.arange(6, dtype=D) * 1e-3
    with pytest.raises(ValueError, match="one time stamp per sample"):
        run(panda, q[:2], ser, 0.1, t=t[:5])
    t_bad = t.clone()
    t_bad[3] = t_bad[2]
    with pytest.raises(ValueError, match=r"strictly increasing: t\[3\] <= t\[2\]"):
        run(panda, q[:2], ser, 0.1, t=t_bad)
    with pytest.raises(ValueError, match="t contains NaN"):
        run(panda, q[:2], ser, 0.1, t=torch.full((6,), float("nan"), dtype=D))
    with pytest.raises(ValueError, match="sigma_tau must be finite and > 0"):
        run(panda, q[:2], ser, -1.0)
    with pytest.raises(NoContactError, match="no contact"):
        run(panda, q[:2], torch.zeros(2, 6, 7, dtype=D), 0.1)


def test_restricted_links_and_bad_inputs(panda, noiseless):
    q, links, x, f, tau = noiseless
    cpf = RobotCPF(RobotCPFConfig(n_particles=10, n_init=50, n_steps=2, links=("panda_link7",)))
    bel = cpf.run(panda, q[:2], tau[:2], 0.01, generator=torch.Generator().manual_seed(0))
    assert set(bel.link.flatten().tolist()) == {bel.link_names.index("panda_link7")}
    with pytest.raises(ValueError, match="no surface samples on link"):
        RobotCPF(RobotCPFConfig(links=("panda_link0",))).run(panda, q[0], tau[0], 0.01)
    run = RobotCPF(SMALL).run
    with pytest.raises(ValueError, match="gamma must have the shape of q"):
        run(panda, q[:2], tau[:3], 0.1)
    bad = tau[0].clone()
    bad[2] = float("nan")
    with pytest.raises(ValueError, match="gamma contains NaN"):
        run(panda, q[0], bad, 0.1)
    with pytest.raises(ValueError, match="sigma_tau must be finite and > 0"):
        run(panda, q[0], tau[0], 0.0)
    with pytest.raises(ValueError, match="sigma_tau must be"):
        run(panda, q[0], tau[0], torch.ones(5, dtype=D))
    with pytest.raises(NoContactError, match="no contact"):
        run(panda, q[0], torch.zeros(7, dtype=D), 0.1)
    with pytest.raises(ValueError, match="shape"):
        run(panda, q[0, :6], tau[0, :6], 0.1)
    draws = RobotCPF(SMALL).draw((2,))
    with pytest.raises(ValueError, match="draws do not match"):
        run(panda, q[:3], tau[:3], 0.1, draws=draws)
    for kw in ({"n_particles": 0}, {"n_init": 10}, {"n_edges": 2}, {"mu": -1.0},
               {"step_size": -0.1}, {"qp_scale": 0.0}, {"spacing": 0.0}):  # fmt: skip
        with pytest.raises(ValueError):
            RobotCPFConfig(**kw)
    with pytest.raises(TypeError):
        RobotCPF("config")

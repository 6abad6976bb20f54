"""Tests for scope_torch.observer: the residual observer on simulated contact trajectories
(the simulator itself: tests/test_proprioception_sim.py)."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import DT, Q0, T_OFF, T_ON

from scope_torch.events import ArmMeasurement
from scope_torch.observer import (
    ResidualObserver,
    arm_measurement_from_joint_data,
    first_order_response,
    measurement_from_joint_data,
    window_residual,
)
from scope_torch.sim.proprioception import JointPDController, simulate_contact_trajectory

D = torch.float64
K = 50.0  # observer gain (1/s): time constant 20 ms


pytestmark = pytest.mark.usefixtures("one_thread")


def test_tracks_tau_ext_with_first_order_lag(panda, traj):
    gamma = ResidualObserver(panda, K).run(traj.t, traj.q, traj.qd, traj.tau_motor)
    ideal = first_order_response(traj.t, traj.tau_ext, K, hold=True)
    scale = float(traj.tau_ext.abs().max())
    err_ideal = float((gamma - ideal).abs().max())
    print(f"max |gamma - ideal first-order response| = {err_ideal:.2e} N m (|tau_ext| {scale:.2f})")
    assert err_ideal < 2e-3 * scale
    k_on, k_off = round(T_ON / DT), round(T_OFF / DT)
    # no contact: gamma stays at zero
    assert float(gamma[:, :k_on].abs().max()) < 1e-9
    # step response: per joint, gamma / tau_ext follows 1 - exp(-K t) on the dominant joints
    t = traj.t[k_on : k_on + 150] - T_ON
    ratio = gamma[:, k_on : k_on + 150] / traj.tau_ext[:, k_on : k_on + 150]
    dom = traj.tau_ext[:, k_on].abs() > 0.3 * traj.tau_ext[:, k_on].abs().amax(-1, keepdim=True)
    expected = 1 - torch.exp(-K * t)
    dev = (ratio - expected[None, :, None]).abs()
    assert float(dev.permute(0, 2, 1)[dom].max()) < 0.03
    # after 5 time constants the error is below 1 % of tau_ext
    k5 = k_on + round(5 / K / DT)
    rel = (gamma[:, k5:k_off] - traj.tau_ext[:, k5:k_off]).norm(dim=-1) / traj.tau_ext[
        :, k5:k_off
    ].norm(dim=-1)
    assert float(rel.max()) < 0.01
    # and back to zero 5 time constants after release
    assert float(gamma[:, k_off + round(5 / K / DT) :].abs().max()) < 0.01 * scale


def test_euler_and_per_joint_gain_and_batching(panda, traj):
    gains = torch.tensor([30.0, 30.0, 40.0, 40.0, 60.0, 60.0, 80.0], dtype=D)
    g_euler = ResidualObserver(panda, gains, method="euler").run(
        traj.t, traj.q, traj.qd, traj.tau_motor
    )
    ideal = first_order_response(traj.t, traj.tau_ext, gains, hold=True)
    # Euler's discrete pole (1 - K dt)^k differs from exp(-K t) by ~ K dt |step|
    scale = float(traj.tau_ext.abs().max())
    assert float((g_euler - ideal).abs().max()) < 0.1 * scale
    k_off = round(T_OFF / DT)
    assert float((g_euler[:, k_off - 1] - traj.tau_ext[:, k_off - 1]).abs().max()) < 0.01 * scale
    # a batch equals its elements; time stamps may be per-trajectory
    obs = ResidualObserver(panda, K)
    g = obs.run(traj.t, traj.q, traj.qd, traj.tau_motor)
    g1 = obs.run(traj.t, traj.q[1], traj.qd[1], traj.tau_motor[1])
    assert torch.allclose(g[1], g1, atol=1e-12)
    g2 = obs.run(traj.t.expand(2, -1), traj.q, traj.qd, traj.tau_motor)
    assert torch.allclose(g, g2, atol=1e-12)


def test_moving_arm_no_contact_stays_zero(panda):
    """A fast sinusoidal motion without contact: the C^T qd term is needed to keep gamma ~ 0."""
    q0 = Q0[0]
    amp = torch.tensor([0.4, 0.3, 0.4, 0.3, 0.5, 0.4, 0.6], dtype=D)
    w = 2 * math.pi * 1.0

    def ref(t):
        return q0 + amp * math.sin(w * t), amp * w * math.cos(w * t)

    tr = simulate_contact_trajectory(
        panda,
        q0,
        0.4,
        DT,
        controller=JointPDController(q_ref=ref),
        external_wrench=(0.0, 0.0, 0.0),
        t_on=10.0,
    )
    assert float(tr.qd.abs().max()) > 1.0  # it really moves
    obs = ResidualObserver(panda, K)
    gamma = obs.run(tr.t, tr.q, tr.qd, tr.tau_motor)
    # the trapezoid rule's O(dt^2) error on the model terms, against torques of tens of N m
    print(f"moving arm: max |gamma| {float(gamma.abs().max()):.1e} N m, "
          f"max |tau_motor| {float(tr.tau_motor.abs().max()):.1f} N m")  # fmt: skip
    assert float(gamma.abs().max()) < 1e-4 * float(tr.tau_motor.abs().max())
    # without the Coriolis term the residual would be far from zero
    H, C, g = panda.dynamics().terms(tr.q, tr.qd)
    p = (H @ tr.qd[..., None])[..., 0]
    wrong = obs.run_terms(tr.t, p, tr.tau_motor, -g)
    assert float(wrong.abs().max()) > 100 * float(gamma.abs().max())


def test_ee_wrench_from_observer(panda):
    """A push at the ee origin: the observer's wrench converges to the applied force (in E)."""
    q0 = Q0[0]
    f = torch.tensor([4.0, -3.0, -8.0], dtype=D)
    tr = simulate_contact_trajectory(
        panda,
        q0,
        0.3,
        DT,
        external_wrench=f,
        contact_point_link=("panda_ee", (0.0, 0.0, 0.0)),
        t_on=0.05,
        tau_noise_std=0.01,
        generator=torch.Generator().manual_seed(0),
    )
    gamma, wrench = measurement_from_joint_data(panda, tr.t, tr.q, tr.qd, tr.tau_motor, gain=K)
    assert gamma.shape == (301, 7) and wrench.shape == (301, 6)
    R = panda.forward_kinematics(tr.q[-1])[:3, :3]
    f_e = R.T @ f
    assert torch.allclose(wrench[-50:].mean(0)[:3], f_e, atol=0.05)
    assert float(wrench[-50:].mean(0)[3:].abs().max()) < 0.02
    assert torch.allclose(wrench, panda.ee_wrench_from_joint_torques(tr.q, gamma))
    # Franka's own estimate can be passed instead of running the observer
    g2, w2 = measurement_from_joint_data(panda, tr.t, tr.q, tr.qd, tr.tau_motor, tau_ext=tr.tau_ext)
    assert torch.equal(g2, tr.tau_ext)
    assert torch.allclose(w2[-1, :3], R.T @ f, atol=1e-9)
    # and the paper's calibration gives an ArmMeasurement
    m = arm_measurement_from_joint_data(
        panda, tr.t, tr.q, tr.qd, tr.tau_motor, None, steady=(0, 50), contact=(200, 301), gain=K
    )
    assert isinstance(m, ArmMeasurement)
    assert torch.allclose(m.wrench[:3], f_e, atol=0.05)
    assert m.wrench_cov.shape == (6, 6) and bool((torch.diagonal(m.wrench_cov) > 0).all())
    assert torch.allclose(m.T_world_ee, panda.forward_kinematics(tr.q[200:].mean(0)))
    rw = window_residual(m.series["gamma"], (0, 50), (200, 301))
    assert torch.equal(m.series["tau_ext_sem"], rw.sem) and torch.equal(
        rw.std, m.series["tau_ext_std"]
    )
    assert torch.allclose(m.tau_ext, rw.tau_ext)
    with pytest.raises(ValueError, match="window"):
        arm_measurement_from_joint_data(
            panda, tr.t, tr.q, tr.qd, tr.tau_motor, None, steady=(0, 50), contact=(200, 999)
        )


def test_bad_inputs(panda, traj):
    obs = ResidualObserver(panda, K)
    t, q, qd, tau = traj.t, traj.q[0], traj.qd[0], traj.tau_motor[0]
    t_bad = t.clone()
    t_bad[10] = t_bad[9]
    with pytest.raises(ValueError, match=r"strictly increasing: t\[10\]"):
        obs.run(t_bad, q, qd, tau)
    q_nan = q.clone()
    q_nan[7, 3] = float("nan")
    with pytest.raises(ValueError, match="q contains NaN.*sample 7"):
        obs.run(t, q_nan, qd, tau)
    with pytest.raises(ValueError, match="tau_motor contains NaN"):
        obs.run(t, q, qd, torch.full_like(tau, float("nan")))
    with pytest.raises(ValueError, match="T = 601"):
        obs.run(t[:-1], q, qd, tau)
    with pytest.raises(ValueError, match="same shape"):
        obs.run(t, q, qd[:-1], tau)
    with pytest.raises(ValueError, match=r"\(\.\.\., T, 7\)"):
        obs.run(t, q[:, :6], qd, tau)
    with pytest.raises(ValueError, match="gain"):
        ResidualObserver(panda, -1.0)
    with pytest.raises(ValueError, match="gain"):
        ResidualObserver(panda, [1.0, 2.0])
    with pytest.raises(ValueError, match="method"):
        ResidualObserver(panda, K, method="rk4")
    # a single sample is valid: gamma = 0
    assert float(obs.run(t[:1], q[:1], qd[:1], tau[:1]).abs().max()) == 0.0


SIG = torch.tensor([0.18, 0.15, 0.15, 0.12, 0.03, 0.03, 0.03], dtype=D)
STEADY, CONTACT = (0, 300), (350, 450)


def test_window_mean_noise_matches_prediction_white():
    """White per-sample noise (the simulator's holding arm): the bias-corrected contact-window
    mean has std sigma * sqrt(1/n_contact + 1/n_steady), and window_residual predicts it from
    the steady window alone. 3000 independent windows: the relative standard error of an
    estimated std is 1/sqrt(2 * 3000) = 1.3 %, the tolerance 5 % (a prediction without the
    bias term, sqrt(1/100), is 13 % low and fails)."""
    g = torch.Generator().manual_seed(11)
    M = 3000
    tau = torch.tensor([2.0, -1.5, 1.0, 0.5, 0.2, -0.1, 0.05], dtype=D)
    bias = 0.4 * torch.randn(M, 1, 7, generator=g, dtype=D)
    prof = torch.zeros(450, 1, dtype=D)
    prof[CONTACT[0] :] = 1.0
    series = bias + prof * tau + SIG * torch.randn(M, 450, 7, generator=g, dtype=D)
    t = torch.arange(450, dtype=D) * 1e-3
    want = SIG * math.sqrt(1 / 100 + 1 / 300)
    for corr in ("white", "ar1"):
        rw = window_residual(series, STEADY, CONTACT, t=t, correlation=corr)
        err = rw.tau_ext - tau
        assert float((err.mean(0) / want).abs().max()) < 4 / math.sqrt(M)  # unbiased
        emp = err.std(0)
        assert float((emp / want - 1).abs().max()) < 0.05, (corr, emp / want)
        assert float((rw.sem.square().mean(0).sqrt() / want - 1).abs().max()) < 0.05
        assert float((rw.std.square().mean(0).sqrt() / SIG - 1).abs().max()) < 0.02
        assert rw.samples.shape == (M, 100, 7)
        assert torch.allclose(rw.samples.mean(-2), rw.tau_ext)
    assert float(rw.rho.mean().abs()) < 0.01


def test_window_mean_noise_through_observer_lag(panda):
    """White joint-torque noise through the observer (K_I = 50 /s, 1 kHz) is correlated
    (about 20 samples): the window mean's std is ~6x what the white formula would predict
    from the (smaller) per-sample std; the AR(1) model predicts it within 8 %."""
    g = torch.Generator().manual_seed(12)
    M, W, T = 2000, 200, 450
    t = torch.arange(W + T, dtype=D) * 1e-3
    z = torch.zeros(M, W + T, 7, dtype=D)
    noise = SIG * torch.randn(M, W + T, 7, generator=g, dtype=D)
    gam = ResidualObserver(panda, K).run_terms(t, z, noise, z)[:, W:]  # stationary part
    rw = window_residual(gam, STEADY, CONTACT, t=t[W:])
    emp = rw.tau_ext.std(0)
    pred = rw.sem.square().mean(0).sqrt()
    assert float((pred / emp - 1).abs().max()) < 0.08, pred / emp
    pole = (1 - 0.5 * K * 1e-3) / (1 + 0.5 * K * 1e-3)
    assert abs(float(rw.rho.mean()) - pole) < 0.01
    white = window_residual(gam, STEADY, CONTACT, correlation="white").sem.mean(0)
    assert float((emp / white).min()) > 4.0
    # the window mean of the lagged noise keeps (about) the raw white noise's mean std
    assert float((emp / (SIG * math.sqrt(1 / 100 + 1 / 300)) - 1).abs().max()) < 0.15


def test_window_residual_bad_inputs():
    x = torch.randn(2, 450, 7, dtype=D)
    t = torch.arange(450, dtype=D) * 1e-3
    bad = x.clone()
    bad[1, 37, 2] = float("nan")
    with pytest.raises(ValueError, match="gamma contains NaN.*sample 37"):
        window_residual(bad, STEADY, CONTACT)
    with pytest.raises(ValueError, match="must not overlap"):
        window_residual(x, (0, 300), (250, 400))
    with pytest.raises(ValueError, match="at least 3 samples"):
        window_residual(x, (0, 2), CONTACT)
    with pytest.raises(ValueError, match="contact window"):
        window_residual(x, STEADY, (350, 451))
    with pytest.raises(ValueError, match=r"\(\.\.\., T, n\)"):
        window_residual(x[0, :, 0], STEADY, CONTACT)
    with pytest.raises(ValueError, match="correlation"):
        window_residual(x, STEADY, CONTACT, correlation="ar2")
    t_bad = t.clone()
    t_bad[100] = t_bad[99]
    with pytest.raises(ValueError, match=r"strictly increasing: t\[100\]"):
        window_residual(x, STEADY, CONTACT, t=t_bad)
    with pytest.raises(ValueError, match="T = 450"):
        window_residual(x, STEADY, CONTACT, t=t[:-1])
    t_nan = t.clone()
    t_nan[5] = float("nan")
    with pytest.raises(ValueError, match="t contains NaN.*sample 5"):
        window_residual(x, STEADY, CONTACT, t=t_nan)
    t_gap = torch.cat([t[:200], t[200:] + 0.01])  # a 10 ms gap: not uniformly sampled
    with pytest.raises(ValueError, match="uniformly sampled"):
        window_residual(x, STEADY, CONTACT, t=t_gap)
    window_residual(x, STEADY, CONTACT, t=t_gap, correlation="white")  # fine without AR(1)
    # steady after contact (the release) is allowed
    rw = window_residual(x, (300, 450), (0, 200))
    assert rw.tau_ext.shape == (2, 7) and bool((rw.sem > 0).all())

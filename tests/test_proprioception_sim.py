"""Tests for scope_torch.sim.proprioception: the contact-trajectory simulator (equation of
motion, contact torques, controller) and its inputs."""

from __future__ import annotations

import pytest
import torch
from helpers import DT, Q0, T_OFF, T_ON

from scope_torch.sim.proprioception import (
    ContactTrajectory,
    JointPDController,
    simulate_contact_trajectory,
)

D = torch.float64


pytestmark = pytest.mark.usefixtures("one_thread")


def test_simulation_is_consistent(panda, traj):
    assert traj.q.shape == (2, 601, 7) and traj.t.shape == (601,)
    on = traj.active
    assert int(on.sum()) == round((T_OFF - T_ON) / DT)
    # the recorded accelerations satisfy the equation of motion with tau_ext = J_c^T f
    k = 300
    lhs = panda.inverse_dynamics(traj.q[:, k], traj.qd[:, k], traj.qdd[:, k])
    assert torch.allclose(lhs, traj.tau_motor[:, k] + traj.tau_ext[:, k], atol=1e-9)
    J = panda.point_jacobian(traj.q[:, k], "panda_link5", traj.point_link)
    assert torch.allclose((J.transpose(-1, -2) @ traj.force[:, k, :, None])[..., 0],
                          traj.tau_ext[:, k], atol=1e-12)  # fmt: skip
    assert float(traj.tau_ext[:, ~on].abs().max()) == 0.0
    assert float(traj.tau_ext[:, on].abs().max()) > 1.0
    # the PD controller holds the arm: the push deflects it by a few mrad
    assert float((traj.q - Q0[:, None]).abs().max()) < 0.05


def test_semi_implicit_and_wrench_moment(panda):
    """A pure moment at the contact point gives tau_ext = z_j . m on the joints before it;
    the semi-implicit integrator gives the same recorded equation of motion."""
    m = torch.tensor([0.0, 0.0, 0.0, 0.5, -0.3, 0.2], dtype=D)
    tr = simulate_contact_trajectory(
        panda,
        Q0[0],
        0.05,
        DT,
        external_wrench=m,
        contact_point_link=("panda_link6", (0.0, 0.0, 0.0)),
        t_on=0.0,
        integrator="semi-implicit",
    )
    assert isinstance(tr, ContactTrajectory) and tr.link == "panda_link6"
    k = 20
    z, _ = panda.dynamics().joint_frames(tr.q[k])
    want = (z @ m[3:]) * (torch.arange(7) <= 5)
    torch.testing.assert_close(tr.tau_ext[k], want, atol=1e-12, rtol=0)
    lhs = panda.inverse_dynamics(tr.q[k], tr.qd[k], tr.qdd[k])
    torch.testing.assert_close(lhs, tr.tau_motor[k] + tr.tau_ext[k], atol=1e-9, rtol=0)
    # zero force, PD holding q0 with gravity compensation: the arm does not move
    still = simulate_contact_trajectory(
        panda, Q0[0], 0.02, DT, external_wrench=(0.0, 0.0, 0.0), controller=JointPDController()
    )
    assert float((still.q - Q0[0]).abs().max()) < 1e-9


def test_bad_inputs(panda):
    with pytest.raises(ValueError, match="unknown link"):
        simulate_contact_trajectory(panda, Q0[0], 0.01, contact_point_link=("nope", (0, 0, 0)))
    with pytest.raises(ValueError, match="does not move"):
        simulate_contact_trajectory(
            panda, Q0[0], 0.01, contact_point_link=("panda_link0", (0, 0, 0))
        )
    with pytest.raises(ValueError, match="duration and dt"):
        simulate_contact_trajectory(panda, Q0[0], -1.0)
    with pytest.raises(ValueError, match="integrator"):
        simulate_contact_trajectory(panda, Q0[0], 0.01, integrator="euler")
    with pytest.raises(ValueError, match="external_wrench"):
        simulate_contact_trajectory(panda, Q0[0], 0.01, external_wrench=(1.0, 2.0))
    with pytest.raises(ValueError, match="q0"):
        simulate_contact_trajectory(panda, Q0[0, :6], 0.01)

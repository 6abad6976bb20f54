"""Numeric-check helpers and small configurations shared by several test modules, said once.

Test modules import them as ``from helpers import ...`` (pytest puts ``tests/`` on ``sys.path``:
the directory has no ``__init__.py``, so its modules are imported with their directory
prepended). Fixtures built from them live in ``conftest.py``.
"""

from __future__ import annotations

import torch
from pytorch_kinematics.transforms import quaternion_to_matrix

from scope_torch.cpf_robot import RobotCPFConfig
from scope_torch.priors import MDNConfig

D = torch.float64

# ---------------------------------------------------------------------------------------------
# random rotations


def random_rotations(n: int, gen: torch.Generator, dtype: torch.dtype = D) -> torch.Tensor:
    """``n`` rotation matrices ``(n, 3, 3)`` drawn uniformly (Haar) from ``gen``: the rotations
    of ``n`` standard-normal quaternions (a normal vector in R^4 has a uniform direction;
    pytorch-kinematics' ``quaternion_to_matrix`` divides by the squared norm, so the draw
    needs no normalising)."""
    return quaternion_to_matrix(torch.randn(n, 4, dtype=dtype, generator=gen))


# ---------------------------------------------------------------------------------------------
# small configurations: the estimators' real code paths at sizes that run in a fraction of a
# second (not the paper's parameters; no test checks accuracy at them)

#: ``ScopeConfig(**SMALL_SCOPE)``: 3 optimisation steps, 8 candidate sets, 8 contact particles,
#: 4 pose particles per object.
SMALL_SCOPE = dict(n_os=3, n_cs=8, n_clp=8, n_opp=4)

#: a RobotCPF with 50 particles from 1000 initial samples, 15 steps.
SMALL_ROBOT_CPF = RobotCPFConfig(n_particles=50, n_init=1000, n_steps=15)

#: a 3-component MDN prior with one hidden layer of 16.
TINY_MDN = MDNConfig(n_components=3, hidden=16, layers=1)

# ---------------------------------------------------------------------------------------------
# the simulated push on the arm (tests/test_proprioception_sim.py, tests/test_observer.py; the
# ``traj`` fixture in conftest.py)

#: contact on at ``T_ON``, off at ``T_OFF`` (s), over ``DUR`` s sampled every ``DT`` s
T_ON, T_OFF, DUR, DT = 0.1, 0.45, 0.6, 0.001
#: the two arm configurations the push is simulated at
Q0 = torch.tensor(
    [[0.1, -0.3, 0.2, -2.0, 0.1, 1.8, 0.5], [-0.4, 0.2, -0.3, -1.6, 0.6, 2.2, -0.7]], dtype=D
)


def push_trajectory(panda):
    """Two trajectories at once: a push on link 5 (first) and on link 5 at another q."""
    from scope_torch.sim.proprioception import simulate_contact_trajectory

    force = torch.tensor([[3.0, -2.0, -10.0], [-6.0, 4.0, 5.0]], dtype=D)
    return simulate_contact_trajectory(
        panda,
        Q0,
        DUR,
        DT,
        external_wrench=force,
        contact_point_link=("panda_link5", (0.0, 0.05, -0.1)),
        t_on=T_ON,
        t_off=T_OFF,
    )

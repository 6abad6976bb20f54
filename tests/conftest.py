"""Fixtures shared by several test modules."""

import pytest
import torch
from helpers import push_trajectory

from scope_torch.robot import load_robot


@pytest.fixture(scope="module")
def one_thread():
    """Run a module single-threaded (small-tensor ops are much slower with 2 threads on a
    shared 2-core machine) and restore torch's setting afterwards."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def panda():
    return load_robot("panda")


@pytest.fixture(scope="module")
def traj(panda):
    """The simulated push of ``helpers.push_trajectory`` (two trajectories at once)."""
    return push_trajectory(panda)

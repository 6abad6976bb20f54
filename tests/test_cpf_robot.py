"""Tests for scope_torch.cpf_robot: the nearest-sample grid, the filter on noiseless and
noisy contacts, residual series, batching and bad inputs (the link surfaces:
tests/test_surfaces.py; the contact simulator: tests/test_link_contacts.py; the evaluation:
tests/test_experiment_robot_cpf.py)."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import SMALL_ROBOT_CPF

from scope_torch.cpf import NoContactError
from scope_torch.cpf_robot import RobotCPF, RobotCPFConfig, TrialGrid
from scope_torch.sim.link_contacts import sample_link_contacts

D = torch.float64

pytestmark = pytest.mark.usefixtures("one_thread")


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
    q, links, x, nrm, f, tau = sample_link_contacts(
        panda, 6, g, ("panda_link6", "panda_link7", "panda_hand"), (5.0, 15.0), 0.5, 0.08
    )
    return q, links, x, f, tau


def test_concentrates_on_true_link_and_point(panda, noiseless):
    q, links, x, f, tau = noiseless
    bel = RobotCPF(SMALL_ROBOT_CPF).run(
        panda, q, tau, 1e-3, generator=torch.Generator().manual_seed(0)
    )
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


def test_gain_std_inflates_the_noise(panda, noiseless):
    q, _, _, _, tau = noiseless
    _, _, s0 = RobotCPF(SMALL_ROBOT_CPF)._check(panda, q, tau, 0.05)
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
    bel = RobotCPF(SMALL_ROBOT_CPF).run_series(panda, q, series, 1e-3, generator=g, t=t)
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
    run = RobotCPF(SMALL_ROBOT_CPF).run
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
    draws = RobotCPF(SMALL_ROBOT_CPF).draw((2,))
    with pytest.raises(ValueError, match="draws do not match"):
        run(panda, q[:3], tau[:3], 0.1, draws=draws)
    for kw in ({"n_particles": 0}, {"n_init": 10}, {"n_edges": 2}, {"mu": -1.0},
               {"step_size": -0.1}, {"qp_scale": 0.0}, {"spacing": 0.0}):  # fmt: skip
        with pytest.raises(ValueError):
            RobotCPFConfig(**kw)
    with pytest.raises(TypeError):
        RobotCPF("config")

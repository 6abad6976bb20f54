"""The generic contact particle filter loop (scope_torch.particle_filter) on a hand-made model:
particles on a 1-D grid of samples with a known cost, so every property can be checked exactly
(the two real models are covered through CPFGrasp and RobotCPF in test_cpf.py /
test_cpf_robot.py and by scripts/identity_check.py)."""

from __future__ import annotations

import math

import pytest
import torch

from scope_torch.particle_filter import ContactParticleFilter, SurfaceModel
from scope_torch.resample import low_variance_resample, normalize_log_weights

D = torch.float64


class GridModel:
    """Samples ``x_i = i`` (i = 0..R-1); row ``b`` of the batch has cost
    ``((x - centre_b) / width)^2``; a move adds ``(2u - 1) * step`` and rounds to the nearest
    sample (clamped to the grid). Every call is logged."""

    def __init__(self, centres, R=200, width=5.0, step=3.0, table=False):
        self.c = torch.as_tensor(centres, dtype=D)
        self.R, self.width, self.step = R, width, step
        self.log: list[tuple] = []
        self.table = table

    def costs_at(self, idx):
        x = idx.to(D)
        return ((x - self.c.reshape(-1, *([1] * (idx.dim() - 1)))) / self.width).square()

    def score(self, idx, step):
        self.log.append(("score", step, tuple(idx.shape)))
        return self.costs_at(idx), {"x": idx.to(D)}

    def log_likelihood(self, cost):
        return -0.5 * cost

    def move(self, idx, motion):
        tag, u = motion
        self.log.append(("move", tag))
        x = idx.to(D) + (2.0 * u - 1.0) * self.step
        return torch.round(x).clamp(0, self.R - 1).long()

    def cost_table(self):
        if not self.table:
            return None
        return self.costs_at(torch.arange(self.R).expand(self.c.numel(), self.R))


def motions(n, shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [(k, torch.rand(*shape, generator=g, dtype=D)) for k in range(n)]


def draws(pf, batch, n0, seed=0):
    g = torch.Generator().manual_seed(seed)
    idx0 = torch.randint(0, 200, (batch, n0), generator=g)
    u = torch.rand(max(pf.n_resamples, 1), batch, generator=g, dtype=D)
    mot = motions(pf.n_moves, (batch, pf.n_particles), seed + 1)
    return idx0, u, mot


def test_the_protocol_is_what_the_filter_calls():
    assert isinstance(GridModel([0.0]), SurfaceModel)


def test_concentrates_on_each_rows_minimum():
    centres = [20.0, 100.0, 171.0]
    pf = ContactParticleFilter(n_particles=60, n_steps=25, move_first=False)
    idx0, u, mot = draws(pf, 3, 400, seed=2)
    out = pf.run(GridModel(centres), idx0, u, mot)
    assert out.indices.shape == (3, 60)
    w = out.log_weights.exp()
    torch.testing.assert_close(w.sum(-1), torch.ones(3, dtype=D))
    mean = (w * out.indices.to(D)).sum(-1)
    assert (mean - torch.tensor(centres, dtype=D)).abs().max() < 2.0
    # every particle ends near its own row's minimum (the rows never mix)
    far = (out.indices.to(D) - torch.tensor(centres, dtype=D)[:, None]).abs()
    assert float(far.max()) < 15.0
    # the returned costs and extras are the last exact score of the returned particles
    torch.testing.assert_close(out.costs, GridModel(centres).costs_at(out.indices))
    torch.testing.assert_close(out.extras["x"], out.indices.to(D))


def test_without_motion_the_filter_cannot_leave_its_initial_samples():
    pf = ContactParticleFilter(n_particles=30, n_steps=6)
    idx0 = torch.tensor([[5, 50, 90, 150]]).repeat_interleave(8, 1)  # 32 particles, 4 samples
    u = torch.rand(5, 1, generator=torch.Generator().manual_seed(0), dtype=D)
    out = pf.run(GridModel([60.0]), idx0, u, None)
    assert set(out.indices.unique().tolist()) <= {5, 50, 90, 150}
    assert int(out.indices.mode().values) == 50  # the nearest of the four to 60


def test_resampling_conserves_counts():
    """Resampling known weights: N particles, each sample drawn floor or ceil of N w_i times
    (low-variance resampling), the k-th resampling with the k-th offset row."""
    R, N, S = 200, 37, 4
    model = GridModel([80.0], width=20.0)
    idx0 = torch.arange(R)[None]  # every sample once
    pf = ContactParticleFilter(n_particles=N, n_steps=S, record_history=True)
    for seed in range(5):
        u = torch.rand(S - 1, 1, generator=torch.Generator().manual_seed(seed), dtype=D)
        out = pf.run(model, idx0, u, None)
        w0 = out.history[0]["log_weights"].exp()[0]
        counts = torch.bincount(out.history[1]["indices"][0], minlength=R).to(D)
        assert int(counts.sum()) == N
        assert bool(((counts >= torch.floor(N * w0) - 1e-9) & (counts <= torch.ceil(N * w0))).all())
        prev = idx0
        for k in range(1, S):
            lw = out.history[k - 1]["log_weights"]
            want = torch.gather(prev, -1, low_variance_resample(lw, N, u=u[k - 1]))
            assert torch.equal(out.history[k]["indices"], want)
            prev = want


def test_settle_resamples_a_single_update_to_n_particles():
    model = GridModel([80.0], width=20.0)
    idx0 = torch.arange(200)[None]
    u = torch.tensor([[0.3]], dtype=D)
    plain = ContactParticleFilter(n_particles=25, n_steps=1, move_first=False)
    assert plain.run(model, idx0, u[:0], None).indices.shape == (1, 200)
    model.log.clear()
    settled = ContactParticleFilter(n_particles=25, n_steps=1, move_first=False, settle=True)
    out = settled.run(model, idx0, u, motions(0, (1, 25)))
    assert out.indices.shape == (1, 25)
    lw = normalize_log_weights(-0.5 * model.costs_at(idx0))
    assert torch.equal(out.indices, low_variance_resample(lw, 25, u=u[0]))
    assert model.log == [("score", 0, (1, 200)), ("score", 0, (1, 25))]


@pytest.mark.parametrize("move_first", [True, False])
def test_the_schedule(move_first):
    """move_first: move, score, (resample, move, score) x (S - 1); else score, (resample, move,
    score) x (S - 1); the j-th move gets the j-th motion entry, update k scores measurement k."""
    S, N = 4, 10
    pf = ContactParticleFilter(N, S, move_first=move_first, record_history=True)
    model = GridModel([50.0])
    idx0, u, mot = draws(pf, 1, 25 if not move_first else N)
    out = pf.run(model, idx0, u, mot)
    n0 = tuple(idx0.shape)
    if move_first:
        want = [("move", 0), ("score", 0, (1, N))]
        want += sum(([("move", k), ("score", k, (1, N))] for k in range(1, S)), [])
    else:
        want = [("score", 0, n0)]
        want += sum(([("move", k - 1), ("score", k, (1, N))] for k in range(1, S)), [])
    assert model.log == want
    assert pf.n_moves == (S if move_first else S - 1) and pf.n_resamples == S - 1
    # history: one entry per update, the default record, shapes of the particle set then
    assert len(out.history) == S
    assert set(out.history[0]) == {"indices", "log_weights", "costs"}
    assert tuple(out.history[0]["indices"].shape) == (n0 if not move_first else (1, N))
    for h in out.history[1:]:
        assert h["indices"].shape == h["log_weights"].shape == h["costs"].shape == (1, N)
    assert torch.equal(out.history[-1]["indices"], out.indices)
    assert torch.equal(out.history[-1]["log_weights"], out.log_weights)


def test_deterministic_and_batched_equals_one_at_a_time():
    centres = [30.0, 120.0, 64.0, 150.0]
    pf = ContactParticleFilter(n_particles=20, n_steps=8, move_first=True)
    idx0, u, mot = draws(pf, 4, 20, seed=5)
    a = pf.run(GridModel(centres), idx0, u, mot)
    b = pf.run(GridModel(centres), idx0.clone(), u.clone(), [(k, m.clone()) for k, m in mot])
    assert torch.equal(a.indices, b.indices) and torch.equal(a.log_weights, b.log_weights)
    for i in range(4):
        one = pf.run(GridModel(centres[i : i + 1]), idx0[i : i + 1], u[:, i : i + 1],
                     [(k, m[i : i + 1]) for k, m in mot])  # fmt: skip
        assert torch.equal(one.indices, a.indices[i : i + 1])
        assert torch.equal(one.log_weights, a.log_weights[i : i + 1])
    other = pf.run(GridModel(centres), *draws(pf, 4, 20, seed=6))
    assert not torch.equal(other.indices, a.indices)


def test_a_cost_table_replaces_every_score_but_the_last():
    centres = [40.0, 140.0]
    pf = ContactParticleFilter(n_particles=16, n_steps=5, record_history=True)
    idx0, u, mot = draws(pf, 2, 16, seed=3)
    exact = pf.run(GridModel(centres), idx0, u, mot)
    model = GridModel(centres, table=True)
    looked = pf.run(model, idx0, u, mot)
    assert [e for e in model.log if e[0] == "score"] == [("score", 4, (2, 16))]
    assert torch.equal(looked.indices, exact.indices)
    assert torch.equal(looked.log_weights, exact.log_weights)
    for h, g in zip(looked.history, exact.history, strict=True):
        assert torch.equal(h["costs"], g["costs"]) and torch.equal(h["indices"], g["indices"])


def test_an_infinite_cost_never_wins():
    class Holes(GridModel):
        def costs_at(self, idx):
            c = super().costs_at(idx)
            return torch.where(idx % 2 == 1, torch.inf, c)  # odd samples: degenerate fits

    pf = ContactParticleFilter(n_particles=30, n_steps=4)
    idx0 = torch.arange(0, 60)[None]
    u = torch.rand(3, 1, generator=torch.Generator().manual_seed(1), dtype=D)
    out = pf.run(Holes([30.0]), idx0[:, :30], u, None)
    w = out.log_weights.exp()
    assert bool((out.indices % 2 == 0).all()) and math.isclose(float(w.sum()), 1.0)


def test_bad_configuration_and_draws():
    with pytest.raises(ValueError, match="n_particles"):
        ContactParticleFilter(n_particles=0, n_steps=3)
    with pytest.raises(ValueError, match="n_steps"):
        ContactParticleFilter(n_particles=3, n_steps=True)
    pf = ContactParticleFilter(n_particles=5, n_steps=3)
    idx0 = torch.zeros(1, 5, dtype=torch.long)
    with pytest.raises(ValueError, match="resample_u has 1 rows"):
        pf.run(GridModel([1.0]), idx0, torch.zeros(1, 1, dtype=D), None)
    with pytest.raises(ValueError, match="motion has 2 entries"):
        pf.run(GridModel([1.0]), idx0, torch.zeros(2, 1, dtype=D), motions(2, (1, 5)))

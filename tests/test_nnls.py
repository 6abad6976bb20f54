"""Tests for scope_torch.nnls (the batched general NNLS) and scope_torch.cone (the closed-form
friction-cone NNLS, checked against it and scipy).

Accuracy is judged against scipy.optimize.nnls on the whitened problem. scipy's *reported*
residual norm can itself be off on ill-conditioned problems, so the reference cost is scipy's
``x`` evaluated in long double, and so is ours. The error measure is

    rel = (cost(ours) - cost(scipy)) / (cost(scipy) + 1e-10 |W^1/2 b|^2)

i.e. relative error for every problem whose optimal cost is above 1e-10 of the weighted data
norm, and absolute error 1e-18 |W^1/2 b|^2 below that (where the cost of a floating-point
residual is itself only defined to that order). It is one-sided: on rank-deficient problems
scipy sometimes stops at a worse point (ours is then *better*, never worse); the cost we
report must also equal our own ``x``'s long-double cost to the same tolerance, and the KKT
tests certify optimality independently of scipy. Problems where scipy's ``x`` is built from
cancellations beyond double precision (``sum_j |x_j| |a_j| > 1e6 |b|``: on exactly
rank-deficient ``A`` it sometimes takes columns whose independence is rounding noise, with
``x ~ 1e13``, and "wins" in long double only by fitting that noise) are not held against us.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import scipy.optimize as so
import torch
from helpers import random_rotations
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torch.autograd import gradcheck

import scope_torch.cone as C
from scope_torch.cone import (
    cone_nnls,
    cone_nnls_from_frame,
    contact_wrench_basis,
    friction_cone_edges,
)
from scope_torch.nnls import nnls

D = torch.float64
RTOL = 1e-8


# ---------------------------------------------------------------------------------------------
# helpers


def whiten(A: torch.Tensor, b: torch.Tensor, W: torch.Tensor | None):
    if W is None:
        return A, b
    if W.shape[-1] == W.shape[-2] == b.shape[-1] and W.ndim == b.ndim + 1:
        L = torch.linalg.cholesky(W)
        return L.mT @ A, (L.mT @ b.unsqueeze(-1)).squeeze(-1)
    s = W.sqrt()
    return s.unsqueeze(-1) * A, s * b


def hp_cost(Aw: np.ndarray, bw: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Cost of ``x`` on the whitened problem, in long double."""
    A = Aw.astype(np.longdouble)
    r = np.einsum("bij,bj->bi", A, x.astype(np.longdouble)) - bw.astype(np.longdouble)
    return (r * r).sum(-1)


def scipy_reference(A: torch.Tensor, b: torch.Tensor, W: torch.Tensor | None = None):
    """scipy.optimize.nnls on every whitened problem; returns (x, hp cost, |W^1/2 b|^2)."""
    Aw, bw = whiten(A.double(), b.double(), None if W is None else W.double())
    Aw, bw = Aw.numpy(), bw.numpy()
    xs = np.stack([so.nnls(Aw[i], bw[i], maxiter=50 * Aw.shape[-1])[0] for i in range(len(bw))])
    return xs, hp_cost(Aw, bw, xs), (bw.astype(np.longdouble) ** 2).sum(-1), Aw, bw


def rel_err(cost: torch.Tensor, ref: np.ndarray, bnorm2: np.ndarray) -> np.ndarray:
    """Two-sided relative error of a reported cost (see the module docstring)."""
    c = cost.detach().double().numpy().astype(np.longdouble)
    return np.asarray(np.abs(c - ref) / (ref + 1e-10 * bnorm2 + 1e-300), dtype=np.float64)


def check_against_scipy(x, cost, A, b, W=None, rtol=RTOL, floor=1e-10) -> np.ndarray:
    """Assert: our x is never worse than scipy's, and our reported cost is our x's cost.
    Returns the two-sided error against scipy (for the problems where scipy is reliable)."""
    xs, ref, bn2, Aw, bw = scipy_reference(A, b, W)
    ours = hp_cost(Aw, bw, x.detach().double().reshape(len(bw), -1).numpy())
    den = ref + floor * bn2 + 1e-300
    worse = np.asarray((ours - ref) / den, dtype=np.float64)
    cancel = (np.abs(xs) * np.linalg.norm(Aw, axis=-2)).sum(-1) / (np.sqrt(bn2) + 1e-300)
    worse[cancel > 1e6] = 0.0  # scipy's x is rounding noise there (see the module docstring)
    assert worse.max() < rtol, f"worse than scipy by {worse.max():.2e}"
    honest = np.asarray(np.abs(cost.detach().double().reshape(-1).numpy() - ours) / den)
    assert honest.max() < rtol, f"reported cost off by {honest.max():.2e}"
    return np.asarray(np.abs(ours - ref) / den, dtype=np.float64)


def general_batch(g: torch.Generator, n_each: int = 400):
    """Mixed m=6, n=8 batch: random, rank-deficient, zero b, wild scales, all-zero optimum."""
    m, n = 6, 8
    parts_A, parts_b = [], []
    # random Gaussian
    parts_A.append(torch.randn(n_each, m, n, dtype=D, generator=g))
    parts_b.append(torch.randn(n_each, m, dtype=D, generator=g))
    # rank-deficient: A = U V^T of rank 1..5, plus duplicated and zero columns
    r = torch.randint(1, 6, (n_each,), generator=g)
    U = torch.randn(n_each, m, 5, dtype=D, generator=g)
    V = torch.randn(n_each, n, 5, dtype=D, generator=g)
    mask = (torch.arange(5)[None] < r[:, None]).to(D)
    A_lr = (U * mask[:, None]) @ V.mT
    A_lr[: n_each // 3, :, 3] = A_lr[: n_each // 3, :, 1]  # duplicate column
    A_lr[n_each // 3 : 2 * n_each // 3, :, 5] = 0.0  # zero column
    parts_A.append(A_lr)
    parts_b.append(torch.randn(n_each, m, dtype=D, generator=g))
    # b = 0
    parts_A.append(torch.randn(n_each, m, n, dtype=D, generator=g))
    parts_b.append(torch.zeros(n_each, m, dtype=D))
    # huge and tiny scales, per column and per problem (1e-6 .. 1e6)
    cs = 10 ** (12 * torch.rand(n_each, 1, n, dtype=D, generator=g) - 6)
    bs = 10 ** (12 * torch.rand(n_each, 1, dtype=D, generator=g) - 6)
    parts_A.append(torch.randn(n_each, m, n, dtype=D, generator=g) * cs)
    parts_b.append(torch.randn(n_each, m, dtype=D, generator=g) * bs)
    # b consistent with a sparse non-negative x (zero or tiny residual)
    A_c = torch.randn(n_each, m, n, dtype=D, generator=g)
    x0 = torch.rand(n_each, n, dtype=D, generator=g)
    x0 = x0 * (torch.rand(n_each, n, dtype=D, generator=g) < 0.4)
    parts_A.append(A_c)
    parts_b.append((A_c @ x0.unsqueeze(-1)).squeeze(-1))
    # optimum x = 0: positive A, negative b
    parts_A.append(torch.rand(n_each, m, n, dtype=D, generator=g))
    parts_b.append(-torch.rand(n_each, m, dtype=D, generator=g))
    A = torch.cat(parts_A)
    b = torch.cat(parts_b)
    W = 10 ** (8 * torch.rand(A.shape[0], m, dtype=D, generator=g) - 4)
    return A, b, W


def cone_batch(g: torch.Generator, B: int = 4000, batched_mu: bool = True):
    """Random contacts: rotations, points within +-0.1 m, mu in 0.2..1.5, weights 1e-4..1e4;
    wrenches consistent with the cone (interior, exact face, exact edge), near-consistent and
    random, over scales 1e-6..1e6."""
    R = random_rotations(B, g)
    p = (2 * torch.rand(B, 3, dtype=D, generator=g) - 1) * 0.1
    mu = 0.2 + 1.3 * torch.rand(B, dtype=D, generator=g)
    E = friction_cone_edges(mu, 8) if batched_mu else friction_cone_edges(0.7, 8, dtype=D)
    G = contact_wrench_basis(R, p)
    W = 10 ** (8 * torch.rand(B, 6, dtype=D, generator=g) - 4)
    scale = 10 ** (12 * torch.rand(B, 1, dtype=D, generator=g) - 6)
    w = torch.randn(B, 6, dtype=D, generator=g) * scale
    q = B // 5
    a = torch.rand(B, 8, dtype=D, generator=g)
    a_sparse = a * (torch.rand(B, 8, dtype=D, generator=g) < 0.5)
    i = torch.randint(0, 8, (B,), generator=g)
    a_face = torch.zeros(B, 8, dtype=D)
    a_face[torch.arange(B), i] = a[:, 0]
    a_face[torch.arange(B), (i + 1) % 8] = a[:, 1]
    a_edge = torch.zeros(B, 8, dtype=D)
    a_edge[torch.arange(B), i] = a[:, 2]
    GE = G @ E
    for k, al in enumerate((a_sparse, a_face, a_edge)):
        sl = slice(k * q, (k + 1) * q)
        w[sl] = (GE[sl] @ al[sl].unsqueeze(-1)).squeeze(-1) * scale[sl]
    w[3 * q : 4 * q] += 1e-4 * scale[3 * q : 4 * q] * torch.randn(q, 6, dtype=D, generator=g)
    return R, p, E, G, w, W


# ---------------------------------------------------------------------------------------------
# geometry helpers


def test_friction_cone_edges_formula_and_order():
    E = friction_cone_edges(0.5, 8, dtype=D)
    assert E.shape == (3, 8) and E.dtype == D
    th = 2 * math.pi * torch.arange(8, dtype=D) / 8
    ref = torch.stack((0.5 * torch.sin(th), 0.5 * torch.cos(th), -torch.ones(8, dtype=D)))
    torch.testing.assert_close(E, ref, atol=1e-15, rtol=0)
    assert E[0, 4] == 0.0 and E[1, 2] == 0.0  # exact zeros at multiples of pi/2
    # ordered around the cone: consecutive cross products all point the same way
    n = torch.linalg.cross(E.T, E.roll(-1, 1).T)
    assert bool(((n @ E.sum(1)) > 0).all()) or bool(((n @ E.sum(1)) < 0).all())
    Eb = friction_cone_edges(torch.tensor([0.3, 1.2], dtype=D), 5)
    assert Eb.shape == (2, 3, 5)
    torch.testing.assert_close(Eb[1], friction_cone_edges(1.2, 5, dtype=D))
    assert friction_cone_edges(0.4).dtype == torch.get_default_dtype()


@pytest.mark.parametrize("mu", [0.0, -1.0, float("nan")])
def test_friction_cone_edges_rejects_bad_mu(mu):
    with pytest.raises(ValueError, match="mu"):
        friction_cone_edges(mu, 8)
    with pytest.raises(ValueError, match="n_f"):
        friction_cone_edges(0.5, 0)


def test_contact_wrench_basis():
    g = torch.Generator().manual_seed(0)
    R = random_rotations(7, g)
    p = torch.randn(7, 3, dtype=D, generator=g)
    f = torch.randn(7, 3, dtype=D, generator=g)
    G = contact_wrench_basis(R, p)
    assert G.shape == (7, 6, 3)
    wrench = (G @ f.unsqueeze(-1)).squeeze(-1)
    Rf = (R @ f.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(wrench[:, :3], Rf)
    torch.testing.assert_close(wrench[:, 3:], torch.linalg.cross(p, Rf))
    assert contact_wrench_basis(R[0], p).shape == (7, 6, 3)  # broadcasting
    with pytest.raises(ValueError, match="R"):
        contact_wrench_basis(R[..., :2], p)
    with pytest.raises(ValueError, match="p"):
        contact_wrench_basis(R, p[..., :2])


# ---------------------------------------------------------------------------------------------
# general NNLS: values


def test_nnls_matches_scipy_mixed_batch():
    g = torch.Generator().manual_seed(1)
    A, b, W = general_batch(g)
    x, cost = nnls(A, b, W)
    assert x.shape == (A.shape[0], 8) and cost.shape == (A.shape[0],)
    assert bool((x >= 0).all())
    err = check_against_scipy(x, cost, A, b, W)
    # two-sided agreement everywhere except where scipy broke down (the rank-deficient block
    # holds the few problems where scipy's x is orders of magnitude worse)
    n_each = A.shape[0] // 6
    assert (err > RTOL).sum() <= 3 and bool((err[:n_each] < RTOL).all())
    assert bool((err[2 * n_each :] < RTOL).all())
    # the fitted vector (unique even where x is not) agrees where scipy is reliable
    xs, ref, bn2, Aw, bw = scipy_reference(A, b, W)
    fit = np.einsum("bij,bj->bi", Aw, x.numpy() - xs)
    ok = err < RTOL
    assert (np.linalg.norm(fit, axis=-1)[ok] <= 1e-6 * np.sqrt(bn2[ok].astype(float))).all()
    # degenerate blocks: b = 0 gives x = 0 exactly; the all-negative block gives x = 0
    n_each = A.shape[0] // 6
    assert bool((x[2 * n_each : 3 * n_each] == 0).all())
    assert bool((cost[2 * n_each : 3 * n_each] == 0).all())
    assert bool((x[5 * n_each :] == 0).all())


def test_nnls_all_positive_optimum_unique_x():
    g = torch.Generator().manual_seed(2)
    B, m, n = 1000, 8, 5
    A = torch.randn(B, m, n, dtype=D, generator=g)
    x0 = 0.5 + torch.rand(B, n, dtype=D, generator=g)
    b = (A @ x0.unsqueeze(-1)).squeeze(-1) + 1e-3 * torch.randn(B, m, dtype=D, generator=g)
    W = 10 ** (4 * torch.rand(B, m, dtype=D, generator=g) - 2)
    x, cost = nnls(A, b, W)
    assert bool((x > 0).all())
    xs, ref, bn2, _, _ = scipy_reference(A, b, W)
    assert rel_err(cost, ref, bn2).max() < RTOL
    np.testing.assert_allclose(x.numpy(), xs, rtol=1e-9, atol=1e-12)


def test_nnls_kkt_conditions():
    g = torch.Generator().manual_seed(3)
    A, b, W = general_batch(g, 200)
    x, _ = nnls(A, b, W)
    Aw, bw = whiten(A, b, W)
    r = (Aw @ x.unsqueeze(-1)).squeeze(-1) - bw
    grad = (Aw.mT @ r.unsqueeze(-1)).squeeze(-1)  # half the gradient of the cost
    scale = Aw.norm(dim=-2) * (bw.norm(dim=-1, keepdim=True) + (Aw @ x.unsqueeze(-1)).norm(dim=-2))
    tol = 1e-10 * scale + 1e-300
    assert bool((x >= 0).all())
    assert bool((grad >= -tol).all())  # dual feasibility
    assert bool(((x > 0) <= (grad.abs() <= tol)).all())  # complementarity


def test_nnls_full_weight_matches_whitened():
    g = torch.Generator().manual_seed(4)
    B = 500
    A = torch.randn(B, 6, 8, dtype=D, generator=g)
    b = torch.randn(B, 6, dtype=D, generator=g)
    S = torch.randn(B, 6, 6, dtype=D, generator=g)
    W = S @ S.mT + 0.1 * torch.eye(6, dtype=D)
    x, cost = nnls(A, b, W)
    check_against_scipy(x, cost, A, b, W)
    L = torch.linalg.cholesky(W)
    x2, cost2 = nnls(L.mT @ A, (L.mT @ b.unsqueeze(-1)).squeeze(-1))
    torch.testing.assert_close(cost, cost2, rtol=1e-9, atol=1e-12)


def test_nnls_broadcasting_and_small_shapes():
    g = torch.Generator().manual_seed(5)
    A = torch.randn(6, 8, dtype=D, generator=g)  # shared A
    b = torch.randn(4, 3, 6, dtype=D, generator=g)
    w = torch.rand(3, 1, dtype=D, generator=g).expand(3, 6) + 0.5
    x, cost = nnls(A, b, w)
    assert x.shape == (4, 3, 8) and cost.shape == (4, 3)
    x1, c1 = nnls(A.expand(4, 3, 6, 8), b, w.expand(4, 3, 6))
    torch.testing.assert_close(x, x1)
    torch.testing.assert_close(cost, c1)
    # unbatched, n = 1, m = 1, empty batch, A = 0
    x, c = nnls(A, b[0, 0])
    assert x.shape == (8,) and c.shape == ()
    x, c = nnls(torch.ones(3, 1, dtype=D), torch.tensor([1.0, 2.0, 6.0], dtype=D))
    torch.testing.assert_close(x, torch.tensor([3.0], dtype=D))
    torch.testing.assert_close(c, torch.tensor(14.0, dtype=D))
    x, c = nnls(torch.tensor([[2.0, -1.0]], dtype=D), torch.tensor([-3.0], dtype=D))
    torch.testing.assert_close(x, torch.tensor([0.0, 3.0], dtype=D))
    assert float(c) == 0.0
    x, c = nnls(torch.zeros(0, 6, 8, dtype=D), torch.zeros(0, 6, dtype=D))
    assert x.shape == (0, 8) and c.shape == (0,)
    x, c = nnls(torch.zeros(2, 6, 8, dtype=D), torch.ones(2, 6, dtype=D))
    assert bool((x == 0).all()) and torch.allclose(c, torch.full((2,), 6.0, dtype=D))


def test_nnls_float32():
    """float32 in, float32 out, solved in float64 inside: as good as scipy on the same
    (float32-rounded) data, up to the rounding of the outputs."""
    g = torch.Generator().manual_seed(6)
    A, b, W = (t.float() for t in general_batch(g, 300))
    # rounding to float32 makes the exactly rank-deficient block only *nearly* deficient
    # (column dependence ~1e-8): its exact optimum uses coefficients ~1e9, below the
    # normal-equation resolution of the dependence test (documented in nnls); leave it out
    keep = torch.cat((torch.arange(300), torch.arange(600, 1800)))
    A, b, W = A[keep], b[keep], W[keep]
    x32, c32 = nnls(A, b, W)
    assert x32.dtype == torch.float32 and c32.dtype == torch.float32
    assert bool((x32 >= 0).all())
    x64, c64 = nnls(A.double(), b.double(), W.double())  # checked against scipy elsewhere
    torch.testing.assert_close(x32, x64.float(), rtol=2e-7, atol=0)
    torch.testing.assert_close(c32, c64.float(), rtol=2e-7, atol=0)
    # and the float64 solve of the rounded data is as good as scipy's
    check_against_scipy(x64, c64, A.double(), b.double(), W.double())


def test_nnls_max_iter_warning():
    g = torch.Generator().manual_seed(7)
    A = torch.randn(50, 6, 8, dtype=D, generator=g)
    b = torch.randn(50, 6, dtype=D, generator=g)
    with pytest.warns(RuntimeWarning, match="did not reach the KKT point"):
        x, _ = nnls(A, b, max_iter=1)
    assert bool((x >= 0).all())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        nnls(A, b)


# ---------------------------------------------------------------------------------------------
# general NNLS: gradients


def test_nnls_gradcheck_diagonal_weight():
    g = torch.Generator().manual_seed(8)
    A = torch.randn(2, 6, 8, dtype=D, generator=g).requires_grad_()
    b = torch.randn(2, 6, dtype=D, generator=g).requires_grad_()
    w = (0.5 + torch.rand(2, 6, dtype=D, generator=g)).requires_grad_()
    supp = (nnls(A, b, w)[0] > 0).sum(-1)
    assert int(supp.min()) >= 1  # the active sets are nontrivial
    assert gradcheck(lambda A, b, w: nnls(A, b, w, check=False)[1], (A, b, w), atol=1e-6)
    assert gradcheck(lambda A, b, w: nnls(A, b, w, check=False)[0], (A, b, w), atol=1e-6)
    # a bigger batch, fast mode (random projections)
    A5 = torch.randn(7, 6, 8, dtype=D, generator=g).requires_grad_()
    b5 = torch.randn(7, 6, dtype=D, generator=g).requires_grad_()
    w5 = (0.5 + torch.rand(7, 6, dtype=D, generator=g)).requires_grad_()
    fn = lambda A, b, w: nnls(A, b, w, check=False)  # noqa: E731
    assert gradcheck(fn, (A5, b5, w5), atol=1e-6, fast_mode=True)


def test_nnls_gradcheck_full_weight():
    g = torch.Generator().manual_seed(9)
    A = torch.randn(2, 6, 8, dtype=D, generator=g).requires_grad_()
    b = torch.randn(2, 6, dtype=D, generator=g).requires_grad_()
    S = torch.randn(2, 6, 6, dtype=D, generator=g)
    W = (S @ S.mT + torch.eye(6, dtype=D)).requires_grad_()
    # finite differences perturb single entries (breaking symmetry): the solver uses the
    # symmetric part, so check=False
    assert gradcheck(lambda A, b, W: nnls(A, b, W, check=False)[1], (A, b, W), atol=1e-6)


def test_nnls_cost_gradient_is_envelope():
    g = torch.Generator().manual_seed(10)
    A = torch.randn(20, 6, 8, dtype=D, generator=g).requires_grad_()
    b = torch.randn(20, 6, dtype=D, generator=g).requires_grad_()
    w = (0.5 + torch.rand(20, 6, dtype=D, generator=g)).requires_grad_()
    x, cost = nnls(A, b, w)
    gA, gb, gw = torch.autograd.grad(cost.sum(), (A, b, w))
    r = (A @ x.unsqueeze(-1)).squeeze(-1) - b
    torch.testing.assert_close(gb, (-2 * w * r).detach())
    torch.testing.assert_close(gw, (r * r).detach())
    torch.testing.assert_close(gA, (2 * (w * r).unsqueeze(-1) * x.unsqueeze(-2)).detach())


# ---------------------------------------------------------------------------------------------
# cone NNLS: values


@pytest.mark.parametrize("batched_mu", [True, False])
def test_cone_nnls_matches_scipy_and_nnls(batched_mu):
    g = torch.Generator().manual_seed(11 + batched_mu)
    R, p, E, G, w, W = cone_batch(g, 4000, batched_mu)
    res = cone_nnls(G, E, w, W)
    assert res.alpha.shape == (4000, 8) and res.force.shape == (4000, 3)
    assert bool((res.alpha >= 0).all())
    torch.testing.assert_close(res.force, (E @ res.alpha.unsqueeze(-1)).squeeze(-1))
    GE = G @ E
    err = check_against_scipy(res.alpha, res.cost, GE, w, W)
    assert err.max() < RTOL, f"max rel err {err.max():.2e}"
    xs, ref, bn2, Aw, bw = scipy_reference(GE, w, W)
    # the optimal force is unique (G has full column rank): compare fitted wrenches
    Ws = W.sqrt().numpy()
    f_ref = (E @ torch.from_numpy(xs).unsqueeze(-1)).squeeze(-1)
    dfit = Ws * ((G @ (res.force - f_ref).unsqueeze(-1)).squeeze(-1)).numpy()
    assert (np.linalg.norm(dfit, axis=-1) <= 1e-6 * np.sqrt(bn2.astype(float)) + 1e-300).all()
    # agreement with the general solver
    x_nnls, c_nnls = nnls(GE, w, W)
    assert check_against_scipy(x_nnls, c_nnls, GE, w, W).max() < RTOL
    assert rel_err(c_nnls, ref, bn2).max() < RTOL
    if not batched_mu:
        r2 = cone_nnls_from_frame(R, p, E, w, W)
        assert check_against_scipy(r2.alpha, r2.cost, GE, w, W).max() < RTOL


def test_cone_nnls_kkt():
    g = torch.Generator().manual_seed(13)
    R, p, E, G, w, W = cone_batch(g, 2000, False)
    res = cone_nnls(G, E, w, W)
    r = w - (G @ res.force.unsqueeze(-1)).squeeze(-1)
    d = ((G @ E).mT @ (W * r).unsqueeze(-1)).squeeze(-1)  # E^T G^T W r
    en = (W.sqrt().unsqueeze(-1) * (G @ E)).norm(dim=-2)
    sc = (W * w * w).sum(-1, keepdim=True).sqrt()
    tol = 1e-10 * en * sc + 1e-300
    assert bool((d <= tol).all())  # no edge can reduce the cost
    assert bool(((res.alpha > 0) <= (d.abs() <= tol)).all())  # stationary on the support


def test_cone_nnls_interior_zero_residual_and_fan():
    g = torch.Generator().manual_seed(14)
    B = 500
    R = random_rotations(B, g)
    p = (2 * torch.rand(B, 3, dtype=D, generator=g) - 1) * 0.1
    E = friction_cone_edges(0.8, 8, dtype=D)
    G = contact_wrench_basis(R, p)
    W = 10 ** (4 * torch.rand(B, 6, dtype=D, generator=g) - 2)
    f_true = E @ (0.1 + torch.rand(B, 8, dtype=D, generator=g)).unsqueeze(-1)  # strictly inside
    w = (G @ f_true).squeeze(-1)
    res = cone_nnls(G, E, w, W)
    wn = (W * w * w).sum(-1)
    assert bool((res.cost <= 1e-24 * wn).all())
    torch.testing.assert_close(res.force, f_true.squeeze(-1), rtol=1e-10, atol=1e-12)
    # deterministic fan decomposition: support within {0, k, k+1}
    supp = res.alpha > 0
    assert bool(supp[:, 0].all())
    assert int(supp.sum(-1).max()) <= 3
    ks = supp[:, 1:].int().argmax(-1) + 1
    others = supp.clone()
    others[:, 0] = False
    others[torch.arange(B), ks] = False
    others[torch.arange(B), (ks + 1).clamp(max=7)] = False
    assert not bool(others.any())


def test_cone_nnls_apex_and_zero_wrench():
    E = friction_cone_edges(0.5, 8, dtype=D)
    G = torch.cat((torch.eye(3, dtype=D), torch.zeros(3, 3, dtype=D)))[None].repeat(3, 1, 1)
    w = torch.zeros(3, 6, dtype=D)
    w[0, 2] = 2.0  # pulling away from the surface: only the apex is feasible
    w[1, :3] = torch.tensor([0.0, 0.0, 1.0], dtype=D)
    W = torch.ones(3, 6, dtype=D)
    res = cone_nnls(G, E, w, W)
    assert bool((res.alpha[:3] == 0).all())
    torch.testing.assert_close(res.cost, (w * w).sum(-1))


def test_cone_nnls_exact_ties_symmetric():
    # M = I and f* on the symmetry axis of edge 0: faces (7, 0) and (0, 1) tie exactly
    E = friction_cone_edges(0.5, 8, dtype=D)
    G = torch.cat((torch.eye(3, dtype=D), torch.zeros(3, 3, dtype=D)))
    fs = torch.tensor([[0.0, 3.0, -1.0], [0.0, 0.5, -1.0], [0.0, 2.0, 0.0]], dtype=D)
    w = torch.cat((fs, torch.zeros(3, 3, dtype=D)), -1)
    res = cone_nnls(G, E, w, torch.ones(6, dtype=D))
    assert check_against_scipy(res.alpha, res.cost, (G @ E).expand(3, 6, 8), w).max() < RTOL
    assert int((res.alpha > 0).sum(-1).max()) <= 3


@pytest.mark.parametrize("n_f", [1, 2, 3, 4, 5, 16])
def test_cone_nnls_other_edge_counts(n_f):
    g = torch.Generator().manual_seed(20 + n_f)
    B = 800
    R = random_rotations(B, g)
    p = (2 * torch.rand(B, 3, dtype=D, generator=g) - 1) * 0.1
    E = friction_cone_edges(0.6, n_f, dtype=D)
    G = contact_wrench_basis(R, p)
    W = 10 ** (4 * torch.rand(B, 6, dtype=D, generator=g) - 2)
    w = torch.randn(B, 6, dtype=D, generator=g)
    w[: B // 2] = (G[: B // 2] @ E @ torch.rand(B // 2, n_f, 1, dtype=D, generator=g))[..., 0]
    res = cone_nnls(G, E, w, W)
    assert res.alpha.shape == (B, n_f)
    assert check_against_scipy(res.alpha, res.cost, G @ E, w, W).max() < RTOL


def test_cone_nnls_full_weight_and_broadcasting():
    g = torch.Generator().manual_seed(30)
    B, K = 40, 7
    R = random_rotations(B, g)
    p = (2 * torch.rand(B, 3, dtype=D, generator=g) - 1) * 0.1
    E = friction_cone_edges(0.9, 8, dtype=D)
    S = torch.randn(6, 6, dtype=D, generator=g)
    Wfull = S @ S.T + 0.5 * torch.eye(6, dtype=D)
    w = torch.randn(K, 6, dtype=D, generator=g)
    G = contact_wrench_basis(R, p)
    res = cone_nnls(G[:, None], E, w[None], Wfull)  # (B, 1) x (1, K) -> (B, K)
    assert res.cost.shape == (B, K) and res.alpha.shape == (B, K, 8)
    Gb = G[:, None].expand(B, K, 6, 3).reshape(-1, 6, 3)
    wb = w[None].expand(B, K, 6).reshape(-1, 6)
    err = check_against_scipy(res.alpha, res.cost, Gb @ E, wb, Wfull.expand(B * K, 6, 6))
    assert err.max() < RTOL
    rf = cone_nnls_from_frame(R[:, None], p[:, None], E, w[None], Wfull)
    torch.testing.assert_close(rf.cost, res.cost)
    # diagonal weight given as a full matrix gives the same answer
    wd = torch.rand(6, dtype=D, generator=g) + 0.1
    r1 = cone_nnls(G[:, None], E, w[None], wd)
    r2 = cone_nnls(G[:, None], E, w[None], torch.diag(wd))
    torch.testing.assert_close(r1.cost, r2.cost, rtol=1e-10, atol=1e-12)


def test_cone_nnls_float32():
    g = torch.Generator().manual_seed(31)
    R, p, E, G, w, W = cone_batch(g, 3000, False)
    W = 10 ** (4 * torch.rand(3000, 6, dtype=D, generator=g) - 2)
    w = w / (w.norm(dim=-1, keepdim=True) + 1e-300)
    r64 = cone_nnls(G, E, w, W)
    r32 = cone_nnls(G.float(), E.float(), w.float(), W.float())
    f32 = cone_nnls_from_frame(R.float(), p.float(), E.float(), w.float(), W.float())
    assert r32.cost.dtype == torch.float32 and bool((r32.alpha >= 0).all())
    wn = (W * w * w).sum(-1)
    for r in (r32, f32):
        err = (r.cost.double() - r64.cost).abs() / (r64.cost + 1e-6 * wn + 1e-300)
        assert float(err.max()) < 1e-3 and float(err.quantile(0.99)) < 1e-5


def test_cone_certificate_fallback_repairs_wrong_selection(monkeypatch):
    """If the closed-form selection were wrong, the KKT certificate sends the problem to the
    exact fallback: simulate by forcing the kernel to answer with the apex."""
    g = torch.Generator().manual_seed(32)
    R, p, E, G, w, W = cone_batch(g, 300, False)
    orig = C._cone_kernel

    def apex_kernel(X, K, Eb):
        alpha, ctx = orig(X, K, Eb)
        return torch.zeros_like(alpha), ctx

    monkeypatch.setattr(C, "_cone_kernel", apex_kernel)
    monkeypatch.setattr(C, "_cone_map", lambda ctx, v: torch.zeros(ctx["N"], v.shape[1]).to(v))
    calls = []
    fb = C._nnls_fallback
    monkeypatch.setattr(C, "_nnls_fallback", lambda *a: calls.append(len(a[0])) or fb(*a))
    res = cone_nnls(G, E, w, W)
    assert calls and calls[0] > 200
    assert check_against_scipy(res.alpha, res.cost, G @ E, w, W).max() < RTOL
    bad = cone_nnls(G, E, w, W, certify=False)  # without the certificate: the apex answer
    assert bool((bad.alpha == 0).all())


def test_cone_constants_cache_follows_inplace_edits():
    g = torch.Generator().manual_seed(33)
    R, p, _, G, w, W = cone_batch(g, 200, False)
    E = friction_cone_edges(0.4, 8, dtype=D)
    c1 = cone_nnls(G, E, w, W).cost
    with torch.no_grad():
        E[:2] *= 2.5  # now mu = 1.0
    c2 = cone_nnls(G, E, w, W).cost
    c3 = cone_nnls(G, friction_cone_edges(1.0, 8, dtype=D), w, W).cost
    torch.testing.assert_close(c2, c3)
    assert not torch.allclose(c1, c2)


# ---------------------------------------------------------------------------------------------
# cone NNLS: gradients


def _small_cone_problem(seed: int, B: int = 12):
    g = torch.Generator().manual_seed(seed)
    R = random_rotations(B, g)
    p = (2 * torch.rand(B, 3, dtype=D, generator=g) - 1) * 0.1
    E = friction_cone_edges(0.6, 8, dtype=D)
    G = contact_wrench_basis(R, p)
    w = torch.randn(B, 6, dtype=D, generator=g)
    a0 = torch.rand(B, 8, dtype=D, generator=g) * (torch.rand(B, 8, generator=g) < 0.3)
    w[:4] = (G[:4] @ E @ a0[:4, :, None])[..., 0] + 0.01 * torch.randn(4, 6, dtype=D, generator=g)
    W = 10 ** (2 * torch.rand(B, 6, dtype=D, generator=g) - 1)
    return R, p, E, G, w, W


def test_cone_nnls_gradcheck():
    R, p, E, G, w, W = _small_cone_problem(40)
    supp = (cone_nnls(G, E, w, W).alpha > 0).sum(-1)
    assert {0, 1, 2, 3} <= set(supp.tolist()) | {0}  # edges, faces and interior present
    G, w, W = (t.clone().requires_grad_() for t in (G, w, W))

    def cost(G, w, W):
        return cone_nnls(G, E, w, W, check=False).cost

    def force(G, w, W):
        return cone_nnls(G, E, w, W, check=False).force

    assert gradcheck(cost, (G, w, W), atol=1e-6)
    assert gradcheck(force, (G, w, W), atol=1e-6)
    Rg, pg = R.clone().requires_grad_(), p.clone().requires_grad_()
    assert gradcheck(
        lambda R, p, w, W: cone_nnls_from_frame(R, p, E, w, W, check=False).cost,
        (Rg, pg, w, W),
        atol=1e-6,
    )
    mu = torch.tensor(0.6, dtype=D, requires_grad=True)
    assert gradcheck(
        lambda mu: cone_nnls(G.detach(), friction_cone_edges(mu, 8), w.detach(), W.detach()).cost,
        (mu,),
        atol=1e-6,
    )


def test_cone_nnls_gradcheck_full_weight():
    R, p, E, G, w, W = _small_cone_problem(41, 5)
    S = torch.randn(5, 6, 6, dtype=D, generator=torch.Generator().manual_seed(0))
    Wf = (S @ S.mT + torch.eye(6, dtype=D)).requires_grad_()
    w = w.clone().requires_grad_()
    assert gradcheck(lambda w, Wf: cone_nnls(G, E, w, Wf, check=False).cost, (w, Wf), atol=1e-6)


def test_cone_cost_gradient_matches_nnls():
    R, p, E, G, w, W = _small_cone_problem(42, 30)
    tensors = [t.clone().requires_grad_() for t in (G, w, W)]
    g1 = torch.autograd.grad(cone_nnls(*tensors[:1], E, *tensors[1:]).cost.sum(), tensors)
    tensors2 = [t.clone().requires_grad_() for t in (G, w, W)]
    c2 = nnls(tensors2[0] @ E, tensors2[1], tensors2[2])[1]
    g2 = torch.autograd.grad(c2.sum(), tensors2)
    for a, b in zip(g1, g2, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# bad inputs


def test_bad_inputs_nnls():
    A = torch.randn(4, 6, 8, dtype=D)
    b = torch.randn(4, 6, dtype=D)
    with pytest.raises(ValueError, match="b must be"):
        nnls(A, b[:, :5])
    with pytest.raises(ValueError, match="A must be"):
        nnls(A[0, 0], b)
    with pytest.raises(ValueError, match="broadcast"):
        nnls(A, torch.randn(3, 6, dtype=D))
    with pytest.raises(ValueError, match="dtype"):
        nnls(A, b.float())
    with pytest.raises(ValueError, match="torch.Tensor"):
        nnls(A.numpy(), b)
    for name, bad in (("A", A.clone()), ("b", b.clone())):
        bad.view(-1)[3] = float("nan")
        args = (bad, b) if name == "A" else (A, bad)
        with pytest.raises(ValueError, match=f"{name} contains NaN or inf"):
            nnls(*args)
    Ainf = A.clone()
    Ainf[1, 2, 3] = float("inf")
    with pytest.raises(ValueError, match="A contains NaN or inf"):
        nnls(Ainf, b)
    nnls(Ainf, b, check=False)  # unchecked: no exception
    with pytest.raises(ValueError, match="strictly positive"):
        nnls(A, b, torch.zeros(4, 6, dtype=D))
    with pytest.raises(ValueError, match="weight contains NaN"):
        nnls(A, b, torch.full((4, 6), float("nan"), dtype=D))
    with pytest.raises(ValueError, match="weight must be"):
        nnls(A, b, torch.ones(4, 5, dtype=D))
    S = torch.randn(6, 6, dtype=D)
    with pytest.raises(ValueError, match="symmetric"):
        nnls(A, b, S + 10 * torch.eye(6, dtype=D))
    with pytest.raises(ValueError, match="positive definite"):
        nnls(A, b, -torch.eye(6, dtype=D))
    with pytest.raises(ValueError, match="weight_kind"):
        nnls(A, b, torch.ones(6, dtype=D), weight_kind="banana")


def test_bad_inputs_cone():
    g = torch.Generator().manual_seed(50)
    R, p, E, G, w, W = cone_batch(g, 10, False)
    with pytest.raises(ValueError, match="G must be"):
        cone_nnls(G[..., :2], E, w, W)
    with pytest.raises(ValueError, match="w must be"):
        cone_nnls(G, E, w[:, :5], W)
    with pytest.raises(ValueError, match="E must be"):
        cone_nnls(G, E[:2], w, W)
    with pytest.raises(ValueError, match="weight must be"):
        cone_nnls(G, E, w, W[:, :4])
    with pytest.raises(ValueError, match="broadcast"):
        cone_nnls(G, E, w[:7], W)
    with pytest.raises(ValueError, match="E has dtype"):
        cone_nnls(G, E.float(), w, W)
    with pytest.raises(ValueError, match="pointed convex cone"):
        cone_nnls(G, E[:, [0, 2, 1, 3, 4, 5, 6, 7]], w, W)  # not ordered
    with pytest.raises(ValueError, match="pointed convex cone"):
        cone_nnls(
            G,
            friction_cone_edges(torch.full((10,), 0.5, dtype=D), 8)[..., [1, 0, 2, 3, 4, 5, 6, 7]],
            w,
            W,
        )
    for name in ("G", "w", "weight", "E"):
        args = {"G": G.clone(), "E": E.clone(), "w": w.clone(), "weight": W.clone()}
        args[name].view(-1)[0] = float("nan")
        with pytest.raises(ValueError, match=f"{name} contains NaN or inf"):
            cone_nnls(args["G"], args["E"], args["w"], args["weight"])
    with pytest.raises(ValueError, match="strictly positive"):
        cone_nnls(G, E, w, -W)
    with pytest.raises(ValueError, match="positive definite"):
        cone_nnls(G, E, w, torch.diag(torch.tensor([1.0, 1, 1, 1, 1, -1], dtype=D)))
    with pytest.raises(ValueError, match="R must be"):
        cone_nnls_from_frame(R[..., :2], p, E, w, W)
    with pytest.raises(ValueError, match="p must be"):
        cone_nnls_from_frame(R, p[:, :2], E, w, W)
    with pytest.raises(ValueError, match="w must be"):
        cone_nnls_from_frame(R, p, E, w[:, :3], W)
    Rn = R.clone()
    Rn[0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="R contains NaN or inf"):
        cone_nnls_from_frame(Rn, p, E, w, W)
    cone_nnls_from_frame(Rn, p, E, w, W, check=False)  # unchecked: no exception


# ---------------------------------------------------------------------------------------------
# property tests


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    mu=st.floats(0.2, 1.5),
    n_f=st.integers(3, 10),
    log_w=st.floats(-4, 4),
)
def test_property_cone_optimal_against_feasible_points(seed, mu, n_f, log_w):
    g = torch.Generator().manual_seed(seed)
    B = 16
    R = random_rotations(B, g)
    p = (2 * torch.rand(B, 3, dtype=D, generator=g) - 1) * 0.1
    E = friction_cone_edges(mu, n_f, dtype=D)
    G = contact_wrench_basis(R, p)
    W = 10 ** (log_w + 2 * torch.rand(B, 6, dtype=D, generator=g) - 1)
    w = torch.randn(B, 6, dtype=D, generator=g)
    res = cone_nnls(G, E, w, W)
    # no random feasible alpha (nor a local perturbation of the solution) does better
    a = torch.rand(B, 64, n_f, dtype=D, generator=g) * 3
    a = torch.cat(
        (
            a,
            (
                res.alpha[:, None] * (1 + 0.01 * torch.randn(B, 64, n_f, dtype=D, generator=g))
            ).clamp_min(0),
        ),
        1,
    )
    r = w[:, None] - (G[:, None] @ E @ a.unsqueeze(-1)).squeeze(-1)
    c = (W[:, None] * r * r).sum(-1)
    wn = (W * w * w).sum(-1)
    assert bool((res.cost[:, None] <= c + 1e-12 * wn[:, None]).all())
    _, c_nnls = nnls(G @ E, w, W)
    assert bool(((res.cost - c_nnls).abs() <= 1e-8 * c_nnls + 1e-12 * wn).all())


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(1, 8), n=st.integers(1, 10))
def test_property_nnls_matches_scipy_any_shape(seed, m, n):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(20, m, n, dtype=D, generator=g)
    A = A * 10 ** (4 * torch.rand(20, 1, n, dtype=D, generator=g) - 2)
    b = torch.randn(20, m, dtype=D, generator=g)
    W = 10 ** (2 * torch.rand(20, m, dtype=D, generator=g) - 1)
    x, cost = nnls(A, b, W)
    assert bool((x >= 0).all())
    check_against_scipy(x, cost, A, b, W)


def test_cone_nnls_gram_matches_scipy():
    """The Gram (normal-equation) form used for CPFGrasp's cost tables, against scipy, on
    contacts as CPFGrasp sees them (points within 10 cm, force-torque sensor weights; the
    Gram form has no refinement step, so it is not meant for cond(M) ~ 1e8)."""
    g = torch.Generator().manual_seed(21)
    R, p, E, G, w, _ = cone_batch(g, 3000, False)
    W = torch.tensor([400.0, 400.0, 400.0, 2.5e5, 2.5e5, 2.5e5], dtype=D)
    W = W * 10 ** (torch.rand(3000, 6, dtype=D, generator=g) - 0.5)
    w = w / w.norm(dim=-1, keepdim=True) * 10 ** (2 * torch.rand(3000, 1, dtype=D, generator=g))
    GW = G.transpose(-1, -2) * W[..., None, :]
    M = GW @ G
    c = (GW @ w[..., None])[..., 0]
    X = torch.cat((M[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]], c), -1).T.contiguous()
    c0 = (W * w * w).sum(-1)
    alpha, force, cost = C.cone_nnls_gram(X, c0, E)
    assert bool((alpha >= 0).all())
    torch.testing.assert_close(force, E @ alpha)
    _, ref, bn2, _, _ = scipy_reference(G @ E, w, W)
    err = np.abs(cost.numpy() - ref) / (ref + 1e-10 * bn2)  # cancellation: ~eps c0 absolute
    assert err.max() < 1e-4, f"max rel err {err.max():.2e}"
    exact = cone_nnls_from_frame(R, p, E, w, W)
    torch.testing.assert_close(cost, exact.cost, rtol=1e-6, atol=1e-9 * float(bn2.max()))
    with pytest.raises(ValueError, match="X must be"):
        C.cone_nnls_gram(X[:6], c0, E)
    with pytest.raises(ValueError, match="c0 must be"):
        C.cone_nnls_gram(X, c0[:-1], E)
    with pytest.raises(ValueError, match="E must be"):
        C.cone_nnls_gram(X, c0, E[None])
    # float32 selection, float64 cost of the selected force: the error is second order in
    # the float32 rounding of alpha, ~eps32^2 |W^1/2 w|^2, and never below the optimum
    _, _, c32 = C.cone_nnls_gram(X, c0, E, select_dtype=torch.float32)
    assert c32.dtype == D
    gap = (c32.numpy() - ref) / bn2
    assert gap.min() > -1e-14 and gap.max() < 1e-11, (gap.min(), gap.max())


def test_friction_cone_owns_its_constants():
    """A FrictionCone builds its NNLS constants once per dtype (kept on the instance, no module
    cache) and gives the same solutions as the plain edge tensor, in float64 and float32."""
    from scope_torch.cone import FrictionCone, cone_nnls_gram

    cone = FrictionCone(0.4, 8, dtype=D)
    torch.testing.assert_close(cone.edges, friction_cone_edges(0.4, 8, dtype=D), rtol=0, atol=0)
    assert cone.consts() is cone.consts() and cone.consts(torch.float32) is not cone.consts()
    g = torch.Generator().manual_seed(3)
    R = random_rotations(50, g)
    p = 0.05 * torch.randn(50, 3, generator=g, dtype=D)
    w = torch.randn(50, 6, generator=g, dtype=D)
    W = torch.rand(50, 6, generator=g, dtype=D) + 0.5
    a = cone_nnls_from_frame(R, p, cone, w, W)
    b = cone_nnls_from_frame(R, p, cone.edges, w, W)
    torch.testing.assert_close(a.cost, b.cost, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(a.alpha, b.alpha, rtol=1e-10, atol=1e-12)
    c32 = cone.to(dtype=torch.float32)
    assert c32.dtype == torch.float32 and c32.edges.dtype == torch.float32
    X = torch.rand(9, 20, generator=g, dtype=D)
    X[:6] = torch.tensor([2.0, 0.1, 0.0, 1.5, 0.2, 1.0], dtype=D)[:, None]  # SPD Gram
    c0 = torch.full((20,), 10.0, dtype=D)
    for sd in (None, torch.float32):
        x1 = cone_nnls_gram(X, c0, cone, select_dtype=sd)
        x2 = cone_nnls_gram(X, c0, cone.edges, select_dtype=sd)
        torch.testing.assert_close(x1[2], x2[2], rtol=1e-12, atol=1e-12)

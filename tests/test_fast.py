"""scope_torch.fast: the fused C++ kernels against the eager path they replace.

* ``cone_fit`` against the certified eager solver ``cone.cone_nnls_from_frame`` (random
  CPFGrasp-like problems and constructed problems with a known optimum on each branch of the
  cone: interior, face, edge, apex), float64 and float32, and its input checks;
* ``cost_table`` against ``cpf_tables.cost_table`` and the exact per-sample fit;
* CPFGrasp (``cpf_filter``) and SCOPE with the kernels on and off: the same discrete decisions
  (particle indices, kept pose particles), continuous outputs equal to rounding;
* ``PointClusters.area_below`` (``area_below``) on and off, and against a query of every point;
* the fallback (``SCOPE_TORCH_FAST=0``, ``use_fast``, a failed build) and the thread rules.

Every comparison also checks, by spying on ``fast.call``, that the kernel really ran on the
fast side and did not run on the eager side: otherwise "fast equals eager" could compare the
eager path with itself. The kernel tests are skipped where the kernels cannot be built; the
fallback and thread tests run everywhere.
"""

import dataclasses
import math
import types
import warnings

import pytest
import torch
from helpers import random_rotations

import scope_torch as st
from scope_torch import fast, sim
from scope_torch import geometry as geo
from scope_torch.cone import FrictionCone, cone_nnls_from_frame, contact_wrench_basis
from scope_torch.cpf import CPFConfig, CPFDraws, CPFGrasp
from scope_torch.cpf_tables import cost_table, lockstep_tables
from scope_torch.losses import penetrated_area
from scope_torch.point_index import point_clusters

D = torch.float64
F = torch.float32
EPS32 = torch.finfo(F).eps

HAVE_KERNELS = fast.available()
needs_kernels = pytest.mark.skipif(
    not HAVE_KERNELS,
    reason=f"scope_torch.fast kernels unavailable ({fast.build_info()['error']}); "
    "the eager path is tested by the rest of the suite",
)
# an ATI-like sensor: 0.05 N and 0.002 N m standard deviations (the library's CPFGrasp setting)
ATI_VAR = torch.tensor([0.05, 0.05, 0.05, 0.002, 0.002, 0.002], dtype=D) ** 2


# ---------------------------------------------------------------------------------------------
# fixtures and helpers
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module", autouse=True)
def _one_thread(one_thread):
    """Eager small-tensor ops run single-threaded (the kernels switch to their own count)."""
    yield


@pytest.fixture(autouse=True)
def fast_state():
    """Save and restore the module's state (loaded kernels, use_fast override, thread count):
    tests below switch the fast path off, simulate a failed build and set thread counts."""
    saved = (dict(fast._state), fast._override[0], fast._threads[0])
    yield
    fast._state.clear()
    fast._state.update(saved[0])
    fast._override[0] = saved[1]
    fast._threads[0] = saved[2]


@pytest.fixture
def kernel_calls(monkeypatch):
    """The names of the kernels run through ``fast.call`` (cpf.py, cpf_tables.py, losses.py
    and ``fast.cone_fit`` all go through it), in order."""
    calls: list[str] = []
    real = fast.call

    def spy(name, *args):
        calls.append(name)
        return real(name, *args)

    monkeypatch.setattr(fast, "call", spy)
    return calls


@pytest.fixture(scope="module")
def events3():
    return sim.sample_dual_arm_events(3, seed=20)


@pytest.fixture(scope="module")
def events3_f32(events3):
    return events3.to(F)  # converted once: the objects' tables are built once per model


def hypotheses(obj, n, seed, dtype=D, spread=(0.005, 0.005, 0.1)):
    """``(n, 4, 4)`` pose hypotheses: the nominal grasp moved by random in-plane (x, z, theta)
    offsets, as SCOPE's pose particles are."""
    g = torch.Generator().manual_seed(seed)
    xzt = (2 * torch.rand(n, 3, generator=g, dtype=D) - 1) * torch.tensor(spread, dtype=D)
    T = geo.se2_to_matrix(xzt) @ torch.as_tensor(obj.T_ee_obj_nominal, dtype=D)
    return T.to(dtype)


def both_paths(calls, kernels, fn):
    """``(fn() with the kernels, fn() without)``, checking that every kernel named in
    ``kernels`` ran on the fast side and none on the eager side."""
    calls.clear()
    with fast.use_fast(True):
        a = fn()
    for kernel in (kernels,) if isinstance(kernels, str) else kernels:
        assert kernel in calls, f"the fast run did not use the {kernel} kernel: {calls}"
    calls.clear()
    with fast.use_fast(False):
        b = fn()
    assert calls == [], f"the eager run used kernels: {calls}"
    return a, b


def cpf_problems(n, seed):
    """Random friction-cone problems built like CPFGrasp's: a contact frame R and a point p
    (~5 cm) in the hand frame, the wrench of a ~5 N force at that point plus sensor noise, and
    the inverse sensor variances (scaled per problem) as the diagonal weight."""
    g = torch.Generator().manual_seed(seed)
    R = random_rotations(n, g)
    p = 0.05 * torch.randn(n, 3, generator=g, dtype=D)
    W = (1.0 / ATI_VAR) * torch.exp(0.5 * torch.randn(n, 6, generator=g, dtype=D))
    f = 5.0 * torch.randn(n, 3, generator=g, dtype=D)
    noise = 3.0 * ATI_VAR.sqrt() * torch.randn(n, 6, generator=g, dtype=D)
    w = (contact_wrench_basis(R, p) @ f[..., None])[..., 0] + noise
    return R, p, w, W


# ---------------------------------------------------------------------------------------------
# 1. cone_fit against the certified eager solver
# ---------------------------------------------------------------------------------------------
@needs_kernels
def test_cone_fit_matches_the_certified_solver_on_random_problems(kernel_calls):
    """4000 random CPFGrasp-like problems in float64.

    Tolerances: both solve the same convex QP (unique optimum, M = G^T W G positive definite)
    by the same closed-form candidates; they differ in float64 rounding only (operation order,
    and the eager solver's refinement step). cond(M) is <= ~1e2 for these problems, so forces
    differ by ~eps * cond * |f| ~ 1e-13 |f| and costs (evaluated from the residual) by ~eps *
    w^T W w ~ 1e-12 absolute (measured: 3e-14 relative cost, 1e-13 relative force). 1e-9 leaves
    four orders of magnitude, while the wrong candidate (face instead of edge, ...) would
    change the cost at O(1) relative."""
    R, p, w, W = cpf_problems(4000, seed=0)
    cone = FrictionCone(0.4, 8, dtype=D)
    ref = cone_nnls_from_frame(R, p, cone, w, W)  # eager, certified (exact fallback if needed)
    force, cost = fast.cone_fit(R, p, cone, w, W)
    assert kernel_calls == ["cone_fit_frames"]
    assert force.shape == (4000, 3) and cost.shape == (4000,)
    assert force.dtype == cost.dtype == D
    support = (ref.alpha > 0).sum(-1)  # 0 apex, 1 edge, 2 face, >= 3 interior
    counts = torch.bincount(support.clamp(max=3), minlength=4)
    assert bool((counts > 50).all()), f"every branch must be exercised: {counts.tolist()}"
    tol_c = 1e-9 * ref.cost.clamp(min=1.0)
    assert bool(((cost - ref.cost).abs() <= tol_c).all()), float((cost - ref.cost).abs().max())
    err_f = (force - ref.force).norm(dim=-1)
    assert bool((err_f <= 1e-9 * ref.force.norm(dim=-1)).all()), float(err_f.max())
    apex = support == 0
    assert bool((force[apex] == 0).all())  # the apex is exactly zero in both


def _constructed(kind, n, seed):
    """Problems whose optimum ``f_opt`` is known and lies on the cone's ``kind`` branch.

    The QP is min_f (w - G f)^T W (w - G f) over the cone; with M = G^T W G and c = G^T W w its
    KKT conditions at f are: g = c - M f satisfies e_i . g <= 0 for every edge, with equality
    on f's support. So pick f on the branch and a slack g that is zero (interior), the
    outward normal of f's face (face), a vector orthogonal to f's edge and negative on the
    others (edge), or the outward cone axis (apex: the wrench pulls the object away from the
    surface, and the best push is none), set c = M f + g and w = G M^-1 c, plus a component
    W-orthogonal to range(G) (it changes the cost, not the optimum)."""
    g = torch.Generator().manual_seed(seed)
    cone = FrictionCone(0.4, 8, dtype=D)
    E, nrm, nf = cone.edges, cone.consts(D)["nrm"], cone.edges.shape[1]
    R = random_rotations(n, g)
    p = 0.05 * torch.randn(n, 3, generator=g, dtype=D)
    W = (1.0 / ATI_VAR) * torch.exp(0.5 * torch.randn(n, 6, generator=g, dtype=D))
    G = contact_wrench_basis(R, p)
    M = G.transpose(-1, -2) @ (W[..., None] * G)
    j = torch.randint(nf, (n,), generator=g)
    mag = 1.0 + 4.0 * torch.rand(n, 1, generator=g, dtype=D)  # 1..5 N
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=D).expand(n, 3)  # outward normal, contact frame
    if kind == "interior":
        f = (E @ (0.1 + torch.rand(n, nf, 1, generator=g, dtype=D)))[..., 0]
        slack = torch.zeros(n, 3, dtype=D)
    elif kind == "face":
        a = 0.1 + torch.rand(n, 2, generator=g, dtype=D)
        f = a[:, :1] * E.T[j] + a[:, 1:] * E.T[(j + 1) % nf]
        slack = -nrm.T[j] / nrm.T[j].norm(dim=-1, keepdim=True)
    elif kind == "edge":
        e = E.T[j]
        f = e.clone()
        slack = axis - (e * axis).sum(-1, keepdim=True) / (e * e).sum(-1, keepdim=True) * e
        slack = slack / slack.norm(dim=-1, keepdim=True)
    else:
        f = torch.zeros(n, 3, dtype=D)
        slack = axis
    f = f / f.norm(dim=-1, keepdim=True).clamp(min=1e-300) * mag
    lam = 50.0 * (0.5 + torch.rand(n, 1, generator=g, dtype=D))  # slack size, units of c
    c = (M @ f[..., None])[..., 0] + lam * slack
    w = (G @ torch.linalg.solve(M, c[..., None]))[..., 0]
    z = ATI_VAR.sqrt() * torch.randn(n, 6, generator=g, dtype=D)
    z = z - (G @ torch.linalg.solve(M, G.transpose(-1, -2) @ (W * z)[..., None]))[..., 0]
    w = w + z
    r = w - (G @ f[..., None])[..., 0]
    return R, p, w, W, cone, f, (W * r * r).sum(-1)


@needs_kernels
@pytest.mark.parametrize("kind,support", [("interior", 3), ("face", 2), ("edge", 1), ("apex", 0)])
def test_cone_fit_hits_each_branch_of_the_cone(kind, support):
    """Constructed problems with a known optimum on each branch: the eager solver's support
    confirms the branch; the kernel's force and cost equal the known optimum and the eager
    solver's (same rounding-level tolerances as above; measured <= 4.1e-14 N from the known
    optimum, <= 3.5e-14 relative cost)."""
    R, p, w, W, cone, f_opt, cost_opt = _constructed(kind, 200, seed=1)
    ref = cone_nnls_from_frame(R, p, cone, w, W)
    assert bool(((ref.alpha > 0).sum(-1) == support).all()), kind
    force, cost = fast.cone_fit(R, p, cone, w, W)
    scale_f = f_opt.norm(dim=-1, keepdim=True).clamp(min=1.0)
    torch.testing.assert_close(force / scale_f, f_opt / scale_f, rtol=0, atol=1e-9)
    torch.testing.assert_close(force / scale_f, ref.force / scale_f, rtol=0, atol=1e-9)
    torch.testing.assert_close(cost, cost_opt, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(cost, ref.cost, rtol=1e-9, atol=1e-9)
    # not a comparison of zeros: the z component costs (a weighted chi-square with 3 degrees of
    # freedom, so one of 200 problems can fall to ~0.02; 1e-3 is 1e6 x the atol above)
    assert bool((cost > 1e-3).all())
    if kind == "apex":
        assert bool((force == 0).all())
        torch.testing.assert_close(cost, (W * w * w).sum(-1), rtol=1e-12, atol=0)


@needs_kernels
def test_cone_fit_float32():
    """float32 kernel against the float64 solution of the same (float32-rounded) problems.

    The cost is a weighted residual norm: rounding the residual's terms costs ~eps32 *
    |W^1/2 w|^2 absolute (measured <= 1.6e-7 w^T W w ~ 1.3 eps32 w^T W w), so the tolerance is
    64 eps32 w^T W w. Forces carry ~eps32 cond(M) |f| (cond <= ~1e2; measured 4.1e-5 relative
    to max(|f|, 1e-3 N), 1.5e-4 N absolute): 1e-3 (|f| + 1 N)."""
    R, p, w, W = (t.to(F) for t in cpf_problems(2000, seed=2))
    cone32 = FrictionCone(0.4, 8, dtype=F)
    force, cost = fast.cone_fit(R, p, cone32, w, W)
    assert force.dtype == cost.dtype == F
    ref = cone_nnls_from_frame(
        *(t.to(D) for t in (R, p)), FrictionCone(0.4, 8, dtype=D), w.to(D), W.to(D)
    )
    wWw = (W.to(D) * w.to(D) ** 2).sum(-1)
    err_c = (cost.to(D) - ref.cost).abs()
    assert bool((err_c <= 64 * EPS32 * wWw).all()), float((err_c / (EPS32 * wWw)).max())
    err_f = (force.to(D) - ref.force).norm(dim=-1)
    assert bool((err_f <= 1e-3 * (ref.force.norm(dim=-1) + 1.0)).all()), float(err_f.max())


@needs_kernels
def test_cone_fit_broadcasts_and_keeps_the_batch_shape():
    R, p, w, W = cpf_problems(24, seed=3)
    cone = FrictionCone(0.4, 8, dtype=D)
    # a shared wrench and weight broadcast against a (4, 6) batch of contacts
    f1, c1 = fast.cone_fit(R.reshape(4, 6, 3, 3), p.reshape(4, 6, 3), cone, w[0], W[0])
    f2, c2 = fast.cone_fit(R, p, cone, w[0].expand(24, 6), W[0].expand(24, 6))
    assert f1.shape == (4, 6, 3) and c1.shape == (4, 6)
    assert torch.equal(f1.reshape(24, 3), f2) and torch.equal(c1.reshape(24), c2)
    f0, c0 = fast.cone_fit(R[5], p[5], cone, w[5], W[5])  # no batch dimension
    assert f0.shape == (3,) and c0.shape == ()
    assert torch.equal(f0, fast.cone_fit(R, p, cone, w, W)[0][5])
    fe, ce = fast.cone_fit(R[:0], p[:0], cone, w[:0], W[:0])  # an empty batch
    assert fe.shape == (0, 3) and ce.shape == (0,)
    # a float32 cone serves float64 problems: its constants are taken in R's dtype (from its
    # float32-rounded edges, a cone ~1e-8 away: hence 1e-6)
    c64 = fast.cone_fit(R, p, cone, w, W)[1]
    c32 = fast.cone_fit(R, p, FrictionCone(0.4, 8, dtype=F), w, W)[1]
    assert c32.dtype == D
    torch.testing.assert_close(c32, c64, rtol=1e-6, atol=1e-6)


@needs_kernels
def test_cone_fit_bad_input():
    R, p, w, W = cpf_problems(5, seed=4)
    cone = FrictionCone(0.4, 8, dtype=D)
    with pytest.raises(ValueError, match=r"R must have shape \(\.\.\., 3, 3\)"):
        fast.cone_fit(R[..., :2], p, cone, w, W)
    with pytest.raises(ValueError, match=r"p must have shape \(\.\.\., 3\)"):
        fast.cone_fit(R, p[..., :2], cone, w, W)
    with pytest.raises(ValueError, match=r"w must have shape \(\.\.\., 6\)"):
        fast.cone_fit(R, p, cone, w[..., :5], W)
    with pytest.raises(ValueError, match=r"weight must have shape \(\.\.\., 6\)"):
        fast.cone_fit(R, p, cone, w, W[..., None])
    with pytest.raises(ValueError, match="use one dtype"):
        fast.cone_fit(R, p.float(), cone, w, W)
    with pytest.raises(ValueError, match="CPU float32/float64"):
        fast.cone_fit(R, p, cone, w.long(), W)
    with pytest.raises(ValueError, match="do not broadcast"):
        fast.cone_fit(R, p[:3], cone, w, W)
    with pytest.raises(TypeError, match="FrictionCone"):
        fast.cone_fit(R, p, cone.edges, w, W)  # plain edges are not accepted here
    with pytest.raises(TypeError, match="w must be a torch.Tensor"):
        fast.cone_fit(R, p, cone, w.tolist(), W)
    w_nan = w.clone()
    w_nan[0, 2] = float("nan")
    with pytest.raises(ValueError, match="w contains NaN"):
        fast.cone_fit(R, p, cone, w_nan, W)
    with pytest.raises(ValueError, match="weight must be positive"):
        fast.cone_fit(R, p, cone, w, -W)


@needs_kernels
def test_cost_table_kernel_matches_the_cost_table_and_the_exact_fit(events3):
    """The kernel's (hypotheses x samples) QP costs against cpf_tables.cost_table (object-frame Gram
    form, float32 candidate selection and float64 costs: ~1e-10 by its docstring, measured
    9.5e-12 relative), CPFGrasp.best_costs and the exact per-sample fit (measured 1.6e-15)."""
    m = events3[0].tool
    obj = m.object
    tab = lockstep_tables([obj], True)
    pts, frames = tab["points"], tab["frames"]
    H = 8
    T = hypotheses(obj, H, seed=0, spread=(0.01, 0.01, 0.3))
    cone = FrictionCone(0.4, 8, dtype=D)
    K = cone.consts(D)
    w = m.wrench.expand(H, 6)
    W = (1.0 / torch.diagonal(m.wrench_cov)).expand(H, 6)
    got = fast.call(
        "cost_table",
        pts.contiguous(),
        frames.contiguous(),
        K["E"].contiguous(),
        K["nrm"].contiguous(),
        T[:, :3, :3].reshape(H, 9).contiguous(),
        T[:, :3, 3].contiguous(),
        w.contiguous(),
        W.contiguous(),
    )
    assert got.shape == (H, pts.shape[0])
    with fast.use_fast(False):  # (cost_table and best_costs use this kernel when enabled)
        table = cost_table(tab, T[:, None], w[:, None], W[:, None], cone, 1)
        best = CPFGrasp(CPFConfig(mu=0.4)).best_costs(m, T)
    torch.testing.assert_close(got, table, rtol=1e-9, atol=1e-9)
    R = T[:, None, :3, :3] @ frames
    r = (T[:, None, :3, :3] @ pts[..., None])[..., 0] + T[:, None, :3, 3]
    exact = cone_nnls_from_frame(R, r, cone, w[:, None], W[:, None]).cost
    torch.testing.assert_close(got, exact, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(got.amin(-1), best, rtol=1e-9, atol=1e-9)
    with fast.use_fast(True):  # and the library's own fused call
        torch.testing.assert_close(
            CPFGrasp(CPFConfig(mu=0.4)).best_costs(m, T), best, rtol=1e-9, atol=1e-9
        )


# ---------------------------------------------------------------------------------------------
# 2. CPFGrasp and SCOPE: identical decisions
# ---------------------------------------------------------------------------------------------
CPF_CONFIGS = {
    "default": CPFConfig(),  # 40 particles, 10 steps, mu 0.8, cost table in the eager path
    "scope": CPFConfig(n_particles=20, n_steps=30, mu=0.4),  # SCOPE's CPFGrasp
    "particles": CPFConfig(n_particles=20, n_steps=30, mu=0.4, evaluate="particles"),
    "scored": CPFConfig(n_steps=8, init="scored"),
    "no_motion": CPFConfig(n_particles=16, n_steps=6, step_size=0.0),
}


def assert_same_beliefs(a, b, rtol=1e-9, atol=1e-9):
    """Identical particles (indices, hence points: the same eager ops compute them from the
    indices), continuous outputs within the tolerance."""
    assert torch.equal(a.indices, b.indices)
    assert torch.equal(a.points_obj, b.points_obj)
    assert torch.equal(a.points_world, b.points_world)
    for f in ("forces_contact", "forces_world", "costs", "log_weights"):
        torch.testing.assert_close(getattr(a, f), getattr(b, f), rtol=rtol, atol=atol, msg=f)


@needs_kernels
@pytest.mark.parametrize("name", list(CPF_CONFIGS))
def test_cpf_decisions_are_identical_in_float64(name, events3, kernel_calls):
    """CPFGrasp with the kernels on and off, on three events, 12 pose hypotheses per object:
    run_many (poker and tool in lock-step) and run (one object, hypotheses (H, 4, 4)).

    Indices must be exactly equal (the discrete decisions: resampling picks and snaps).
    Costs, forces and log-weights: within 1e-9 relative to max(1, |x|); they come from the
    same QPs solved with different float64 rounding (see the cone_fit test): measured over
    these runs <= 2.3e-14 (costs), 1.1e-14 (log-weights), 1.6e-14 (forces) relative to
    max(1, |x|)."""
    cpf = CPFGrasp(CPF_CONFIGS[name])
    for s in range(3):
        ev = events3[s]
        Tp = hypotheses(ev.poker.object, 12, seed=s)
        Tt = hypotheses(ev.tool.object, 12, seed=100 + s)

        def lockstep(ev=ev, Tp=Tp, Tt=Tt, s=s):
            g = torch.Generator().manual_seed(s)
            return cpf.run_many([ev.poker, ev.tool], T_ee_obj=[Tp, Tt], generator=g)

        a, b = both_paths(kernel_calls, "cpf_filter", lockstep)
        assert a[0].indices.shape == (12, cpf.config.n_particles)
        for x, y in zip(a, b, strict=True):
            assert_same_beliefs(x, y)

        def single(ev=ev, Tt=Tt, s=s):
            return cpf.run(ev.tool, T_ee_obj=Tt, generator=torch.Generator().manual_seed(s))

        x, y = both_paths(kernel_calls, "cpf_filter", single)
        assert_same_beliefs(x, y)


@needs_kernels
def test_cpf_in_float32(events3_f32, kernel_calls):
    """float32: both paths round differently (the kernel solves every particle's QP, the eager
    path looks costs up in a table; log-weights differ by ~1e-4 at costs ~1e4), so a resampling
    pick near a cdf boundary can flip: measured on 3000 (hypothesis, object) rows, 3 rows
    ended with different particles (0 of 3000 in float64); on these seeds none did. Rows with
    equal indices must have equal points and costs within 64 eps32 w^T W w (as for cone_fit;
    measured <= 2.4 eps32 w^T W w over 50 hypotheses x 6 events, ~1e-5 relative to the
    cost); at least 90% of the rows must agree."""
    cpf = CPFGrasp(CPF_CONFIGS["scope"])
    rows = agree = 0
    for s in range(3):
        ev = events3_f32[s]
        Tp = hypotheses(ev.poker.object, 12, seed=s, dtype=F)
        Tt = hypotheses(ev.tool.object, 12, seed=100 + s, dtype=F)

        def lockstep(ev=ev, Tp=Tp, Tt=Tt, s=s):
            g = torch.Generator().manual_seed(s)
            return cpf.run_many([ev.poker, ev.tool], T_ee_obj=[Tp, Tt], generator=g)

        a, b = both_paths(kernel_calls, "cpf_filter", lockstep)
        for x, y, m in zip(a, b, (ev.poker, ev.tool), strict=True):
            assert x.costs.dtype == F and bool(torch.isfinite(x.costs).all())
            same = (x.indices == y.indices).all(-1)  # (12,)
            rows, agree = rows + same.numel(), agree + int(same.sum())
            wWw = float((m.wrench.double() ** 2 / torch.diagonal(m.wrench_cov).double()).sum())
            tol = 64 * EPS32 * wWw
            assert torch.equal(x.points_world[same], y.points_world[same])
            err = (x.costs[same].double() - y.costs[same].double()).abs()
            assert bool((err <= tol).all()), (float(err.max()), tol)
            # forces carry ~eps32 cond(M) |f*|; poor hypotheses give ill-conditioned fits
            # (measured up to 7e-4 (|f| + 1 N) over 50 hypotheses x 6 events; 7e-6 here)
            torch.testing.assert_close(
                x.forces_world[same], y.forces_world[same], rtol=1e-2, atol=1e-2
            )
            # log w = spread * cost / qp_scale - logsumexp: shifts by <= 2 * 0.05 * tol
            dlw = (x.log_weights[same].double() - y.log_weights[same].double()).abs()
            assert bool((dlw <= 0.1 * tol + 1e-5 * y.log_weights[same].abs()).all())
    assert agree >= 0.9 * rows, (agree, rows)


@needs_kernels
@pytest.mark.filterwarnings("ignore:Converting a tensor with requires_grad")
def test_history_and_gradients_use_the_eager_path(events3, kernel_calls):
    """record_history=True and hypotheses that need gradients are served by the eager path
    (the kernel records no steps and has no autograd), with the fast run's final particles."""
    ev = events3[1]
    T = hypotheses(ev.tool.object, 6, seed=7)
    cfg = CPF_CONFIGS["scope"]
    with fast.use_fast(True):
        kernel_calls.clear()
        ref = CPFGrasp(cfg).run(ev.tool, T_ee_obj=T, generator=torch.Generator().manual_seed(1))
        assert kernel_calls == ["cpf_filter"]
        kernel_calls.clear()
        hist_cfg = dataclasses.replace(cfg, record_history=True)
        hist = CPFGrasp(hist_cfg).run(
            ev.tool, T_ee_obj=T, generator=torch.Generator().manual_seed(1)
        )
        assert "cpf_filter" not in kernel_calls  # (the cost table may use its kernel)
        assert hist.history is not None and len(hist.history) == cfg.n_steps
        assert torch.equal(hist.indices, ref.indices)
        assert torch.equal(hist.history[-1]["indices"], ref.indices)
        torch.testing.assert_close(hist.costs, ref.costs, rtol=1e-9, atol=1e-9)
        Tg = T.clone().requires_grad_(True)
        kernel_calls.clear()
        grad = CPFGrasp(cfg).run(ev.tool, T_ee_obj=Tg, generator=torch.Generator().manual_seed(1))
        assert kernel_calls == []  # no kernel at all: none has autograd
        assert torch.equal(grad.indices, ref.indices)
        grad.costs.sum().backward()
        assert Tg.grad is not None and bool(torch.isfinite(Tg.grad).all())


def assert_same_scope(a, b, rtol=1e-9, atol=1e-9):
    """SCOPE runs: the kept pose particles of every iteration exactly equal (the discrete
    decisions of SCOPE and of its CPFGrasp calls), scores and N_PP within the tolerance."""
    assert len(a.history) == len(b.history)
    for ha, hb in zip(a.history, b.history, strict=True):
        for k in ("xzt_poker", "xzt_tool"):
            assert torch.equal(ha[k], hb[k]), k
        torch.testing.assert_close(ha["score"], hb["score"], rtol=rtol, atol=atol)
        torch.testing.assert_close(ha["n_pp"], hb["n_pp"], rtol=rtol, atol=atol)
    for k in ("poker", "tool"):
        assert torch.equal(a.poses[k].xzt, b.poses[k].xzt)
        assert_same_beliefs(a.contacts[k], b.contacts[k], rtol, atol)


@needs_kernels
def test_scope_decisions_are_identical(events3, kernel_calls):
    """Scope(ScopeConfig()) on and off: three seeds of one event and a run_batch of three
    events. Scores are sums of the pair losses computed from the (equal to rounding) CPF
    outputs: measured <= 2.3e-15 relative; N_PP equal (measured exactly)."""
    ev = events3[0]
    both = ("cpf_filter", "area_below")
    for s in (0, 1, 2):
        a, b = both_paths(
            kernel_calls, both, lambda s=s: st.Scope(st.ScopeConfig()).run(ev, seed=s)
        )
        assert_same_scope(a, b)
    a, b = both_paths(
        kernel_calls, both, lambda: st.Scope(st.ScopeConfig()).run_batch(events3, seed=0)
    )
    assert a.history[0]["xzt_tool"].shape[0] == 3
    assert_same_scope(a, b)
    assert any(bool((h["n_pp"] > 0).any()) for h in b.history)  # penetration did occur


@needs_kernels
def test_scope_two_touches_are_identical(kernel_calls):
    """Memory over two touches of one grasp (run_sequence, n_os=2): the stacked scoring
    goes through the same kernels."""
    evs = sim.sample_dual_arm_events(
        2, seed=50, tool_spread=(0.0, 0.0, 0.0), poker_spread=(0.0, 0.0, 0.0)
    )
    touches = [evs[0], evs[1]]
    a, b = both_paths(
        kernel_calls,
        ("cpf_filter", "area_below"),
        lambda: st.Scope(st.ScopeConfig(n_os=2)).run_sequence(touches, seed=1),
    )
    assert len(a.events) == 2
    assert_same_scope(a, b)


@needs_kernels
def test_scope_in_float32(events3_f32, kernel_calls):
    """float32 SCOPE runs on the fast path. Where no CPF decision flipped (measured: none on
    this seed; see test_cpf_in_float32 for why one can) the kept particles are equal and the
    scores agree to float32 rounding (measured 1.2e-6 relative); in any case the estimate is
    finite and the final scores are within 1e-3 relative."""
    ev = events3_f32[0]
    a, b = both_paths(
        kernel_calls, "cpf_filter", lambda: st.Scope(st.ScopeConfig()).run(ev, seed=0)
    )
    assert a.history[-1]["score"].dtype == F
    for k in ("poker", "tool"):
        assert bool(torch.isfinite(a.estimate()[k]).all())
    same = all(
        torch.equal(ha[k], hb[k])
        for ha, hb in zip(a.history, b.history, strict=True)
        for k in ("xzt_poker", "xzt_tool")
    )
    if same:
        for ha, hb in zip(a.history, b.history, strict=True):
            torch.testing.assert_close(ha["score"], hb["score"], rtol=1e-4, atol=1e-4)
    else:
        torch.testing.assert_close(
            a.history[-1]["score"].min(), b.history[-1]["score"].min(), rtol=1e-3, atol=1e-3
        )


# ---------------------------------------------------------------------------------------------
# 3. the penetrated area
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def penetration_case():
    """SCOPE's N_PP point set of the poker (ScopeConfig's area samples, mm^2 weights) and
    placements of its tip near the wrench's surface: 300 in a +-5 mm cloud around surface
    points (some in, some out) and 40 pushed 3 mm inside along the inward normal (certainly
    penetrating), as (17, 20) placements."""
    poker, tool = st.load_object("poker"), st.load_object("wrench")
    pts, w = st.Scope(st.ScopeConfig())._penetration_set(poker, D)
    g = torch.Generator().manual_seed(1)
    tip = pts[pts[:, 2] > 0.09].mean(0)
    n_near, n_deep = 300, 40
    k = torch.randint(tool.surface_points.shape[0], (n_near + n_deep,), generator=g)
    target = tool.surface_points[k].clone()
    target[:n_near] += 0.005 * torch.randn(n_near, 3, generator=g, dtype=D)
    target[n_near:] -= 0.003 * tool.surface_normals[k[n_near:]]
    R = geo.rot_y((2 * torch.rand(n_near + n_deep, generator=g, dtype=D) - 1) * 3.0)
    T = geo.make_transform(R, target - (R @ tip)).reshape(17, 20, 4, 4)
    mask = torch.rand(17, 20, generator=g) < 0.5
    mask.view(-1)[n_near:] = True  # the deep ones stay in the masked queries
    deep = torch.zeros(17 * 20, dtype=torch.bool)
    deep[n_near:] = True
    return point_clusters(pts, w), pts, w, tool, T, mask, deep.reshape(17, 20)


@needs_kernels
@pytest.mark.parametrize("dtype", [D, F])
@pytest.mark.parametrize("threshold", [0.0, 1.1e-3])
@pytest.mark.parametrize("masked", [False, True])
def test_area_below_fast_equals_eager(penetration_case, kernel_calls, dtype, threshold, masked):
    """The kernel visits the same clusters and points, with the same trilinear SDF, as the
    eager query: the same points are counted, so the areas differ only by summation order,
    within 1e-9 relative to max(1 mm^2, area) in float64 (measured: exactly equal, float32
    too: the order happens to be the same). Masked-out placements are exactly 0."""
    pc, _, _, tool, T, mask, deep = penetration_case
    m = mask if masked else None
    Tq = T.to(dtype)
    a, b = both_paths(kernel_calls, "area_below", lambda: pc.area_below(Tq, tool, threshold, m))
    assert a.shape == b.shape == (17, 20) and a.dtype == dtype
    tol = 1e-9 if dtype == D else 1e-5
    torch.testing.assert_close(a, b, rtol=tol, atol=tol)
    assert bool((b[deep] > 0).all())  # not zeros against zeros
    assert int((b > 0).sum()) > 100 and int((b == 0).sum()) > 10  # both cases occur
    if masked:
        assert bool((a[~mask] == 0).all()) and bool((b[~mask] == 0).all())


@needs_kernels
def test_area_below_matches_a_query_of_every_point(penetration_case):
    """Independent of the clustering: every point of every placement through the tool's SDF
    (losses.penetrated_area); the same terms summed in another order (float64 rounding)."""
    pc, pts, w, tool, T, _, _ = penetration_case
    d, _ = tool.sdf(geo.transform_points(T, pts), compute_grad=False)
    for tau in (0.0, 1.1e-3):
        with fast.use_fast(True):
            got = pc.area_below(T, tool, tau)
        torch.testing.assert_close(got, penetrated_area(d, w, tau), rtol=1e-12, atol=1e-9)


@needs_kernels
def test_area_below_broadcasts_the_mask(penetration_case):
    """A mask with more batch dimensions than the placements broadcasts them."""
    pc, _, _, tool, T, _, _ = penetration_case
    T1 = T[0]  # (20, 4, 4)
    m = torch.tensor([True, False, True])[:, None].expand(3, 20)
    out = {}
    for on in (True, False):
        with fast.use_fast(on):
            out[on] = pc.area_below(T1, tool, 1.1e-3, m)
    assert out[True].shape == (3, 20)
    torch.testing.assert_close(out[True], out[False], rtol=1e-9, atol=1e-9)
    assert torch.equal(out[True][0], out[True][2]) and bool((out[True][1] == 0).all())


@needs_kernels
@pytest.mark.parametrize("dtype", [D, F])
def test_min_sdf_fast_equals_eager(penetration_case, kernel_calls, dtype):
    """ObjectModel.min_sdf (the stroke gap search) with the kernel, with and without the
    clusters' Lipschitz pruning, against the eager minimum over every point. Values: the same
    trilinear formula in another operation order (measured 1.5e-17 m in float64, 7.7e-9 m in
    float32 at coordinates ~0.1 m, i.e. a few eps32): 1e-12 m and 1e-7 m. The index must
    attain the minimum (ties may pick another point)."""
    pc, pts, _, tool, T, _, deep = penetration_case
    obj = tool if dtype == D else tool.to(dtype=dtype)
    Tq, P = T.to(dtype), pts.to(dtype)
    tol = 1e-12 if dtype == D else 1e-7
    with fast.use_fast(False):
        ref, _ = obj.min_sdf(Tq, P)
    d, _ = obj.sdf(geo.transform_points(Tq, P), compute_grad=False)
    assert bool((ref[deep] < 0).all()) and bool((ref > 0).any())  # both signs occur
    for clusters in (None, pc):
        kernel_calls.clear()
        with fast.use_fast(True):
            v, i = obj.min_sdf(Tq, P, clusters)
        assert kernel_calls == ["min_sdf"]
        assert v.shape == i.shape == (17, 20) and v.dtype == dtype
        torch.testing.assert_close(v, ref, rtol=0, atol=tol)
        at = d.gather(-1, i[..., None])[..., 0]
        torch.testing.assert_close(at, v, rtol=0, atol=tol)


# ---------------------------------------------------------------------------------------------
# 4. the fallback (runs with or without kernels)
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("off", ["0", "false", "No", " off "])
def test_environment_switches_the_fast_path_off(monkeypatch, events3, kernel_calls, off):
    fast.use_fast(None)  # the environment decides (restored by fast_state)
    monkeypatch.setenv("SCOPE_TORCH_FAST", off)
    assert fast.enabled() is False
    assert fast.build_info()["enabled"] is False
    ev = events3[2]
    T = hypotheses(ev.tool.object, 3, seed=0)
    cpf = CPFGrasp(CPFConfig(n_particles=8, n_steps=3))
    eager = cpf.run(ev.tool, T_ee_obj=T, generator=torch.Generator().manual_seed(0))
    assert kernel_calls == []
    with fast.use_fast(True):  # the override wins over the environment
        assert fast.enabled() is HAVE_KERNELS
        over = cpf.run(ev.tool, T_ee_obj=T, generator=torch.Generator().manual_seed(0))
    assert kernel_calls == (["cpf_filter"] if HAVE_KERNELS else [])
    assert fast.enabled() is False  # the context restored the environment's choice
    assert_same_beliefs(over, eager)
    monkeypatch.setenv("SCOPE_TORCH_FAST", "1")
    assert fast.enabled() is HAVE_KERNELS
    monkeypatch.delenv("SCOPE_TORCH_FAST")
    assert fast.enabled() is HAVE_KERNELS


def test_use_fast_sets_and_restores_the_choice(monkeypatch):
    monkeypatch.delenv("SCOPE_TORCH_FAST", raising=False)
    fast.use_fast(None)
    fast.use_fast(False)  # a plain call switches for the process
    assert fast.enabled() is False
    with fast.use_fast(True):
        assert fast.enabled() is HAVE_KERNELS
        with fast.use_fast(False):
            assert fast.enabled() is False
        assert fast.enabled() is HAVE_KERNELS
    assert fast.enabled() is False
    with pytest.raises(KeyError), fast.use_fast(True):
        raise KeyError("boom")  # restored on the way out of an exception too
    assert fast._override[0] is False
    fast.use_fast(None)
    assert fast._override[0] is None and fast.enabled() is HAVE_KERNELS


def test_failed_build_falls_back_to_eager(monkeypatch, events3, kernel_calls):
    """A build that raises: one RuntimeWarning naming the fallback, kernels() None, every
    caller eager with the same result as the fast run made before; the real state comes back
    afterwards (fast_state)."""
    fast.use_fast(True)
    ev = events3[1]
    T = hypotheses(ev.tool.object, 4, seed=3)
    cpf = CPFGrasp(CPFConfig(n_particles=16, n_steps=5, mu=0.4))
    before = cpf.run(ev.tool, T_ee_obj=T, generator=torch.Generator().manual_seed(2))
    assert kernel_calls == (["cpf_filter"] if HAVE_KERNELS else [])

    def broken_build():
        raise OSError("g++: command not found")

    monkeypatch.setattr(fast, "_build", broken_build)
    fast._state.clear()
    fast._state.update(
        {"module": None, "tried": False, "error": None, "load_s": None, "cached": None}
    )
    with pytest.warns(RuntimeWarning, match="could not be built, using the eager path"):
        assert fast.kernels() is None
    info = fast.build_info()
    assert info["available"] is False and info["enabled"] is False
    assert "OSError" in info["error"] and "g++" in info["error"]
    assert fast.enabled() is False  # use_fast(True) cannot enable what is not there
    kernel_calls.clear()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the build is tried (and warned about) once
        after = cpf.run(ev.tool, T_ee_obj=T, generator=torch.Generator().manual_seed(2))
        assert fast.kernels() is None
    assert kernel_calls == []
    assert_same_beliefs(after, before)
    R, p, w, W = cpf_problems(3, seed=0)
    with pytest.raises(RuntimeError, match="kernels are unavailable"):
        fast.cone_fit(R, p, FrictionCone(0.4, 8, dtype=D), w, W)


def test_state_is_restored_after_the_failed_build():
    """(Runs after the test above.) The fixture put the loaded kernels back."""
    assert fast.available() is HAVE_KERNELS
    assert fast._state["tried"] is True


# ---------------------------------------------------------------------------------------------
# 5. threads
# ---------------------------------------------------------------------------------------------
@needs_kernels
def test_results_do_not_depend_on_the_kernel_threads(events3, penetration_case):
    """Rows (hypothesis x object) and placements are independent: 1 and 2 threads give
    bit-identical results."""
    ev = events3[0]
    Tp = hypotheses(ev.poker.object, 16, seed=4)
    Tt = hypotheses(ev.tool.object, 16, seed=5)
    cpf = CPFGrasp(CPF_CONFIGS["scope"])
    pc, _, _, tool, T, mask, _ = penetration_case
    R, p, w, W = cpf_problems(3000, seed=6)
    cone = FrictionCone(0.4, 8, dtype=D)
    out = {}
    with fast.use_fast(True):
        for n in (1, 2):
            fast.set_kernel_threads(n)
            assert fast.kernel_threads() == n
            g = torch.Generator().manual_seed(3)
            out[n] = (
                cpf.run_many([ev.poker, ev.tool], T_ee_obj=[Tp, Tt], generator=g),
                pc.area_below(T, tool, 1.1e-3, mask),
                fast.cone_fit(R, p, cone, w, W),
            )
            assert torch.get_num_threads() == 1  # each call switched back
    (b1, a1, c1), (b2, a2, c2) = out[1], out[2]
    for x, y in zip(b1, b2, strict=True):
        for f in x.TENSORS:
            assert torch.equal(getattr(x, f), getattr(y, f)), f
    assert torch.equal(a1, a2)
    assert torch.equal(c1[0], c2[0]) and torch.equal(c1[1], c2[1])


def test_kernel_thread_rules(monkeypatch):
    monkeypatch.delenv("SCOPE_TORCH_KERNEL_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    fast.set_kernel_threads(None)
    default = fast.kernel_threads()
    assert default >= 1
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # caps the default
    assert fast.kernel_threads() == 1
    monkeypatch.setenv("SCOPE_TORCH_KERNEL_THREADS", "3")
    assert fast.kernel_threads() == 3
    fast.set_kernel_threads(2)  # the setter wins over the environment
    assert fast.kernel_threads() == 2
    fast.set_kernel_threads(None)
    assert fast.kernel_threads() == 3
    for bad in (0, -1, 1.5, "2"):
        with pytest.raises(ValueError, match="positive integer"):
            fast.set_kernel_threads(bad)
    assert fast.kernel_threads() == 3  # a refused value changes nothing
    for bad in ("abc", "0", "-2", "1.5"):
        monkeypatch.setenv("SCOPE_TORCH_KERNEL_THREADS", bad)
        with pytest.raises(ValueError, match="SCOPE_TORCH_KERNEL_THREADS"):
            fast.kernel_threads()


@needs_kernels
def test_a_bad_thread_variable_surfaces_in_a_fast_run(monkeypatch, events3):
    monkeypatch.setenv("SCOPE_TORCH_KERNEL_THREADS", "many")
    fast.set_kernel_threads(None)
    ev = events3[0]
    cpf = CPFGrasp(CPFConfig(n_particles=8, n_steps=2))
    with fast.use_fast(True), pytest.raises(ValueError, match="SCOPE_TORCH_KERNEL_THREADS"):
        cpf.run(ev.tool, generator=torch.Generator().manual_seed(0))
    with fast.use_fast(False):  # the eager path does not read it
        cpf.run(ev.tool, generator=torch.Generator().manual_seed(0))


def test_call_runs_at_the_kernel_threads_and_restores_torch(monkeypatch):
    """fast.call switches torch's thread count for the kernel and back, also when the kernel
    raises (a stand-in module records the count it ran at)."""

    def boom():
        raise RuntimeError("kernel failed")

    stub = types.SimpleNamespace(probe=lambda x: (x, torch.get_num_threads()), boom=boom)
    monkeypatch.setattr(fast, "kernels", lambda: stub)
    before = torch.get_num_threads()
    for n in (1, 3):
        fast.set_kernel_threads(n)
        assert fast.call("probe", "x") == ("x", n)
        assert torch.get_num_threads() == before
    fast.set_kernel_threads(3)
    with pytest.raises(RuntimeError, match="kernel failed"):
        fast.call("boom")
    assert torch.get_num_threads() == before
    with pytest.raises(AttributeError):
        fast.call("no_such_kernel")


def test_draws_replay_through_the_fast_path(events3, kernel_calls):
    """(Runs with or without kernels.) A replayed CPFDraws gives the run of its generator,
    and a sub-batch of draws the matching rows, whichever path serves the run."""
    ev = events3[2]
    T = hypotheses(ev.tool.object, 5, seed=9)
    cpf = CPFGrasp(CPFConfig(n_particles=12, n_steps=4, mu=0.4))
    with fast.use_fast(True):
        d = cpf.draw((5,), torch.Generator().manual_seed(4), D)
        full = cpf.run(ev.tool, T_ee_obj=T, draws=d)
        gen = cpf.run(ev.tool, T_ee_obj=T, generator=torch.Generator().manual_seed(4))
        part = cpf.run(ev.tool, T_ee_obj=T[1:3], draws=d.select(slice(1, 3)))
    assert isinstance(d, CPFDraws)
    assert torch.equal(full.indices, gen.indices)
    assert torch.equal(part.indices, full.indices[1:3])
    torch.testing.assert_close(part.costs, full.costs[1:3], rtol=1e-12, atol=0)
    assert len(kernel_calls) == (3 if HAVE_KERNELS else 0)
    assert math.isfinite(float(full.costs.sum()))


@needs_kernels
def test_raw_kernels_refuse_bad_arguments():
    """The kernels read raw pointers: a call with the wrong dtype, layout, shape or an index out
    of range raises (RuntimeError naming the argument) instead of reading the wrong memory."""
    k = fast.kernels()
    cone = FrictionCone(0.4, 8, dtype=D).consts()
    E, nrm = cone["E"].contiguous(), cone["nrm"].contiguous()
    R = torch.eye(3, dtype=D).reshape(1, 9).repeat(2, 1)
    p, w, W = torch.zeros(2, 3, dtype=D), torch.zeros(2, 6, dtype=D), torch.ones(2, 6, dtype=D)
    k.cone_fit_frames(R, p, E, nrm, w, W)  # the good call runs
    with pytest.raises(RuntimeError, match="p must be Double"):
        k.cone_fit_frames(R, p.float(), E, nrm, w, W)
    with pytest.raises(RuntimeError, match="R must be contiguous"):
        k.cone_fit_frames(torch.eye(3, dtype=D).reshape(9, 1).repeat(1, 2).T, p, E, nrm, w, W)
    with pytest.raises(RuntimeError, match="w must hold 2 x 6"):
        k.cone_fit_frames(R, p, E, nrm, w[:1], W)
    pts = torch.zeros(4, 3, dtype=D)
    with pytest.raises(RuntimeError, match="frames must hold 4 x 9"):
        k.cost_table(pts, torch.zeros(3, 9, dtype=D), E, nrm, R, p, w, W)


# ---------------------------------------------------------------------------------------------
# 6. the build cache, one directory per environment
# ---------------------------------------------------------------------------------------------
def test_build_key_changes_with_what_makes_a_build_incompatible(monkeypatch, tmp_path):
    """The build directory's key: the same for the same environment (and for a change that
    cannot matter, an unrelated variable), different when torch's version or install, the
    Python, the compiler, the flags or the sources' checkout differ (each monkeypatched in
    turn)."""
    import sys

    monkeypatch.setenv("SCOPE_TORCH_CACHE", str(tmp_path))
    base, parts = fast.build_key()
    assert fast.build_key() == (base, parts)  # deterministic
    monkeypatch.setenv("SCOPE_TORCH_UNRELATED", "1")
    assert fast.build_key()[0] == base
    assert len(base) == 64 and fast._build_dir(base).parent == tmp_path / "ext"
    assert parts["torch"]["version"] == torch.__version__
    assert parts["python"]["prefix"]

    def changed(**undo):
        key = fast.build_key(**undo)[0]
        monkeypatch.undo()
        monkeypatch.setenv("SCOPE_TORCH_CACHE", str(tmp_path))
        return key

    monkeypatch.setattr(torch, "__version__", torch.__version__ + "+other")
    k_torch = changed()
    monkeypatch.setattr(torch.version, "git_version", "0" * 40)
    k_git = changed()
    monkeypatch.setattr(torch, "__file__", str(tmp_path / "elsewhere" / "torch" / "__init__.py"))
    k_install = changed()
    monkeypatch.setattr(sys, "version", sys.version + " (another build)")
    k_py = changed()
    monkeypatch.setattr(sys, "prefix", str(tmp_path / "venv2"))
    k_prefix = changed()
    monkeypatch.setattr(sys, "executable", str(tmp_path / "venv2" / "bin" / "python"))
    k_exe = changed()
    monkeypatch.setenv("CXX", "clang++-no-such-compiler")
    k_cxx = changed()
    monkeypatch.setenv("CXXFLAGS", "-march=native")
    k_env = changed()
    k_flags = changed(cflags=("-O2",))
    # another checkout of the same sources (ninja's build file names the source paths)
    monkeypatch.setattr(fast, "_SOURCES", tuple(tmp_path / p.name for p in fast._SOURCES))
    for p, q in zip(fast._SOURCES, parts["source_paths"], strict=True):
        p.write_bytes(open(q, "rb").read())
    k_checkout = changed()
    keys = [k_torch, k_git, k_install, k_py, k_prefix, k_exe, k_cxx, k_env, k_flags, k_checkout]
    assert base not in keys and len(set(keys)) == len(keys)
    assert fast.build_key() == (base, parts)  # everything restored: the same key again


def test_a_build_says_so_on_stderr_and_a_cached_load_does_not(monkeypatch, tmp_path, capsys):
    """_build prints one line naming the directory when it compiles, nothing when the
    environment's build is there (torch's loader stubbed: no compiler runs here)."""
    from torch.utils import cpp_extension

    monkeypatch.setenv("SCOPE_TORCH_CACHE", str(tmp_path))
    loads = []
    monkeypatch.setattr(cpp_extension, "load", lambda **kw: loads.append(kw) or "module")
    assert fast._build() == "module"
    err = capsys.readouterr().err
    d = fast._build_dir(fast.build_key()[0])
    assert err.count("\n") == 1 and "building the C++ kernels" in err and str(d) in err
    assert loads[0]["build_directory"] == str(d) and loads[0]["name"] == d.name
    assert (d / "key.json").exists() and fast._state["cached"] is False
    (d / f"{d.name}.so").write_bytes(b"")  # as if the build had finished
    assert fast._build() == "module"
    assert capsys.readouterr().err == "" and fast._state["cached"] is True


def test_fused_joint_contact_matches_the_eager_model():
    """contact_model.JointContact's fused kernel (joint_contact_pairs) against the eager path
    (fast path off: every SDF lookup and cone fit in torch) on a simulated touch, pose pairs in
    contact and 1-3 cm apart, both normal models, with and without the tangency term, table and
    pairwise: the same deepest point (gap exact to rounding), and the cone fits agree as the
    fused cone fit does (~1e-13 relative, test_cone_fit_*), so L_J within 1e-11 relative. The
    poker-or-tool normal choice may differ at a near-tie, where L_J agrees either way."""
    from scope_torch import contact_model

    ev = sim.sample_dual_arm_event(tool="wrench", poker="poker", seed=3)
    tr = ev.truth.T_ee_obj
    g = torch.Generator().manual_seed(0)
    x = torch.randn(9, 3, generator=g, dtype=D) * torch.tensor([0.01, 0.01, 0.05], dtype=D)
    x[0] = 0.0  # the true poses (the table's pair (0, 8))
    Tp = geo.se2_to_matrix(x) @ tr["poker"]
    Tt = geo.se2_to_matrix(x.flip(0)) @ tr["tool"]
    n_fused = 0
    for normals in ("tool", "both"):
        for ts in (0.3, None):
            m = contact_model.JointContact(ev, 0.4, 8, 1e-3, ts, (0.05, 0.002), normals)
            assert m._fused
            for pairwise in (False, True):
                with torch.no_grad():
                    got = m(Tp, Tt, pairwise=pairwise)
                    with fast.use_fast(False):
                        want = m(Tp, Tt, pairwise=pairwise)
                assert set(got) == set(want)
                for k in ("L_J", "gap", "tangency"):
                    torch.testing.assert_close(got[k], want[k], rtol=1e-11, atol=1e-12)
                same = torch.ones_like(got["gap"], dtype=torch.bool)
                if normals == "both":  # a choice between two explanations: L_J agrees above,
                    # the fits only where both paths chose the same one (a near-tie may flip)
                    same = got["normal_from_poker"] == want["normal_from_poker"]
                    assert got["normal_from_poker"].dtype == torch.bool
                for k in ("qp_tool", "qp_poker"):
                    torch.testing.assert_close(got[k][same], want[k][same], rtol=1e-11, atol=1e-12)
                n_fused += 1
    assert n_fused == 8

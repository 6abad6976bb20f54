"""Exact, batched, differentiable non-negative least squares: a batched Lawson-Hanson method.

:func:`nnls` solves the general weighted problem ``min_{x >= 0} (A x - b)^T W (A x - b)`` with
``W`` diagonal or a full SPD matrix, batched over arbitrary leading dimensions with no Python
loop over batch elements. The active-set method runs in lock-step over the batch with 0/1 masks
(the Python loop is over *iterations* only; converged problems leave the working set). Each
iteration factors the column-scaled normal matrix restricted to every problem's passive set with
a vectorised Cholesky; a column whose pivot shows it to be (numerically) dependent on the
passive set is rejected, as in Lawson & Hanson's original test. The solution on the final
passive set gets one step of iterative refinement on the true residual, and the cost is
evaluated from the residual (not from the expanded quadratic form), so it is accurate even when
it is tiny. Gradients: the solution is recomputed on the final active set with a differentiable
solve, so ``cost`` gradients with respect to ``A``, ``b`` and ``W`` follow from the envelope
theorem and ``x`` gradients are those of the least-squares solution on the active set (implicit
differentiation), defined where strict complementarity holds.

The friction-cone fit of a point contact, a 3-D special case solved in closed form, is
:mod:`scope_torch.cone` (it falls back to :func:`nnls` for the rare problems it cannot certify).

Conventions: batch dimensions first, broadcast against each other; dtype and device come from
the inputs and must agree (nothing is cast); float32 and float64 both work. Input checks
(``check=True``, the default) raise ``ValueError`` naming the argument; they cost about one
reduction per tensor (plus a batched Cholesky for a full weight matrix) and can be turned off
in hot loops with ``check=False`` (:mod:`scope_torch._tensor_checks`).
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import Tensor

from ._tensor_checks import (
    as_tensor,
    as_tensors,
    batch_shape,
    check_finite,
    check_weight,
    needs_grad,
    nonneg,
    same_kind,
    weight_is_full,
    whiten_full,
)

__all__ = ["nnls"]

_NNLS_CHUNK = 8192


# --------------------------------------------------------------------------------------------
# general NNLS: batched Lawson-Hanson in lock-step


def _first_max(v: Tensor, desc: Tensor) -> Tensor:
    """One-hot (float, ``(n, b)``) of the first maximum of ``v`` over dim 0; ``desc`` is
    ``n, n-1, .., 1`` as an ``(n, 1)`` column. Float arithmetic only (see :func:`nonneg`)."""
    n = v.shape[0]
    mx = v.amax(0)
    key = (1.0 - torch.sign(mx - v)).mul_(desc)
    first = n - key.amax(0)  # index of the first maximum, as a float
    return 1.0 - (desc - (n - first)).abs_().clamp_max_(1.0)


def _masked_chol_solve(Qs: Tensor, cs: Tensor, P: Tensor) -> tuple[Tensor, Tensor]:
    """Solve ``Qs[P, P] z[P] = cs[P]``, ``z[~P] = 0``, for a batch in SoA layout.

    ``Qs (n, n, b)`` symmetric with unit diagonal, ``cs (n, b)``, ``P (n, b)`` a 0/1 float
    mask. Rows and columns outside ``P`` act as the identity (applied column by column, without
    forming the masked matrix), so the factorisation is block-diagonal. Returns ``z (n, b)``
    and the smallest Cholesky pivot over ``P`` (``(b,)``): the squared sine of the angle
    between some passive column and the span of the preceding ones, which flags a
    (numerically) dependent passive set. No autograd (in-place writes).
    """
    n, _, b = Qs.shape
    L = torch.empty(n, n, b, dtype=Qs.dtype, device=Qs.device)
    piv_min = torch.ones_like(cs[0])
    tiny = torch.finfo(Qs.dtype).tiny
    for j in range(n):
        v = Qs[j:, j] * (P[j] * P[j:])  # masked column j (rows j..n-1)
        v[0] += 1.0 - P[j]
        if j:
            v -= (L[j:, :j] * L[j, :j].unsqueeze(0)).sum(1)
        torch.minimum(piv_min, v[0] + (1.0 - P[j]) * 2.0, out=piv_min)
        L[j:, j] = v / v[0].clamp_min(tiny).sqrt()
    diag = torch.diagonal(L, dim1=0, dim2=1).T  # (n, b)
    y = torch.empty_like(cs)
    rhs = cs * P
    for j in range(n):
        acc = rhs[j] if j == 0 else rhs[j] - (L[j, :j] * y[:j]).sum(0)
        y[j] = acc / diag[j]
    z = torch.empty_like(cs)
    for j in range(n - 1, -1, -1):
        acc = y[j] if j == n - 1 else y[j] - (L[j + 1 :, j] * z[j + 1 :]).sum(0)
        z[j] = acc / diag[j]
    # a dependent (rejected) passive set can overflow; its z is discarded, keep it finite so
    # that the arithmetic masks (0 * z) stay exact
    z.mul_(P).nan_to_num_(0.0, 0.0, 0.0)
    return z, piv_min


def _lawson_hanson(
    Qs: Tensor, cs: Tensor, bnorm: Tensor, max_iter: int
) -> tuple[Tensor, Tensor, Tensor]:
    """Lock-step Lawson-Hanson on ``min 1/2 y^T Qs y - cs^T y, y >= 0`` (SoA: ``(n, n, b)``).

    ``Qs`` is the column-scaled normal matrix (unit diagonal, zero for zero columns), ``bnorm``
    the whitened norm of ``b`` (sets the optimality tolerance). Masks are 0/1 floats and every
    branch is arithmetic; problems that reach the KKT point leave the working set. Returns the
    final passive set ``P (n, b)`` (float), the iterate ``y (n, b)`` and a ``(b,)`` float flag
    of the problems that reached the KKT point.
    """
    n, _, b = Qs.shape
    dt, dev = Qs.dtype, Qs.device
    eps = torch.finfo(dt).eps
    big = torch.finfo(dt).max
    tiny = torch.finfo(dt).tiny
    tau = 16.0 * n * eps  # dependence threshold on the (squared-sine) Cholesky pivot
    desc = torch.arange(n, 0, -1, dtype=dt, device=dev)[:, None]
    P_out = torch.zeros(n, b, dtype=dt, device=dev)
    x_out = torch.zeros_like(P_out)
    conv_out = torch.zeros(b, dtype=dt, device=dev)
    alive = torch.arange(b, device=dev)
    P = torch.zeros_like(P_out)
    banned = torch.zeros_like(P)
    x = torch.zeros_like(P)
    need_add = torch.ones(b, dtype=dt, device=dev)
    active = torch.ones_like(need_add)
    for _ in range(max_iter):
        # optimality check and column entry for the problems whose last solve was feasible
        grad = cs.clone()
        for j in range(n):
            grad.addcmul_(Qs[:, j], x[j], value=-1.0)  # minus the gradient, (n, b)
        tol = (10.0 * n * eps) * (bnorm + x.abs().sum(0))
        cand = (1.0 - P) * (1.0 - banned) * torch.sign(torch.relu(grad - tol))
        has = cand.amax(0)
        active = active * (1.0 - need_add * (1.0 - has))
        n_active = int(active.sum())
        if n_active == 0 or n_active < 0.7 * active.shape[0]:  # retire the converged problems
            done = (active == 0).nonzero()[:, 0]  # (retired: their state no longer changes)
            gi = alive[done]
            P_out[:, gi] = P[:, done]
            x_out[:, gi] = x[:, done]
            conv_out[gi] = 1.0
            if n_active == 0:
                break
            keep = (active > 0).nonzero()[:, 0]
            alive = alive[keep]
            Qs, cs, bnorm = Qs[:, :, keep], cs[:, keep], bnorm[keep]
            P, banned, x = P[:, keep], banned[:, keep], x[:, keep]
            grad, cand = grad[:, keep], cand[:, keep]
            need_add, active, has = need_add[keep], active[keep], has[keep]
        adding = need_add * active * has
        oh = _first_max(grad * cand - big * (1.0 - cand), desc) * adding
        P = P + oh
        z, piv_min = _masked_chol_solve(Qs, cs, P)
        # Lawson-Hanson's entry test: the new column must be independent and enter positively
        bad_entry = torch.maximum(nonneg(tau - piv_min), nonneg(-(z * oh).sum(0)))
        reject = adding * bad_entry
        rej = oh * reject
        P = P - rej
        banned = torch.maximum(banned, rej)
        upd = active * (1.0 - reject)
        neg = P * nonneg(-z)  # passive variables that the solve drove to <= 0
        feas = 1.0 - neg.amax(0)
        accept = upd * feas
        inner = upd - accept
        # inner loop step: move towards z until the first passive variable hits zero
        den = ((x - z) * neg + (1.0 - neg)).clamp_min_(tiny)  # x - z >= 0 where neg
        ratio = (x * neg) / den + big * (1.0 - neg)
        step = ratio.amin(0).clamp_max_(1.0)  # in [0, 1] for inner steps; finite elsewhere
        kmin = _first_max(-ratio, desc)
        xn = x + step * (z - x)
        drop = P * torch.maximum(nonneg(-xn), kmin)
        x_inner = (1.0 - drop) * xn * P
        x = accept * z + inner * x_inner + (1.0 - accept - inner) * x
        P = P - inner * drop
        banned = banned * (1.0 - accept)
        need_add = need_add + upd * (accept - need_add)
    else:  # max_iter reached: the problems still alive keep their last feasible iterate
        P_out[:, alive] = P
        x_out[:, alive] = x
        conv_out[alive] = 1.0 - active
    return P_out, x_out, conv_out


def nnls(
    A: Tensor,
    b: Tensor,
    weight: Tensor | None = None,
    max_iter: int | None = None,
    *,
    weight_kind: str = "auto",
    check: bool = True,
) -> tuple[Tensor, Tensor]:
    """Batched weighted non-negative least squares, exact and differentiable.

    Minimises ``(A x - b)^T W (A x - b)`` over ``x >= 0`` for every problem of the batch.

    Args:
        A: ``(..., m, n)``.
        b: ``(..., m)``.
        weight: ``None`` (``W = I``), ``(..., m)`` the diagonal of ``W`` (positive), or
            ``(..., m, m)`` a full symmetric positive definite ``W``. Leading dimensions of
            ``A``, ``b`` and ``weight`` broadcast.
        max_iter: bound on the lock-step active-set iterations (one batched factorisation
            each); default ``max(30, 6 n)``. Problems not converged by then keep their last
            feasible iterate, with a ``RuntimeWarning``.
        weight_kind: ``"auto"`` (a weight whose last two dims are ``(m, m)`` is a full matrix),
            ``"diagonal"`` or ``"full"``.
        check: validate shapes, finiteness and ``W`` (one ``isfinite().all()`` per tensor plus,
            for a full ``W``, a batched Cholesky). ``False`` skips the value checks.

    Returns:
        ``x (..., n)`` with ``x >= 0`` and ``cost (...,)`` the weighted squared residual, in the
        inputs' dtype. float32 problems are solved in float64 internally (the active-set
        decisions work on the normal equations, whose conditioning float32 cannot resolve).

    Rank deficiency: a column entering the passive set is rejected as dependent when its
    Cholesky pivot (the squared sine of its angle to the span of the passive columns, in the
    column-scaled normal matrix) is below ``16 n eps`` -- a sine below ~1.7e-7 in float64.
    Exactly (to rounding) dependent columns are handled like scipy's Householder test; for
    columns dependent only to within ~1e-7 (e.g. a rank-deficient matrix perturbed at that
    level) the exact optimum may need coefficients ~1/sine, which this normal-equation
    solver cannot resolve, and it returns the (higher-cost) solution without them.

    The active set is found without autograd; ``x`` is then recomputed on it with a
    differentiable solve, so gradients of ``cost`` (envelope theorem) and of ``x`` (implicit
    differentiation on the active set) flow to ``A``, ``b`` and ``weight``.
    """
    A, b = as_tensors(A=A, b=b)
    if weight is not None:
        weight = as_tensor(weight, "weight")
    same_kind(A, "A", b=b, weight=weight)
    if A.ndim < 2:
        raise ValueError(f"A must be (..., m, n), got {tuple(A.shape)}")
    m, n = A.shape[-2:]
    if b.ndim < 1 or b.shape[-1] != m:
        raise ValueError(f"b must be (..., {m}) to match A (..., {m}, {n}), got {tuple(b.shape)}")
    full = weight is not None and weight_is_full(weight, m, weight_kind)
    if weight is not None:
        check_weight(weight, m, full, check)
    w_batch = () if weight is None else weight.shape[: weight.ndim - (2 if full else 1)]
    batch = batch_shape(A=A.shape[:-2], b=b.shape[:-1], weight=w_batch)
    if check:
        check_finite(A=A, b=b)
    if max_iter is None:
        max_iter = max(30, 6 * n)

    if full:  # whiten: W = L L^T, so (A x - b)^T W (A x - b) = |L^T A x - L^T b|^2
        Lt = whiten_full(weight)
        A = Lt @ A
        b = (Lt @ b.unsqueeze(-1)).squeeze(-1)
        weight = None
        batch = torch.broadcast_shapes(batch, A.shape[:-2], b.shape[:-1])

    B = math.prod(batch)
    Af = A.expand(*batch, m, n).reshape(B, m, n)
    bf = b.expand(*batch, m).reshape(B, m)
    wf = None if weight is None else weight.expand(*batch, m).reshape(B, m)
    if B == 0 or n == 0:
        x = Af.new_zeros(B, n)
        r = bf
        cost = (r * r).sum(-1) if wf is None else (wf * r * r).sum(-1)
        return x.reshape(*batch, n), cost.reshape(batch)

    # --- active set, solution and cost per chunk in SoA layout (no autograd), in float64:
    # the normal equations square the conditioning, which float32 cannot afford
    out_dtype, wk = A.dtype, torch.float64
    wf_ = torch.ones_like(bf) if wf is None else wf
    x = torch.empty(B, n, dtype=wk, device=A.device)
    cost = torch.empty(B, dtype=wk, device=A.device)
    P = torch.empty(B, n, dtype=torch.bool, device=A.device)
    converged = torch.empty(B, dtype=torch.bool, device=A.device)
    with torch.no_grad():
        Ad, bd, wd = Af.detach().to(wk), bf.detach().to(wk), wf_.detach().to(wk)
        for s in range(0, B, _NNLS_CHUNK):
            e = min(B, s + _NNLS_CHUNK)
            xc, cc, Pc, conv = _nnls_chunk(
                Ad[s:e].permute(1, 2, 0).contiguous(),
                bd[s:e].T.contiguous(),
                wd[s:e].T.contiguous(),
                max_iter,
            )
            x[s:e] = xc.T
            cost[s:e] = cc
            P[s:e] = Pc.T > 0.5
            converged[s:e] = conv > 0.5
    if not bool(converged.all()):
        warnings.warn(
            f"nnls: {int((~converged).sum())} of {B} problems did not reach the KKT point in "
            f"max_iter={max_iter} iterations; their last feasible iterate is returned",
            RuntimeWarning,
            stacklevel=2,
        )
    if needs_grad(A, b, weight):
        # recompute the solution on the final active set with a differentiable solve; the
        # (refined) values stay those found above, the gradients are the solve's
        A64 = Af.to(wk).permute(1, 2, 0)
        b64 = bf.to(wk).T
        w64 = wf_.to(wk).T
        xd = _solve_on_active_set(A64, b64, w64, P.T.to(wk))
        x = xd + (x.T - xd).detach()
        r = b64 - (A64 * x.unsqueeze(0)).sum(1)
        cost = (w64 * r * r).sum(0)
        x = x.T
    x = x.to(out_dtype).reshape(*batch, n)
    return x, cost.to(out_dtype).reshape(batch)


def _nnls_chunk(
    A: Tensor, b: Tensor, w: Tensor, max_iter: int
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """NNLS for a chunk in SoA layout: ``A (m, n, c)``, ``b (m, c)``, ``w (m, c)`` weights.

    Normal equations with unit column scaling, lock-step Lawson-Hanson, then one step of
    iterative refinement on the true residual (semi-normal equations) on the final passive
    set, and the cost from the residual. Returns ``x (n, c)``, ``cost (c,)``, the passive
    set ``P (n, c)`` and the converged flag (0/1 floats).
    """
    m, n, _ = A.shape
    WA = A * w.unsqueeze(1)
    Q = torch.zeros(n, n, A.shape[2], dtype=A.dtype, device=A.device)
    for k in range(m):
        Q.addcmul_(WA[k].unsqueeze(1), A[k].unsqueeze(0))
    c = (WA * b.unsqueeze(1)).sum(0)
    dq = torch.diagonal(Q, dim1=0, dim2=1).T  # (n, c)
    pos = torch.sign(dq)  # zero columns keep scale 1
    d = pos * dq.clamp_min(torch.finfo(A.dtype).tiny).rsqrt() + (1.0 - pos)
    Qs = Q * (d.unsqueeze(1) * d.unsqueeze(0))
    bnorm = (w * b * b).sum(0).sqrt()
    P, y, conv = _lawson_hanson(Qs, c * d, bnorm, max_iter)
    x = y * d
    r = b - (A * x.unsqueeze(0)).sum(1)
    g = (WA * r.unsqueeze(1)).sum(0)
    dy, _ = _masked_chol_solve(Qs, g * d, P)
    x = (x + dy * d).clamp_min_(0.0)
    r = b - (A * x.unsqueeze(0)).sum(1)
    return x, (w * r * r).sum(0), P, conv


def _solve_on_active_set(A: Tensor, b: Tensor, w: Tensor, P: Tensor) -> Tensor:
    """Differentiable least-squares solution on the passive set ``P (n, c)`` (0/1 floats),
    zero elsewhere; SoA ``A (m, n, c)``, ``b, w (m, c)``.

    Column-scaled normal equations and a functional (autograd-friendly) Cholesky, column by
    column over ``(c,)``-rows, with the rows and columns outside ``P`` replaced by the identity.
    """
    m, n, _ = A.shape
    WA = A * w.unsqueeze(1)
    Q = (WA.unsqueeze(2) * A.unsqueeze(1)).sum(0)  # (n, n, c)
    c = (WA * b.unsqueeze(1)).sum(0)
    dq = torch.diagonal(Q, dim1=0, dim2=1).T.detach()
    pos = torch.sign(dq)
    d = pos * dq.clamp_min(torch.finfo(A.dtype).tiny).rsqrt() + (1.0 - pos)
    PP = P.unsqueeze(1) * P.unsqueeze(0)
    eye = torch.eye(n, dtype=A.dtype, device=A.device).unsqueeze(-1)
    Qm = Q * (d.unsqueeze(1) * d.unsqueeze(0)) * PP + eye * (1.0 - PP)
    rhs = c * d * P
    tiny = torch.finfo(A.dtype).tiny
    cols: list[Tensor] = []  # cols[k] = L[k:, k]
    for j in range(n):
        v = Qm[j:, j]
        for k in range(j):
            v = v - cols[k][j - k :] * cols[k][j - k]
        cols.append(v / v[0].clamp_min(tiny).sqrt())
    y: list[Tensor] = []
    for j in range(n):
        acc = rhs[j]
        for k in range(j):
            acc = acc - cols[k][j - k] * y[k]
        y.append(acc / cols[j][0])
    z: list[Tensor] = [rhs[0]] * n
    for j in range(n - 1, -1, -1):
        acc = y[j]
        for k in range(j + 1, n):
            acc = acc - cols[j][k - j] * z[k]
        z[j] = acc / cols[j][0]
    return torch.stack(z) * d * P

"""The friction-cone fit of a point contact: exact, batched, differentiable, in closed form.

:func:`cone_nnls` / :func:`cone_nnls_from_frame` / :func:`cone_nnls_gram` solve
``min_{alpha >= 0} (w - G E alpha)^T W (w - G E alpha)`` with ``G`` the ``6 x 3`` contact wrench
basis (:func:`contact_wrench_basis`) and ``E`` the ``3 x N_f`` cone edges
(:func:`friction_cone_edges`, or a :class:`FrictionCone` with its tables). With ``M = G^T W G``
and ``c = G^T W w`` it is the ``M``-metric projection of ``f* = M^{-1} c`` onto the polyhedral
cone ``{E alpha}``, whose optimum is ``f*`` itself (if inside the cone), or the projection onto
one face (two adjacent edges), one edge, or the apex. Every candidate is a closed-form 3x3 / 2x2
/ 1-D projection; the solver evaluates all of them for the whole batch and keeps the valid one
with the largest gain (by convexity, the global optimum), refines it once on the true residual
and certifies its KKT conditions; the rare failures go to the general solver
(:func:`scope_torch.nnls.nnls`). No iteration, no ``torch.linalg`` call per problem: a few small
shared matrix products and float elementwise ops on a structure-of-arrays layout, in cache-sized
chunks (masks as exact 0/1 floats: :mod:`scope_torch._tensor_checks`).

Conventions: batch dimensions first, broadcast against each other; dtype and device come from
the inputs and must agree (nothing is cast); float32 and float64 both work. Input checks
(``check=True``, the default) raise ``ValueError`` naming the argument; they cost about one
reduction per tensor (plus a batched Cholesky for a full weight matrix) and can be turned off
in hot loops with ``check=False``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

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
from .nnls import nnls

__all__ = [
    "ConeNNLSResult",
    "FrictionCone",
    "cone_nnls",
    "cone_nnls_from_frame",
    "cone_nnls_gram",
    "contact_wrench_basis",
    "friction_cone_edges",
]

# Problems per chunk in the structure-of-arrays kernels: large enough to amortise the per-op
# overhead of eager PyTorch, small enough for the working set to stay near the L2 cache
# (tuned on a 2-core Sapphire Rapids: ~16k float32 / ~8k float64 problems per thread).
_CONE_CHUNK = {torch.float32: 16384, torch.float64: 8192}  # per intra-op thread


def _cone_chunk(dtype: torch.dtype) -> int:
    return _CONE_CHUNK[dtype] * max(1, min(torch.get_num_threads(), 4))


class ConeNNLSResult(NamedTuple):
    """Result of :func:`cone_nnls`.

    Attributes:
        alpha: ``(..., N_f)`` non-negative edge coefficients.
        force: ``(..., 3)`` the contact force ``E alpha`` in the contact frame.
        cost: ``(...,)`` the weighted residual ``(w - G E alpha)^T W (w - G E alpha)``.
    """

    alpha: Tensor
    force: Tensor
    cost: Tensor


# --------------------------------------------------------------------------------------------
# geometry helpers


def friction_cone_edges(
    mu: float | Tensor,
    n_f: int = 8,
    *,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """Edges of the polyhedral friction cone in the contact frame.

    ``f_i = (mu sin(2 pi i / n_f), mu cos(2 pi i / n_f), -1)``, ``i = 0..n_f-1``, in a contact
    frame whose z axis is the outward surface normal (a contact only pushes into the surface).
    The edges go around the cone in order, as :func:`cone_nnls` requires.

    Args:
        mu: friction coefficient, a positive float or a tensor ``(...,)`` of them.
        n_f: number of edges (>= 1; the cone is a proper 3-D cone for ``n_f >= 3``).
        dtype, device: of the result (default: ``mu``'s if it is a tensor, else torch's
            default dtype on the CPU).

    Returns:
        ``(3, n_f)``, or ``(..., 3, n_f)`` for a tensor ``mu`` of shape ``(...,)``.
    """
    if int(n_f) != n_f or n_f < 1:
        raise ValueError(f"n_f must be a positive integer, got {n_f}")
    n_f = int(n_f)
    if isinstance(mu, Tensor):
        dtype = mu.dtype if dtype is None else dtype
        device = mu.device if device is None else device
        mu_t = mu.to(dtype=dtype, device=device)
    else:
        mu_t = torch.tensor(float(mu), dtype=dtype, device=device)
    if not mu_t.is_floating_point():
        raise ValueError(f"mu must be a floating-point value, got {mu_t.dtype}")
    if not bool((torch.isfinite(mu_t) & (mu_t > 0)).all()):
        raise ValueError("mu must be finite and > 0")
    i = torch.arange(n_f, dtype=torch.float64, device=mu_t.device)
    th = (2.0 * math.pi / n_f) * i
    # exact zeros where the angle is a multiple of pi/2 (sin(pi) = 1.2e-16 otherwise)
    sin = torch.sin(th)
    cos = torch.cos(th)
    sin = torch.where(sin.abs() < 1e-12, 0.0, sin).to(mu_t.dtype)
    cos = torch.where(cos.abs() < 1e-12, 0.0, cos).to(mu_t.dtype)
    mu_e = mu_t[..., None]
    z = torch.full(mu_e.shape[:-1] + (n_f,), -1.0, dtype=mu_t.dtype, device=mu_t.device)
    return torch.stack((mu_e * sin, mu_e * cos, z), dim=-2)


def _skew(p: Tensor) -> Tensor:
    x, y, z = p.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack((o, -z, y, z, o, -x, -y, x, o), dim=-1).reshape(*p.shape[:-1], 3, 3)


def contact_wrench_basis(R: Tensor, p: Tensor) -> Tensor:
    """Wrench basis ``G = [R; [p]x R]`` of a point contact, ``(..., 6, 3)``.

    A contact-frame force ``f`` produces the wrench ``G f = [R f; p x (R f)]`` (force first,
    torque about the measurement frame's origin), where ``R (..., 3, 3)`` rotates contact-frame
    vectors into the measurement frame and ``p (..., 3)`` is the contact point in it.
    """
    R, p = as_tensors(R=R, p=p)
    same_kind(R, "R", p=p)
    if R.ndim < 2 or tuple(R.shape[-2:]) != (3, 3):
        raise ValueError(f"R must be (..., 3, 3), got {tuple(R.shape)}")
    if p.ndim < 1 or p.shape[-1] != 3:
        raise ValueError(f"p must be (..., 3), got {tuple(p.shape)}")
    try:
        batch = torch.broadcast_shapes(R.shape[:-2], p.shape[:-1])
    except RuntimeError as exc:
        raise ValueError(f"batch dimensions of R and p do not broadcast: {exc}") from None
    R = R.expand(*batch, 3, 3)
    return torch.cat((R, _skew(p.expand(*batch, 3)) @ R), dim=-2)


# --------------------------------------------------------------------------------------------
# friction-cone NNLS: closed-form candidate enumeration

# the six unique entries of a symmetric 3x3 matrix, in the order used by the SoA kernels
_IA = (0, 0, 0, 1, 1, 2)
_IB = (0, 1, 2, 1, 2, 2)


def _quad_coeffs(e: Tensor, f: Tensor) -> Tensor:
    """Coefficients ``k`` with ``e^T M f = k . M6`` for ``M6 = [m00 m01 m02 m11 m12 m22]``;
    ``e, f (3, N)`` -> ``(N, 6)``."""
    cols = []
    for i, j in zip(_IA, _IB, strict=True):
        cols.append(e[i] * f[j] + e[j] * f[i] if i != j else e[i] * f[j])
    return torch.stack(cols, -1)


def _cone_geometry(E: Tensor, check: bool) -> dict[str, Tensor]:
    """Face normals, orientation and triangle-fan data of cones ``E (..., 3, N)``, N >= 3."""
    N = E.shape[-1]
    En = E.roll(-1, -1)
    nraw = torch.linalg.cross(E, En, dim=-2)  # e_i x e_{i+1}, (..., 3, N)
    sig = torch.sign((nraw * E.sum(-1, keepdim=True)).sum(-2).sum(-1))  # (...,)
    nrm = nraw * sig[..., None, None]  # inward face normals
    e0 = E[..., :, :1].expand_as(E)
    fan = torch.linalg.cross(e0, E, dim=-2) * sig[..., None, None]  # sig e_0 x e_i
    Dabs = (E[..., :, :1] * nrm).sum(-2)[..., 1 : N - 1]  # |e_0 . (e_i x e_{i+1})|, i=1..N-2
    if check:
        # ordered, pointed, strictly convex: every edge strictly inside every face's halfspace
        # except the face's own two edges
        dots = (nrm.unsqueeze(-1) * E.unsqueeze(-2)).sum(-3)  # (..., N_face, N_edge)
        scale = nrm.norm(dim=-2).unsqueeze(-1) * E.norm(dim=-2).unsqueeze(-2)
        i = torch.arange(N, device=E.device)
        own = (i[None, :] == i[:, None]) | (i[None, :] == (i[:, None] + 1) % N)
        tol = 1e3 * torch.finfo(E.dtype).eps
        ok = torch.where(own, dots >= -tol * scale, dots > tol * scale)
        if not bool(ok.all()) or not bool((sig != 0).all()):
            raise ValueError(
                "E must be (3, N_f) edges of a pointed convex cone, ordered around it, every "
                "edge extreme (e.g. friction_cone_edges)"
            )
    return {"nrm": nrm, "fan": fan[..., :, 1:N], "Dabs": Dabs}


class FrictionCone:
    """One linearised friction cone: its edges ``(3, N_f)`` and the constant matrices of the
    closed-form cone NNLS, built once per dtype and owned by the instance (no module-level
    cache). ``.to(dtype=, device=)`` returns a converted copy. Every ``E`` argument of this
    module accepts a FrictionCone (its constants are reused) or a plain edge tensor (the
    constants are then built for that call).

    ``FrictionCone(mu, n_f)`` builds :func:`friction_cone_edges`; ``FrictionCone.of(E)`` wraps
    given edges.
    """

    def __init__(
        self,
        mu: float = 0.4,
        n_f: int = 8,
        dtype: torch.dtype | None = None,
        device: Any = None,
        edges: Tensor | None = None,
    ) -> None:
        if edges is None:
            edges = friction_cone_edges(mu, n_f, dtype=dtype, device=device)
        edges = as_tensor(edges, "edges").detach()
        if edges.ndim != 2 or edges.shape[0] != 3 or edges.shape[1] < 1:
            raise ValueError(f"edges must be (3, N_f), got {tuple(edges.shape)}")
        self.edges = edges
        self._consts: dict[tuple, dict[str, Tensor]] = {}

    @classmethod
    def of(cls, E: Tensor) -> FrictionCone:
        return cls(edges=E)

    @property
    def dtype(self) -> torch.dtype:
        return self.edges.dtype

    @property
    def device(self) -> torch.device:
        return self.edges.device

    def to(self, dtype: torch.dtype | None = None, device: Any = None) -> FrictionCone:
        return FrictionCone(edges=self.edges.to(dtype=dtype or self.dtype, device=device))

    def consts(self, dtype: torch.dtype | None = None, check: bool = False) -> dict[str, Tensor]:
        """The cone NNLS constants in ``dtype`` (default the edges'), built on first use; a
        checked build also serves unchecked calls."""
        dt = dtype or self.dtype
        hit = self._consts.get((dt, True)) or (None if check else self._consts.get((dt, False)))
        if hit is None:
            hit = _build_cone_consts(self.edges.to(dt), check)
            self._consts[(dt, check)] = hit
        return hit


def _cone_consts(E: Tensor | FrictionCone, check: bool) -> dict[str, Tensor]:
    """Constant matrices for one cone shared by the batch: a FrictionCone's own (built once),
    or built for this call from edges ``E (3, N)`` (with gradients when ``E`` needs them)."""
    if isinstance(E, FrictionCone):
        return E.consts(check=check)
    if E.requires_grad and torch.is_grad_enabled():
        return _build_cone_consts(E, check)
    return _build_cone_consts(E.detach(), check)


def _build_cone_consts(E: Tensor, check: bool) -> dict[str, Tensor]:
    N = E.shape[-1]
    geo = _cone_geometry(E, check)
    En = E.roll(-1, -1)
    z3 = E.new_zeros(N, 3)
    z6 = E.new_zeros(N, 6)
    C1 = torch.cat(
        (
            torch.cat((_quad_coeffs(E, E), z3), 1),  # p_i = e_i^T M e_i
            torch.cat((_quad_coeffs(En, En), z3), 1),  # p_{i+1}
            torch.cat((_quad_coeffs(E, En), z3), 1),  # q_i = e_i^T M e_{i+1}
            torch.cat((z6, E.T), 1),  # s_i = e_i^T c
            torch.cat((z6, En.T), 1),  # s_{i+1}
        ),
        0,
    )  # (5N, 9) acting on X = [M6; c]
    return {
        "C1": C1,
        "nrm": geo["nrm"],  # (3, N) inward face normals
        "fan": geo["fan"],  # (3, N - 1) sig e_0 x e_i, i = 1..N-1
        "Dabs": geo["Dabs"],  # (N - 2,)
        "E": E,
        "absE": E.abs(),
        "desc": torch.arange(2 * N + 1, 0, -1, dtype=E.dtype, device=E.device)[:, None],
        "rows035": torch.tensor([0, 3, 5], device=E.device),
    }


def _batched_cone_tables(Eb: Tensor) -> dict[str, Tensor]:
    """Per-problem cone tables for edges ``Eb (3, N, b)`` (SoA), as in the shared case."""
    N = Eb.shape[1]
    g = _cone_geometry(Eb.permute(2, 0, 1), False)
    return {
        "nrm": g["nrm"].permute(1, 2, 0),  # (3, N, b)
        "fan": g["fan"].permute(1, 2, 0),  # (3, N - 1, b)
        "Dabs": g["Dabs"].T,  # (N - 2, b)
        "desc": torch.arange(2 * N + 1, 0, -1, dtype=Eb.dtype, device=Eb.device)[:, None],
        "rows035": torch.tensor([0, 3, 5], device=Eb.device),
    }


def _pick(table: Tensor, idx: Tensor) -> Tensor:
    """``table[idx_j, j]`` for a per-problem table ``(N, b)``, or ``table[idx]`` for ``(N,)``."""
    if table.ndim == 1:
        return table.index_select(0, idx)
    return table.gather(0, idx.unsqueeze(0))[0]


def _dot_at(vecs: Tensor, idx: Tensor, v: Tensor) -> Tensor:
    """``vecs[:, idx_j] . v[:, j]`` for ``vecs (3, N)`` or ``(3, N, b)`` and ``v (3, b)``."""
    return _pick(vecs[0], idx) * v[0] + _pick(vecs[1], idx) * v[1] + _pick(vecs[2], idx) * v[2]


def _ldl3(m00, m01, m02, m11, m12, m22, tiny: float):
    """Closed-form ``M = L D L^T`` of a batch of SPD 3x3 matrices (backward stable, unlike the
    adjugate, whose cofactor cancellations cost ~eps*cond(M)^2). Pivots are clamped to
    ``tiny``; the second value is the smallest raw pivot (``> 0`` iff ``M`` is numerically PD)."""
    d0 = m00.clamp_min(tiny)
    l10 = m01 / d0
    l20 = m02 / d0
    d1r = m11 - l10 * m01
    d1 = d1r.clamp_min(tiny)
    t = m12 - l20 * m01
    l21 = t / d1
    d2r = m22 - l20 * m02 - l21 * t
    d2 = d2r.clamp_min(tiny)
    return (l10, l20, l21, d0, d1, d2), torch.minimum(torch.minimum(m00, d1r), d2r)


def _ldl3_solve(F, v: Tensor) -> Tensor:
    """``M^-1 v`` from :func:`_ldl3` factors, ``v (3, b)``."""
    l10, l20, l21, d0, d1, d2 = F
    v0, v1, v2 = v.unbind(0)
    y1 = v1 - l10 * v0
    y2 = v2 - l20 * v0 - l21 * y1
    f2 = y2 / d2
    f1 = y1 / d1 - l21 * f2
    f0 = v0 / d0 - l10 * f1 - l20 * f2
    return torch.stack((f0, f1, f2))


def _cone_kernel(X: Tensor, K: dict, Eb: Tensor | None) -> tuple[Tensor, dict]:
    """Select and solve the optimal candidate for a chunk of cone problems (SoA layout).

    ``X (9, b)`` holds ``[m00 m01 m02 m11 m12 m22 c0 c1 c2]`` per problem (``M = G^T W G``,
    ``c = G^T W w``). ``K`` holds the cone's tables: shared (``E (3, N)``) or, with
    ``Eb (3, N, b)`` per-problem edges, per-problem ones. Returns ``alpha (N, b)`` and a
    context for :func:`_cone_map` (the chosen candidate's linear map ``c -> alpha``).

    Every candidate is evaluated for the whole chunk with float arithmetic only; the selection
    (no autograd) ends in one index per problem, and ``alpha`` is scattered from the chosen
    candidate's closed form, so gradients flow through that candidate only.
    """
    dt, dev = X.dtype, X.device
    tiny = torch.finfo(dt).tiny
    b = X.shape[1]
    m00, m01, m02, m11, m12, m22 = X[:6].unbind(0)
    F3, piv = _ldl3(m00, m01, m02, m11, m12, m22, tiny)
    fstar = _ldl3_solve(F3, X[6:9])

    if Eb is None:
        N = K["E"].shape[1]
        p, pn, q, s, sn = (K["C1"] @ X).split(N, 0)
        NU = K["nrm"].T @ fstar  # (N, b) inward normals . f*
        Fr = K["fan"].T @ fstar  # (N - 1, b)
    else:
        N = Eb.shape[1]
        ME0 = m00 * Eb[0] + m01 * Eb[1] + m02 * Eb[2]
        ME1 = m01 * Eb[0] + m11 * Eb[1] + m12 * Eb[2]
        ME2 = m02 * Eb[0] + m12 * Eb[1] + m22 * Eb[2]
        En = Eb.roll(-1, 1)
        p = Eb[0] * ME0 + Eb[1] * ME1 + Eb[2] * ME2
        q = En[0] * ME0 + En[1] * ME1 + En[2] * ME2
        pn = p.roll(-1, 0)
        s = (Eb * X[6:9, None]).sum(0)
        sn = s.roll(-1, 0)
        NU = (K["nrm"] * fstar[:, None]).sum(0)
        Fr = (K["fan"] * fstar[:, None]).sum(0)

    # faces (e_i, e_{i+1}): beta = H^-1 [s_i, s_{i+1}], H = [[p, q], [q, pn]], by LDL^T:
    # l = q/p, d1 = pn - l q, y1 = s_{i+1} - l s_i; gain = s_i^2/p + y1^2/d1
    ip = p.clamp_min(tiny).reciprocal_()
    lf = q * ip
    d1 = torch.addcmul(pn, lf, q, value=-1.0)
    y1 = torch.addcmul(sn, lf, s, value=-1.0)
    b2 = y1 / d1.clamp_min(tiny)
    b1 = torch.addcmul(s, q, b2, value=-1.0) * ip
    a_e = torch.relu(s) * ip  # edges: 1-D projection (0 = the apex when s_i <= 0)

    with torch.no_grad():
        # gains of the valid candidates, -1 for invalid ones: [interior, faces, edges]
        gains = torch.empty(2 * N + 1, b, dtype=dt, device=dev)
        ok = torch.minimum(b1, b2)
        ok = nonneg(torch.minimum(ok, d1 - 2.0 * tiny, out=ok))
        gf = torch.mul(y1, b2).addcmul_(s, s * ip)
        torch.addcmul(ok - 1.0, ok, gf, out=gains[1 : N + 1])
        torch.mul(a_e, s, out=gains[N + 1 :])
        # interior: f* inside the cone iff on the inner side of every face; then optimal
        is_int = nonneg(torch.minimum(NU.amin(0), piv - tiny))
        torch.add(is_int - 1.0, is_int, alpha=torch.finfo(dt).max, out=gains[0])  # max or -1
        # first index of the maximum: exact 0/1 mask of the maxima, then the lowest index
        mx = gains.amax(0)
        key = torch.addcmul(K["desc"], K["desc"], torch.sub(mx, gains).sign_(), value=-1.0)
        idx = (2 * N + 1) - key.amax(0)  # 0 interior, 1..N faces, N+1..2N edges (float)
        # (ties at gain 0 are harmless: every such candidate has alpha = 0)
        is_edge = (idx - N).clamp_(0.0, 1.0)
        is_face = 1.0 - is_int - is_edge
        f_face = (idx - 1.0).clamp_(0.0, N - 1.0)
        i_face = f_face.long()
        i_face1 = (f_face + 1.0).sub_((f_face - (N - 2.0)).clamp_(0.0, 1.0) * N).long()
        i_edge = (idx - 1.0 - N).clamp_(0.0, N - 1.0).long()
        # triangle fan from e_0 for an interior f*: f* lies in the cone (e_0, e_k, e_{k+1}),
        # k = 1 + #{i in 2..N-2 : f* on the e_{i+1} side of plane(e_0, e_i)}
        k = (1.0 + nonneg(Fr[1 : N - 2]).sum(0)).long()  # (b,), 1..N-2
        is_edge = is_edge * torch.sign(torch.relu(_pick(s, i_edge)))

    sc = is_int / _pick(K["Dabs"], k - 1)
    ctx = {
        "N": N,
        "K": K,
        "Eb": Eb,
        "F3": F3,
        "i_face": i_face,
        "i_face1": i_face1,
        "i_edge": i_edge,
        "k": k,
        "sc": sc,
        "is_face": is_face,
        "ip_f": _pick(ip, i_face) * is_face,
        "l_f": _pick(lf, i_face),
        "q_f": _pick(q, i_face),
        "d1_f": _pick(d1, i_face).clamp_min(tiny),
        "ip_e": _pick(ip, i_edge) * is_edge,
    }
    V = torch.stack(
        (
            _pick(b1, i_face) * is_face,
            _pick(b2, i_face) * is_face,
            _pick(a_e, i_edge) * is_edge,
            _pick(NU, k) * sc,  # Cramer's rule in the triangle cone (e_0, e_k, e_{k+1})
            -_pick(Fr, k) * sc,
            _pick(Fr, k - 1) * sc,
        )
    )
    return _cone_scatter(ctx, V), ctx


def _cone_scatter(ctx: dict, V: Tensor) -> Tensor:
    k = ctx["k"]
    J = torch.stack((ctx["i_face"], ctx["i_face1"], ctx["i_edge"], torch.zeros_like(k), k, k + 1))
    return torch.zeros(ctx["N"], V.shape[1], dtype=V.dtype, device=V.device).scatter_add(0, J, V)


def _cone_map(ctx: dict, v: Tensor) -> Tensor:
    """Apply the chosen candidate's linear map ``c -> alpha`` to ``v (3, b)`` (refinement):
    per-problem scalar work on the chosen candidate only."""
    K = ctx["K"]
    E = K["E"] if ctx["Eb"] is None else ctx["Eb"]
    s_i = _dot_at(E, ctx["i_face"], v)
    s_j = _dot_at(E, ctx["i_face1"], v)
    b2 = (s_j - ctx["l_f"] * s_i) / ctx["d1_f"]
    b1 = (s_i - ctx["q_f"] * b2) * ctx["ip_f"]
    b2 = b2 * ctx["is_face"]
    a = _dot_at(E, ctx["i_edge"], v) * ctx["ip_e"]
    fv = _ldl3_solve(ctx["F3"], v)
    k, sc = ctx["k"], ctx["sc"]
    V = torch.stack(
        (
            b1,
            b2,
            a,
            _dot_at(K["nrm"], k, fv) * sc,
            -_dot_at(K["fan"], k, fv) * sc,
            _dot_at(K["fan"], k - 1, fv) * sc,
        )
    )
    return _cone_scatter(ctx, V)


def _cone_force(alpha: Tensor, K: dict, Eb: Tensor | None) -> Tensor:
    return K["E"] @ alpha if Eb is None else (Eb * alpha.unsqueeze(0)).sum(1)


def _cone_solve_refined(
    X: Tensor, K, Eb, residual, gradc, wt: Tensor, wr: Tensor, certify: bool
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """Kernel + one step of iterative refinement on the true residual, the cost, and a KKT
    certificate.

    ``residual(f) -> (r (m, b), W r (m, b))`` and ``gradc(W r) -> G^T W r (3, b)`` are supplied
    by the caller (:func:`_cone_chunk_soa`); ``wt, wr (m, b)`` are the weights and the
    wrench. The refinement (semi-normal equations with one correction step) is a detached
    correction of size ~eps*cond(M): it restores the accuracy lost by forming ``M = G^T W G``
    without changing the gradients.

    The certificate (``certify``) re-checks the KKT conditions from the residual:
    ``d_j = e_j^T G^T W r`` must be ``<= tol_j`` for every edge and ``>= -tol_j`` on the
    support, with ``tol_j = 64 eps (sum_a |e_ja| |W^1/2 G_a|) (|W^1/2 w| + |W^1/2 G f|)``, a
    bound on the rounding error of ``d_j``. A violation means the closed-form selection was
    misled by rounding in ``M`` (near-ties in very ill-conditioned problems); those problems are
    flagged for the exact fallback.
    """
    alpha, ctx = _cone_kernel(X, K, Eb)
    with torch.no_grad():
        _, Wr = residual(_cone_force(alpha, K, Eb))
        dalpha = _cone_map(ctx, gradc(Wr))
    alpha = (alpha + dalpha).clamp_min(0.0)
    f = _cone_force(alpha, K, Eb)
    r, Wr = residual(f)
    cost = (Wr * r).sum(0)
    bad = None
    if certify:
        with torch.no_grad():
            g = gradc(Wr)
            colnorm = X.index_select(0, K["rows035"]).clamp_min_(0.0).sqrt_()  # |W^1/2 G_a|
            if Eb is None:
                d = K["E"].T @ g
                en = K["absE"].T @ colnorm
            else:
                d = (Eb * g[:, None]).sum(0)
                en = (Eb.abs() * colnorm[:, None]).sum(0)
            # |W^1/2 w| + |W^1/2 G f| <= 2 |W^1/2 w| + |W^1/2 r|
            scale = 2.0 * (wt * wr * wr).sum(0).sqrt() + cost.clamp_min(0.0).sqrt()
            tol = en * (scale * (64.0 * torch.finfo(X.dtype).eps))
            worst = torch.maximum(d, torch.sign(alpha) * d.abs()).sub_(tol).amax(0)
            bad = (worst > 0) | ~torch.isfinite(cost)
    return alpha, f, cost, bad


def _cone_chunk_soa(
    g: Tensor, wr: Tensor, wt: Tensor, K: dict, Eb: Tensor | None, certify: bool
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """One chunk in SoA layout: ``g (m, 3, b)`` the wrench bases, ``wr, wt (m, b)`` wrenches
    and weights. Forms ``X = [M6; c]`` and runs :func:`_cone_solve_refined`."""
    wg = g * wt.unsqueeze(1)
    X = torch.cat(
        (
            (wg[:, 0:1] * g).sum(0),
            (wg[:, 1:2] * g[:, 1:]).sum(0),
            (wg[:, 2] * g[:, 2]).sum(0, keepdim=True),
            (wg * wr.unsqueeze(1)).sum(0),
        ),
        0,
    )

    def residual(f: Tensor) -> tuple[Tensor, Tensor]:
        r = wr - (g * f.unsqueeze(0)).sum(1)
        return r, wt * r

    def gradc(Wr: Tensor) -> Tensor:
        return (g * Wr.unsqueeze(1)).sum(0)

    return _cone_solve_refined(X, K, Eb, residual, gradc, wt, wr, certify)


def cone_nnls_gram(
    X: Tensor, c0: Tensor, E: Tensor, select_dtype: torch.dtype | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """The friction-cone NNLS from its Gram (normal-equation) form, for cost tables.

    Args:
        X: ``(9, b)`` per problem ``[m00 m01 m02 m11 m12 m22 c0 c1 c2]`` with ``M = G^T W G``
            and ``c = G^T W w`` (structure-of-arrays layout, as the kernel works).
        c0: ``(b,)`` ``w^T W w``.
        E: ``(3, N_f)`` a shared cone (as in :func:`cone_nnls`).
        select_dtype: run the candidate selection (the closed-form kernel) in this dtype,
            e.g. float32 for float64 problems (faster: docs/results.md, "Measurements behind
            the code's choices"), then evaluate the cost of the selected force in ``X``'s
            dtype. Rounding ``alpha`` keeps the force on its face, where the cost is
            stationary, so the cost error is second order (measured: 1e-10 relative on SCOPE's
            tables against the float64 path); only a near-tie between two candidates can pick
            the other one, at a cost ~1e-7 relative above the optimum.

    Returns ``(alpha (N_f, b), force (3, b), cost (b,))``, ``cost = c0 - 2 c^T f + f^T M f``.
    Same closed-form selection as :func:`cone_nnls`, but no
    refinement step on the true residual and no certificate: use it where ``M`` is well
    conditioned and a cost error of ~eps * c0 is harmless (CPFGrasp scoring every surface
    sample; its final particles are re-solved by :func:`cone_nnls_from_frame`). No autograd
    guarantees beyond those of the selected candidate's closed form.
    """
    cone = E if isinstance(E, FrictionCone) else None
    E = cone.edges if cone is not None else E
    X, c0, E = as_tensor(X, "X"), as_tensor(c0, "c0"), as_tensor(E, "E")
    if X.ndim != 2 or X.shape[0] != 9:
        raise ValueError(f"X must be (9, b) [M6; c] per problem, got {tuple(X.shape)}")
    if tuple(c0.shape) != (X.shape[1],):
        raise ValueError(f"c0 must be ({X.shape[1]},) to match X, got {tuple(c0.shape)}")
    if E.ndim != 2 or E.shape[0] != 3:
        raise ValueError(f"E must be one shared cone (3, N_f), got {tuple(E.shape)}")
    same_kind(X, "X", c0=c0, E=E)
    sd = X.dtype if select_dtype is None else select_dtype
    if cone is not None:
        K = cone.consts(sd)
    else:
        K = _build_cone_consts(E.detach().to(sd), False)
    b = X.shape[1]
    step = 2 * _cone_chunk(sd)  # no refinement/certificate: a smaller working set
    N = E.shape[-1]
    Xs = X.to(sd)
    alpha = torch.empty(N, b, dtype=sd, device=X.device)
    for s in range(0, b, step):  # chunks keep the working set near the cache
        e = min(b, s + step)
        alpha[:, s:e] = _cone_kernel(Xs[:, s:e], K, None)[0]
    alpha = alpha.to(X.dtype).clamp_min_(0.0)  # (Cramer's rule in the fan: -eps for a zero)
    f0, f1, f2 = force = E.to(X.dtype) @ alpha
    m00, m01, m02, m11, m12, m22, c_0, c_1, c_2 = X
    fMf = m00 * f0 * f0 + m11 * f1 * f1 + m22 * f2 * f2
    fMf += 2.0 * (m01 * f0 * f1 + m02 * f0 * f2 + m12 * f1 * f2)
    cost = (c0 - 2.0 * (c_0 * f0 + c_1 * f1 + c_2 * f2) + fMf).clamp_min_(0.0)
    return alpha, force, cost


def _prep_edges(E: Tensor | FrictionCone, ref: Tensor, ref_name: str) -> Tensor:
    E = as_tensor(E.edges if isinstance(E, FrictionCone) else E, "E")
    same_kind(ref, ref_name, E=E)
    if E.ndim < 2 or E.shape[-2] != 3 or E.shape[-1] < 1:
        raise ValueError(f"E must be (3, N_f) or (..., 3, N_f), got {tuple(E.shape)}")
    return E


def cone_nnls(
    G: Tensor,
    E: Tensor,
    w: Tensor,
    weight: Tensor,
    *,
    weight_kind: str = "auto",
    check: bool = True,
    certify: bool = True,
) -> ConeNNLSResult:
    """Friction-cone NNLS ``min_{alpha >= 0} (w - G E alpha)^T W (w - G E alpha)``, exact.

    Args:
        G: ``(..., 6, 3)`` wrench basis of the contact (any ``(..., m, 3)`` of full column rank
            works; see :func:`contact_wrench_basis`).
        E: ``(3, N_f)`` or ``(..., 3, N_f)`` cone edges in the contact frame, ordered around a
            pointed convex cone with every edge extreme (:func:`friction_cone_edges`). A shared
            ``(3, N_f)`` cone is the fast path (its tables are cached per tensor).
        w: ``(..., 6)`` measured wrench.
        weight: ``(..., 6)`` the positive diagonal of ``W``, or ``(..., 6, 6)`` a full SPD ``W``
            (whitened by its Cholesky factor, then solved as the diagonal case).
        weight_kind: ``"auto"`` (last two dims ``(6, 6)`` mean a full matrix), ``"diagonal"``
            or ``"full"``.
        check: validate shapes and values (NaN/inf, positive / SPD weight, cone ordering).
        certify: re-check the KKT conditions of every solution from its residual and re-solve
            the (rare) failures with :func:`nnls`; ``False`` skips both (faster:
            docs/results.md, "Measurements behind the code's choices").

    Returns:
        :class:`ConeNNLSResult` ``(alpha (..., N_f), force (..., 3), cost (...,))``.

    Method: with ``M = G^T W G`` and ``c = G^T W w`` the fit is the ``M``-metric projection of
    ``f* = M^{-1} c`` onto the cone. The candidates are ``f*`` itself (valid iff it is on the
    inner side of every face, and then optimal), the projection onto each face
    ``(e_i, e_{i+1})`` (valid iff both coefficients are >= 0), onto each edge, and the apex,
    all in closed form (3x3 and 2x2 ``LDL^T``, 1-D); otherwise the valid candidate of largest
    gain ``w^T W w - cost`` wins (ties: faces before edges, lower index first), which by
    convexity is the global minimiser. One step of iterative refinement on the true residual
    then restores the accuracy lost by forming ``M`` (normal equations), and the cost is
    evaluated from the residual ``w - G E alpha``, so it stays accurate when it is tiny. With
    ``certify``, ``d = E^T G^T W r`` is compared with a rounding-error bound (``d_j <= tol_j``
    for all edges, ``|d_j| <= tol_j`` on the support); violations -- near-ties misjudged in
    very ill-conditioned ``M`` -- go to the exact :func:`nnls`.

    Non-uniqueness: for ``N_f >= 4`` an interior ``f*`` has many ``alpha``. The one returned is
    the triangle-fan decomposition from edge 0: ``f*`` lies in a triangle cone
    ``(e_0, e_k, e_{k+1})``, ``k = 1..N_f-2`` (the largest such ``k`` on shared boundaries), and
    ``alpha`` is supported on those three edges (Cramer's rule). Deterministic; continuous
    within each triangle.

    Differentiable: gradients flow through the chosen candidate's closed form, which by the
    envelope theorem gives the exact gradient of ``cost`` w.r.t. ``G``, ``w``, ``weight`` and
    ``E`` (and of ``alpha`` / ``force`` where the active set is locally constant). ``G`` must
    have full column rank (``M`` positive definite); a numerically singular ``M`` drops the
    interior candidate (the result stays feasible). ``N_f < 3`` falls back to :func:`nnls`.
    """
    G, w, weight = as_tensors(G=G, w=w, weight=weight)
    same_kind(G, "G", w=w, weight=weight)
    if G.ndim < 2 or G.shape[-1] != 3:
        raise ValueError(f"G must be (..., 6, 3), got {tuple(G.shape)}")
    m = G.shape[-2]
    cone = E if isinstance(E, FrictionCone) else None
    E = _prep_edges(E, G, "G")
    if w.ndim < 1 or w.shape[-1] != m:
        raise ValueError(f"w must be (..., {m}) to match G (..., {m}, 3), got {tuple(w.shape)}")
    full = weight_is_full(weight, m, weight_kind)
    check_weight(weight, m, full, check)
    N = E.shape[-1]
    e_batch = E.shape[:-2]
    w_batch = weight.shape[: weight.ndim - (2 if full else 1)]
    batch = batch_shape(G=G.shape[:-2], E=e_batch, w=w.shape[:-1], weight=w_batch)
    if check:
        check_finite(G=G, E=E, w=w)
    if full:
        Lt = whiten_full(weight)
        G = Lt @ G
        w = (Lt @ w.unsqueeze(-1)).squeeze(-1)
        weight = torch.ones_like(w)
    if N < 3:
        B_ = G @ E
        alpha, cost = nnls(B_, w, weight, weight_kind="diagonal", check=False)
        force = (E @ alpha.unsqueeze(-1)).squeeze(-1)
        return ConeNNLSResult(alpha.expand(*batch, N), force.expand(*batch, 3), cost.expand(batch))

    B = math.prod(batch)
    Gf = G.expand(*batch, m, 3).reshape(B, m * 3)
    wf = w.expand(*batch, m).reshape(B, m)
    Wf = weight.expand(*batch, m).reshape(B, m)
    shared = len(e_batch) == 0
    K = _cone_consts(cone if cone is not None else E, check) if shared else None
    if not shared:
        if check:
            _cone_geometry(E, True)
        Ef = E.expand(*batch, 3, N).reshape(B, 3 * N)

    def chunk(s: int, e: int):
        g = Gf[s:e].T.contiguous().view(m, 3, e - s)
        Eb = None if shared else Ef[s:e].T.contiguous().view(3, N, e - s)
        Kc = K if shared else _batched_cone_tables(Eb)
        return _cone_chunk_soa(g, wf[s:e].T.contiguous(), Wf[s:e].T.contiguous(), Kc, Eb, certify)

    def fallback(idx: Tensor):
        Eb = E if shared else Ef[idx].view(-1, 3, N)
        return _nnls_fallback(Gf[idx].view(-1, m, 3), Eb, wf[idx], Wf[idx])

    return _run_chunks(chunk, B, batch, N, G, needs_grad(G, E, w, weight), fallback)


def _run_chunks(chunk, B: int, batch, N: int, ref: Tensor, grad: bool, fallback) -> ConeNNLSResult:
    """Run ``chunk(s, e) -> (alpha (N, b), f (3, b), cost (b,), bad (b,) | None)`` over the
    flattened batch, then re-solve the flagged problems with ``fallback(idx)``."""
    dt, dev = ref.dtype, ref.device
    if B == 0:
        return ConeNNLSResult(
            torch.zeros(*batch, N, dtype=dt, device=dev),
            torch.zeros(*batch, 3, dtype=dt, device=dev),
            torch.zeros(batch, dtype=dt, device=dev),
        )
    bads = []
    step = _cone_chunk(dt)
    if grad:
        parts = [chunk(s, min(B, s + step)) for s in range(0, B, step)]
        alpha = torch.cat([p[0] for p in parts], 1).T
        force = torch.cat([p[1] for p in parts], 1).T
        cost = torch.cat([p[2] for p in parts], 0)
        bads = [p[3] for p in parts if p[3] is not None]
    else:
        alpha = torch.empty(B, N, dtype=dt, device=dev)
        force = torch.empty(B, 3, dtype=dt, device=dev)
        cost = torch.empty(B, dtype=dt, device=dev)
        with torch.no_grad():
            for s in range(0, B, step):
                e = min(B, s + step)
                a, f, c, bad = chunk(s, e)
                alpha[s:e] = a.T
                force[s:e] = f.T
                cost[s:e] = c
                if bad is not None:
                    bads.append(bad)
    if bads:
        idx = torch.cat(bads).nonzero()[:, 0]
        if idx.numel():
            a_fb, f_fb, c_fb = fallback(idx)
            if grad:
                alpha = alpha.index_put((idx,), a_fb)
                force = force.index_put((idx,), f_fb)
                cost = cost.index_put((idx,), c_fb)
            else:
                alpha[idx] = a_fb
                force[idx] = f_fb
                cost[idx] = c_fb
    return ConeNNLSResult(alpha.reshape(*batch, N), force.reshape(*batch, 3), cost.reshape(batch))


def _nnls_fallback(Gb: Tensor, Eb: Tensor, wb: Tensor, Wb: Tensor):
    """Exact general NNLS (in float64) for the few problems whose certificate failed."""
    dt = Gb.dtype
    G64, E64 = Gb.to(torch.float64), Eb.to(torch.float64)
    alpha, cost = nnls(
        G64 @ E64, wb.to(torch.float64), Wb.to(torch.float64), weight_kind="diagonal", check=False
    )
    force = (E64 @ alpha.unsqueeze(-1)).squeeze(-1)
    return alpha.to(dt), force.to(dt), cost.to(dt)


def cone_nnls_from_frame(
    R: Tensor,
    p: Tensor,
    E: Tensor,
    w: Tensor,
    weight: Tensor,
    *,
    weight_kind: str = "auto",
    check: bool = True,
    certify: bool = True,
) -> ConeNNLSResult:
    """:func:`cone_nnls` for ``G = [R; [p]x R]`` given by the contact frame.

    Args:
        R: ``(..., 3, 3)`` rotation taking contact-frame vectors into the measurement frame.
        p: ``(..., 3)`` contact point in the measurement frame.
        E, w, weight, weight_kind, check, certify: as in :func:`cone_nnls`.

    Same result as ``cone_nnls(contact_wrench_basis(R, p), E, w, weight)``, without building
    the batch-first ``(..., 6, 3)`` tensor: for a diagonal weight and a shared cone, each
    chunk's ``G`` is assembled directly in the kernel's structure-of-arrays layout from ``R``
    and ``p`` (12 numbers per problem read instead of 18). (Forming ``M = R^T (diag(d_f) +
    [p]x^T diag(d_t) [p]x) R`` in closed form instead was measured slower in eager PyTorch,
    because the residual and the certificate need ``G`` anyway.) A full ``W`` or per-problem
    edges go through :func:`contact_wrench_basis` and :func:`cone_nnls`.
    """
    R, p, w, weight = as_tensors(R=R, p=p, w=w, weight=weight)
    same_kind(R, "R", p=p, w=w, weight=weight)
    if R.ndim < 2 or tuple(R.shape[-2:]) != (3, 3):
        raise ValueError(f"R must be (..., 3, 3), got {tuple(R.shape)}")
    if p.ndim < 1 or p.shape[-1] != 3:
        raise ValueError(f"p must be (..., 3), got {tuple(p.shape)}")
    if w.ndim < 1 or w.shape[-1] != 6:
        raise ValueError(f"w must be (..., 6), got {tuple(w.shape)}")
    full = weight_is_full(weight, 6, weight_kind)
    cone = E if isinstance(E, FrictionCone) else None
    E = _prep_edges(E, R, "R")
    if full or E.ndim > 2 or E.shape[-1] < 3:
        return cone_nnls(
            contact_wrench_basis(R, p),
            E,
            w,
            weight,
            weight_kind=weight_kind,
            check=check,
            certify=certify,
        )
    check_weight(weight, 6, False, check)
    batch = batch_shape(R=R.shape[:-2], p=p.shape[:-1], w=w.shape[:-1], weight=weight.shape[:-1])
    if check:
        check_finite(R=R, p=p, E=E, w=w)
    N = E.shape[-1]
    B = math.prod(batch)
    Rf = R.expand(*batch, 3, 3).reshape(B, 9)
    pf = p.expand(*batch, 3).reshape(B, 3)
    wf = w.expand(*batch, 6).reshape(B, 6)
    Wf = weight.expand(*batch, 6).reshape(B, 6)
    K = _cone_consts(cone if cone is not None else E, check)

    def chunk(s: int, e: int):
        Rt = Rf[s:e].T.contiguous().view(3, 3, e - s)  # Rt[i, j] = R_ij
        px, py, pz = pf[s:e].T.contiguous()
        # G = [R; [p]x R] in SoA, (6, 3, b): torque rows p x (column of R)
        g = torch.cat(
            (
                Rt,
                (py * Rt[2] - pz * Rt[1]).unsqueeze(0),
                (pz * Rt[0] - px * Rt[2]).unsqueeze(0),
                (px * Rt[1] - py * Rt[0]).unsqueeze(0),
            ),
            0,
        )
        return _cone_chunk_soa(g, wf[s:e].T.contiguous(), Wf[s:e].T.contiguous(), K, None, certify)

    def fallback(idx: Tensor):
        G = contact_wrench_basis(Rf[idx].view(-1, 3, 3), pf[idx])
        return _nnls_fallback(G, E, wf[idx], Wf[idx])

    return _run_chunks(chunk, B, batch, N, R, needs_grad(R, p, E, w, weight), fallback)

"""The original contact particle filter (Manuelli & Tedrake 2016): a contact on the robot's own
links, located from the residual joint torques ``gamma`` of the momentum observer.

Measurement model (the paper's CPF QP): a point contact at surface point ``r`` (outward normal
``n``, on the link moved by joints ``1..k``) pushes with a force ``f = R_c E alpha`` from the
polyhedral friction cone (``E``: :func:`~scope_torch.nnls.friction_cone_edges`, contact frame z
= ``n``, so the force points into the link), and produces ``tau = J_v(r)^T f`` with ``J_v(r)``
the point's position Jacobian (columns ``z_j x (r - o_j)`` for ``j <= k``, zero after). The
particle's cost is

    QP(gamma | r) = min_{alpha >= 0} (gamma - G E alpha)^T Sigma^-1 (gamma - G E alpha),
    G = J_v^T R_c

with ``Sigma = diag(sigma_tau^2)`` the joint-torque noise. ``G`` is ``(n, 3)``, so
this is again a projection onto a 3-D cone in the metric ``G^T Sigma^-1 G``: solved exactly and
in batch by :func:`~scope_torch.nnls.cone_nnls`. ``log p = spread * QP / qp_scale`` (the
authors' -0.5 and 10), normalised with logsumexp.

Measurements: :meth:`RobotCPF.run` takes one residual vector per trial (one sample, or the
bias-corrected mean of a steady-contact window, :func:`~scope_torch.observer.window_residual`,
with its predicted std as ``sigma_tau``) and makes ``n_steps`` updates with it (the paper's
Alg. 1); :meth:`RobotCPF.run_series` takes the window's samples ``(..., T, n)`` and makes one
update per sample (the CPF of Manuelli & Tedrake as a filter over time). ``gain_std`` adds a
relative (gain / model) error that no steady-window calibration sees. docs/proprioception.md
compares the three measurement models of :func:`eval_robot_cpf`.

Surface: deterministic samples (~3 mm apart) with outward normals on every collision
primitive of the moving links (capsules, cylinders, boxes, spheres; :func:`robot_surface`),
stored in the frame of the body that moves them (the hand and the fingers, at a fixed gripper
width, belong to link 7's body). Samples buried inside another primitive of the same body are
dropped once; at run time, samples buried inside another body's primitive at the trial's
``q`` (the overlapping capsules at the joints, the base box) are masked out, so particles live on
the outer surface of the arm.

Motion model: a uniform step in a +-``step_size`` box (default 1 cm) in the base frame, then a
snap to the nearest valid surface sample of *any* link, so particles cross between links. The
nearest-sample lookup is a hash grid built per trial (cell >= sqrt(3) * step_size, the largest
distance to the nearest sample, so the 27 neighbouring cells hold the exact answer), batched over
trials and particles with ragged candidate lists (no Python loop over either).

Initialisation: ``n_init`` samples drawn uniformly over the valid surface are scored once and
low-variance resampled down to ``n_particles`` (a cheap first sweep over the whole arm); then
``n_steps - 1`` rounds of resample, move, score.

Observability (report per link): a contact on the link moved by joints ``1..k`` is seen by
``k`` torques only. A pure force has 5 degrees of freedom (its line of action and magnitude), so
with ``k >= 5`` (``panda_link5`` ... ``panda_link7``, the hand, the fingers) the line of action
is determined and the cone picks its entry point; on ``panda_link4`` a one-parameter family of
lines explains the torques, on ``panda_link3`` a two-parameter family, and ``panda_link1`` /
``panda_link2`` contacts are hopeless with a single contact model.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from . import geometry as geo
from .cpf import NoContactError
from .dynamics import RigidBodyDynamics, _mv, dynamics_model
from .nnls import cone_nnls, friction_cone_edges
from .resample import low_variance_resample, normalize_log_weights

__all__ = [
    "RobotCPF",
    "RobotCPFConfig",
    "RobotCPFDraws",
    "RobotContactBelief",
    "RobotSurface",
    "contact_jacobians",
    "eval_robot_cpf",
    "format_robot_cpf",
    "primitive_sdf",
    "robot_surface",
    "sample_primitive_surface",
    "MEASUREMENTS",
    "default_eval_config",
    "EVAL_LINKS",
]

#: links of the default evaluation: those with >= 5 joints before them (see module docstring)
EVAL_LINKS = ("panda_link5", "panda_link6", "panda_link7", "panda_hand")


# --------------------------------------------------------------------------------------------
# primitives: surface samples and signed distances (primitive frame; capsule/cylinder axis z)
# --------------------------------------------------------------------------------------------


def _fib_sphere(n: int, upper_only: bool = False) -> np.ndarray:
    """``n`` near-uniform unit vectors (Fibonacci lattice); the upper hemisphere only if asked."""
    m = 2 * n if upper_only else n
    k = np.arange(m) + 0.5
    z = 1.0 - 2.0 * k / m
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    th = math.pi * (3.0 - math.sqrt(5.0)) * k
    v = np.stack([r * np.cos(th), r * np.sin(th), z], -1)
    return v[z > 0] if upper_only else v


def _side(radius: float, length: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    nt = max(3, round(2 * math.pi * radius / h))
    nz = max(1, round(length / h))
    th = 2 * math.pi * (np.arange(nt) + 0.5) / nt
    z = -length / 2 + length * (np.arange(nz) + 0.5) / nz
    T, Z = np.meshgrid(th, z, indexing="ij")
    n = np.stack([np.cos(T), np.sin(T), np.zeros_like(T)], -1).reshape(-1, 3)
    p = n * radius
    p[:, 2] = Z.reshape(-1)
    return p, n


def _disk(radius: float, h: float) -> np.ndarray:
    m = max(1, round(math.pi * radius**2 / h**2))
    k = np.arange(m) + 0.5
    r = radius * np.sqrt(k / m)
    th = math.pi * (3.0 - math.sqrt(5.0)) * k
    return np.stack([r * np.cos(th), r * np.sin(th), np.zeros_like(r)], -1)


def sample_primitive_surface(
    kind: str, params: dict[str, Any], spacing: float
) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic surface samples ``(S, 3)`` and outward unit normals ``(S, 3)`` of one
    primitive in its own frame, about ``spacing`` metres apart (float64 numpy).

    ``kind``: ``"capsule"`` / ``"cylinder"`` (``radius``, ``length`` of the cylindrical part
    along z, centred), ``"box"`` (``size`` full edges), ``"sphere"`` (``radius``).
    """
    h = float(spacing)
    if not h > 0:
        raise ValueError(f"spacing must be > 0, got {spacing}")
    if kind == "sphere":
        r = float(params["radius"])
        n = _fib_sphere(max(4, round(4 * math.pi * r * r / (h * h))))
        return n * r, n
    if kind in ("capsule", "cylinder"):
        r, L = float(params["radius"]), float(params["length"])
        ps, ns = _side(r, L, h)
        if kind == "capsule":
            cap = _fib_sphere(max(2, round(2 * math.pi * r * r / (h * h))), upper_only=True)
            top = cap * r + np.array([0.0, 0.0, L / 2])
            bot = cap * np.array([1.0, 1.0, -1.0]) * r - np.array([0.0, 0.0, L / 2])
            pts = [ps, top, bot]
            nrm = [ns, cap, cap * np.array([1.0, 1.0, -1.0])]
        else:
            d = _disk(r, h)
            pts = [ps, d + np.array([0, 0, L / 2]), d - np.array([0, 0, L / 2])]
            nrm = [
                ns,
                np.tile([0.0, 0.0, 1.0], (len(d), 1)),
                np.tile([0.0, 0.0, -1.0], (len(d), 1)),
            ]
        return np.concatenate(pts), np.concatenate(nrm)
    if kind == "box":
        size = np.asarray(params["size"], dtype=np.float64)
        pts, nrm = [], []
        for ax in range(3):
            u, v = [a for a in range(3) if a != ax]
            nu = max(1, round(size[u] / h))
            nv = max(1, round(size[v] / h))
            cu = (np.arange(nu) + 0.5) / nu * size[u] - size[u] / 2
            cv = (np.arange(nv) + 0.5) / nv * size[v] - size[v] / 2
            U, V = np.meshgrid(cu, cv, indexing="ij")
            for s in (-1.0, 1.0):
                p = np.zeros((U.size, 3))
                p[:, u], p[:, v], p[:, ax] = U.reshape(-1), V.reshape(-1), s * size[ax] / 2
                n = np.zeros_like(p)
                n[:, ax] = s
                pts.append(p)
                nrm.append(n)
        return np.concatenate(pts), np.concatenate(nrm)
    raise ValueError(f"unknown primitive type {kind!r}")


def primitive_sdf(kind: str, params: dict[str, Any], x: torch.Tensor) -> torch.Tensor:
    """Signed distance ``(...)`` of points ``x (..., 3)`` (primitive frame) to a primitive;
    negative inside."""
    if kind == "sphere":
        return x.norm(dim=-1) - params["radius"]
    if kind == "capsule":
        L = params["length"]
        z = x[..., 2].clamp(-L / 2, L / 2)
        d = x.clone()
        d[..., 2] = x[..., 2] - z
        return d.norm(dim=-1) - params["radius"]
    if kind == "cylinder":
        dr = x[..., :2].norm(dim=-1) - params["radius"]
        dz = x[..., 2].abs() - params["length"] / 2
        out = torch.stack([dr, dz], -1)
        return out.amax(-1).clamp(max=0.0) + out.clamp(min=0.0).norm(dim=-1)
    if kind == "box":
        half = torch.as_tensor(params["size"], dtype=x.dtype, device=x.device) / 2
        qd = x.abs() - half
        return qd.clamp(min=0.0).norm(dim=-1) + qd.amax(-1).clamp(max=0.0)
    raise ValueError(f"unknown primitive type {kind!r}")


# --------------------------------------------------------------------------------------------
# the robot's surface
# --------------------------------------------------------------------------------------------


@dataclass
class RobotSurface:
    """Surface samples of the robot's moving links, in the frames of their bodies (float64).

    ``points``, ``normals`` (S, 3) in the body frame; ``frames`` (S, 3, 3) contact frames
    (z = outward normal); ``body`` (S,) index of the joint body that moves the sample (0-based,
    ``k`` means joints ``0..k`` move it); ``link`` (S,) index into ``link_names``; ``prims``
    every primitive of the robot (including fixed ones, as occluders) as
    ``(body, kind, params, T_body_prim (4, 4))``; ``spacing`` metres; ``spans`` the contiguous
    sample range of each body with its bounding sphere ``(body, start, end, centre, radius)``.
    """

    points: torch.Tensor
    normals: torch.Tensor
    frames: torch.Tensor
    body: torch.Tensor
    link: torch.Tensor
    link_names: list[str]
    prims: list[tuple[int, str, dict[str, Any], np.ndarray]]
    spacing: float
    gripper_width: float
    spans: list[tuple[int, int, int, np.ndarray, float]] = field(default_factory=list, repr=False)
    _cache: dict = field(default_factory=dict, repr=False)

    def as_(self, dtype: torch.dtype, device: Any) -> dict[str, torch.Tensor]:
        key = (dtype, str(device))
        if key not in self._cache:
            self._cache[key] = {
                "points": self.points.to(dtype=dtype, device=device),
                "normals": self.normals.to(dtype=dtype, device=device),
                "frames": self.frames.to(dtype=dtype, device=device),
                "body": self.body.to(device),
                "link": self.link.to(device),
            }
        return self._cache[key]

    def link_index(self, name: str) -> int:
        if name not in self.link_names:
            raise ValueError(f"no surface samples on link {name!r}; links: {self.link_names}")
        return self.link_names.index(name)


_SURFACES: dict[tuple, RobotSurface] = {}


def robot_surface(
    robot: Any, spacing: float = 0.003, gripper_width: float | None = None
) -> RobotSurface:
    """The (cached) :class:`RobotSurface` of a robot's moving links.

    ``gripper_width`` (m) places the fingers (default 0.08, fully open) for their samples and
    for the dynamics' locked finger joints.
    """
    width = 0.08 if gripper_width is None else float(gripper_width)
    key = (str(robot.urdf_path), tuple(robot.joint_names), float(spacing), width)
    if key in _SURFACES:
        return _SURFACES[key]
    dyn = dynamics_model(robot, width)
    prims = []
    for p in robot.collision_primitives:
        body, T_bl = dyn._link(p["link"])
        T = T_bl @ p["T_link_prim"].detach().cpu().to(torch.float64).numpy()
        prims.append((body, p["type"], dict(p["params"]), T, p["link"]))
    link_names: list[str] = []
    pts_all, nrm_all, body_all, link_all = [], [], [], []
    for i, (body, kind, par, T, link) in enumerate(prims):
        if body < 0:
            continue
        p, n = sample_primitive_surface(kind, par, spacing)
        p = p @ T[:3, :3].T + T[:3, 3]
        n = n @ T[:3, :3].T
        # drop samples inside another primitive of the same body (static)
        keep = np.ones(len(p), dtype=bool)
        for j, (b2, k2, par2, T2, _) in enumerate(prims):
            if j == i or b2 != body:
                continue
            xl = (p - T2[:3, 3]) @ T2[:3, :3]
            keep &= primitive_sdf(k2, par2, torch.as_tensor(xl)).numpy() > -1e-9
        if link not in link_names:
            link_names.append(link)
        pts_all.append(p[keep])
        nrm_all.append(n[keep])
        body_all.append(np.full(int(keep.sum()), body))
        link_all.append(np.full(int(keep.sum()), link_names.index(link)))
    body = np.concatenate(body_all)
    order = np.argsort(body, kind="stable")  # samples of one body are contiguous
    pts = torch.as_tensor(np.concatenate(pts_all)[order])
    nrm = torch.as_tensor(np.concatenate(nrm_all)[order])
    body = body[order]
    spans = []
    for k in np.unique(body):
        sel = np.nonzero(body == k)[0]
        P = pts[sel].numpy()
        centre = 0.5 * (P.min(0) + P.max(0))
        spans.append(
            (
                int(k),
                int(sel[0]),
                int(sel[-1]) + 1,
                centre,
                float(np.linalg.norm(P - centre, axis=1).max()),
            )
        )
    surf = RobotSurface(
        points=pts,
        normals=nrm,
        frames=geo.rotation_from_z(nrm),
        body=torch.as_tensor(body).long(),
        link=torch.as_tensor(np.concatenate(link_all)[order]).long(),
        link_names=link_names,
        prims=[(b, k, par, T) for (b, k, par, T, _) in prims],
        spacing=float(spacing),
        gripper_width=width,
        spans=spans,
    )
    _SURFACES[key] = surf
    return surf


def _body_poses(dyn: RigidBodyDynamics, q: torch.Tensor):
    kin = dyn._kinematics(q)
    c = dyn._c(q.dtype, q.device)
    return kin.R, kin.p, _mv(kin.R, c["axis"])


def _world_samples(surf_t: dict, R: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Sample points and normals (B, S, 3) in the base frame (a loop over the few bodies)."""
    B = R.shape[0]
    S = surf_t["points"].shape[0]
    X = torch.empty(B, S, 3, dtype=R.dtype, device=R.device)
    Nw = torch.empty_like(X)
    body = surf_t["body"]
    for k in torch.unique(body).tolist():
        idx = torch.nonzero(body == k)[:, 0]
        Rk = R[:, k]  # (B, 3, 3)
        X[:, idx] = surf_t["points"][idx] @ Rk.transpose(-1, -2) + p[:, k, None, :]
        Nw[:, idx] = surf_t["normals"][idx] @ Rk.transpose(-1, -2)
    return X, Nw


def _prim_pose(T: np.ndarray, b: int, R: torch.Tensor, p: torch.Tensor):
    """World pose (R (B, 3, 3), p (B, 3)) of a primitive fixed to body ``b`` (-1: the base)."""
    Tt = torch.as_tensor(T).to(dtype=R.dtype, device=R.device)
    if b < 0:
        return Tt[:3, :3].expand(R.shape[0], 3, 3), Tt[:3, 3].expand(R.shape[0], 3)
    return R[:, b] @ Tt[:3, :3], _mv(R[:, b], Tt[:3, 3]) + p[:, b]


def _prim_radius(kind: str, par: dict[str, Any]) -> float:
    if kind == "box":
        return 0.5 * float(np.linalg.norm(par["size"]))
    if kind in ("capsule", "cylinder"):
        extra = par["radius"] if kind == "capsule" else 0.0
        return float(math.hypot(par["radius"], par["length"] / 2) + extra)
    return float(par["radius"])


def _buried(
    surf: RobotSurface, X: torch.Tensor, R: torch.Tensor, p: torch.Tensor, tol: float
) -> torch.Tensor:
    """(B, S) samples deeper than ``tol`` inside a primitive of another body at these poses.

    ``X (B, S, 3)`` are the surface samples in the base frame. Bounding spheres prune the work:
    a body's samples are tested against a primitive only in the trials where their spheres
    overlap, and then only the samples inside the primitive's sphere.
    """
    B, S = X.shape[:2]
    out = torch.zeros(B, S, dtype=torch.bool, device=X.device)
    centres = []
    for k, _s, _e, c, _r in surf.spans:
        ct = torch.as_tensor(c).to(dtype=X.dtype, device=X.device)
        centres.append(_mv(R[:, k], ct) + p[:, k])
    for b2, kind, par, T in surf.prims:
        Rp, pp = _prim_pose(T, b2, R, p)
        rad = _prim_radius(kind, par) + tol
        for (k, s0, s1, _c, rk), ck in zip(surf.spans, centres, strict=True):
            if k == b2:
                continue
            tb = torch.nonzero((ck - pp).norm(dim=-1) < rk + rad)[:, 0]
            if tb.numel() == 0:
                continue
            Xs = X[tb, s0:s1]
            near = (Xs - pp[tb, None, :]).square().sum(-1) < rad * rad
            ti, si = torch.nonzero(near, as_tuple=True)
            if ti.numel() == 0:
                continue
            rows = tb[ti]
            xl = ((Xs[ti, si] - pp[rows])[:, None, :] @ Rp[rows])[:, 0]
            out[rows, si + s0] |= primitive_sdf(kind, par, xl) < -tol
    return out


def contact_jacobians(
    z: torch.Tensor, o: torch.Tensor, x: torch.Tensor, body: torch.Tensor, prismatic=None
) -> torch.Tensor:
    """Transposed position Jacobians ``J_v^T (..., n, 3)`` of points ``x (..., 3)`` moved by
    joints ``0..body (...)``, with joint axes ``z`` and origins ``o`` ``(..., n, 3)`` in the base
    frame (all leading dimensions broadcast). Row ``j`` is ``z_j x (x - o_j)`` (``z_j`` for a
    prismatic joint) for ``j <= body``, zero after: ``tau = J_v^T f``."""
    n = z.shape[-2]
    lever = x[..., None, :] - o
    zz, lever = torch.broadcast_tensors(z, lever)
    rows = torch.linalg.cross(zz, lever)
    if prismatic is not None and bool(prismatic.any()):
        rows = torch.where(prismatic[:, None], zz, rows)
    mask = torch.arange(n, device=x.device) <= body[..., None]
    return rows * mask[..., None].to(rows.dtype)


# --------------------------------------------------------------------------------------------
# nearest-sample lookup: a hash grid per trial
# --------------------------------------------------------------------------------------------


_OFFSETS = torch.tensor(
    [[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], dtype=torch.long
)


class TrialGrid:
    """Exact nearest valid sample within ``cell`` of a query, for a batch of trials.

    Args:
        X: ``(B, S, 3)`` sample points per trial; valid: ``(B, S)`` which ones may be returned;
        cell: grid cell size; any query with a valid sample within ``cell`` gets the exact
            nearest valid sample (ties: the lowest index).
    """

    def __init__(self, X: torch.Tensor, valid: torch.Tensor, cell: float) -> None:
        B, S, _ = X.shape
        self.X, self.cell, self.B, self.S = X, float(cell), B, S
        big = torch.tensor(torch.finfo(X.dtype).max, dtype=X.dtype, device=X.device)
        lo = torch.where(valid[..., None], X, big).amin(1) - self.cell  # (B, 3)
        self.lo = torch.where(torch.isfinite(lo) & (lo < big / 2), lo, torch.zeros_like(lo))
        ijk = torch.floor((X - self.lo[:, None]) / self.cell).long().clamp(min=0)
        vijk = ijk[valid]
        self.dims = (vijk.amax(0) + 2) if vijk.numel() else torch.ones(3, dtype=torch.long)
        d0, d1, d2 = (int(v) for v in self.dims)
        if B * d0 * d1 * d2 > 2**62:
            raise ValueError("hash grid too large: check the sample coordinates")
        b = torch.arange(B, device=X.device)[:, None]
        key = ((b * d0 + ijk[..., 0]) * d1 + ijk[..., 1]) * d2 + ijk[..., 2]
        key = torch.where(valid, key, torch.full_like(key, B * d0 * d1 * d2))
        self.skey, self.order = torch.sort(key.reshape(-1))

    def query(self, x: torch.Tensor, chunk: int = 4096) -> tuple[torch.Tensor, torch.Tensor]:
        """``x (B, N, 3)`` -> (sample index (B, N), found (B, N) bool)."""
        B, N, _ = x.shape
        tb = torch.arange(B, device=x.device).repeat_interleave(N)
        idx, found = self.query_points(tb, x.reshape(B * N, 3), chunk)
        return idx.reshape(B, N), found.reshape(B, N)

    def query_points(
        self, trial: torch.Tensor, x: torch.Tensor, chunk: int = 4096
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Points ``x (M, 3)`` of trials ``trial (M,)`` -> (sample index (M,), found (M,))."""
        M = x.shape[0]
        d0, d1, d2 = (int(v) for v in self.dims)
        cell = torch.floor((x - self.lo[trial]) / self.cell).long()
        nb = cell[:, None, :] + _OFFSETS.to(x.device)  # (M, 27, 3)
        inside = ((nb >= 0) & (nb < self.dims.to(x.device))).all(-1)
        b = trial[:, None]
        key = ((b * d0 + nb[..., 0]) * d1 + nb[..., 1]) * d2 + nb[..., 2]
        key = torch.where(inside, key, torch.full_like(key, -1))
        xq = x
        Xf = self.X.reshape(-1, 3)
        B = self.B
        best = torch.full((M,), -1, dtype=torch.long, device=x.device)
        for s in range(0, M, chunk):
            kq = key[s : s + chunk].reshape(-1)
            start = torch.searchsorted(self.skey, kq)
            end = torch.searchsorted(self.skey, kq, right=True)
            cnt = torch.where(kq >= 0, end - start, torch.zeros_like(start))
            tot = int(cnt.sum())
            if tot == 0:
                continue
            rep = torch.repeat_interleave(torch.arange(kq.numel(), device=x.device), cnt)
            first = torch.cumsum(cnt, 0) - cnt
            pos = start[rep] + (torch.arange(tot, device=x.device) - first[rep])
            cand = self.order[pos]
            qid = rep // 27
            nq = min(chunk, M - s)
            d = (Xf[cand] - xq[s + qid]).square().sum(-1)
            dmin = torch.full((nq,), math.inf, dtype=d.dtype, device=x.device)
            dmin = dmin.scatter_reduce(0, qid, d, "amin")
            hit = d <= dmin[qid]
            top = torch.full((nq,), B * self.S, dtype=torch.long, device=x.device)
            top = top.scatter_reduce(0, qid[hit], cand[hit], "amin")
            best[s : s + nq] = torch.where(top < B * self.S, top, torch.full_like(top, -1))
        found = best >= 0
        return best.clamp(min=0) % self.S, found


# --------------------------------------------------------------------------------------------
# the filter
# --------------------------------------------------------------------------------------------


@dataclass
class RobotCPFConfig:
    """Parameters of the robot-link CPF.

    Attributes:
        n_particles: contact particles per trial after the first sweep.
        n_init: surface samples scored in the first sweep (>= n_particles).
        n_steps: measurement updates (the first sweep included).
        n_edges, mu: polyhedral friction cone.
        step_size: half-width (m) of the uniform motion box (default 1 cm).
        spread, qp_scale: log p = spread * QP / qp_scale (authors: -0.5, 10).
        spacing: surface sample spacing (m).
        links: link names whose surface carries particles (None: every moving link with
            collision primitives).
        bury_tol: samples deeper than this (m) inside another body's primitive are masked.
        min_torque_sigma: whitened |gamma| below this raises NoContactError.
        gain_std: relative per-joint error of the residual (the gain / model error of the
            torque estimate, ``sim.SensorNoise.joint_gain_std``), which a steady-window
            calibration cannot see: the filter's variance is
            ``sigma_tau_j^2 + (gain_std * gamma_j)^2`` (default 0: ``sigma_tau`` only).
        record_history: keep per-step particles and weights.
    """

    n_particles: int = 100
    n_init: int = 2000
    n_steps: int = 30
    n_edges: int = 8
    mu: float = 0.8
    step_size: float = 0.01
    spread: float = -0.5
    qp_scale: float = 10.0
    spacing: float = 0.003
    links: tuple[str, ...] | None = None
    bury_tol: float = 0.001
    min_torque_sigma: float = 3.0
    gain_std: float = 0.0
    record_history: bool = False

    def __post_init__(self) -> None:
        for name in ("n_particles", "n_init", "n_steps", "n_edges"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"RobotCPFConfig.{name} must be a positive integer, got {v!r}")
        if self.n_init < self.n_particles:
            raise ValueError("RobotCPFConfig.n_init must be >= n_particles")
        if self.n_edges < 3:
            raise ValueError("RobotCPFConfig.n_edges must be >= 3")
        if not (self.mu > 0 and math.isfinite(self.mu)):
            raise ValueError(f"RobotCPFConfig.mu must be positive, got {self.mu}")
        if not (self.step_size >= 0 and math.isfinite(self.step_size)):
            raise ValueError(f"RobotCPFConfig.step_size must be >= 0, got {self.step_size}")
        if not self.qp_scale > 0:
            raise ValueError(f"RobotCPFConfig.qp_scale must be > 0, got {self.qp_scale}")
        if not self.spacing > 0:
            raise ValueError(f"RobotCPFConfig.spacing must be > 0, got {self.spacing}")
        if not (self.gain_std >= 0 and math.isfinite(self.gain_std)):
            raise ValueError(f"RobotCPFConfig.gain_std must be >= 0, got {self.gain_std}")
        if self.links is not None:
            self.links = tuple(self.links)


@dataclass
class RobotCPFDraws:
    """Every random number of one run: ``init (..., n_init)``, ``motion (n_steps-1, ..., N, 3)``,
    ``resample (n_steps, ...)`` (uniform in [0, 1)). Sub-batches of a draw replay exactly."""

    init: torch.Tensor
    motion: torch.Tensor
    resample: torch.Tensor

    def select(self, idx: Any) -> RobotCPFDraws:
        if not isinstance(idx, tuple):
            idx = (idx,)
        s = (slice(None),) + idx
        return RobotCPFDraws(self.init[idx], self.motion[s], self.resample[s])


@dataclass
class RobotContactBelief:
    """Contact particles on the robot (batch ``...`` of trials first; base frame, SI).

    ``forces`` is the force that the environment applies to the robot at each particle (the
    NNLS optimum), ``forces_contact`` the same in the contact frame; ``link`` indexes
    ``link_names``; ``indices`` index the :class:`RobotSurface` samples.
    """

    indices: torch.Tensor  # (..., N)
    link: torch.Tensor  # (..., N)
    link_names: list[str]
    points: torch.Tensor  # (..., N, 3)
    normals: torch.Tensor  # (..., N, 3)
    forces: torch.Tensor  # (..., N, 3)
    forces_contact: torch.Tensor  # (..., N, 3)
    costs: torch.Tensor  # (..., N)
    log_weights: torch.Tensor  # (..., N)
    history: list[dict[str, torch.Tensor]] | None = field(default=None, repr=False)

    @property
    def weights(self) -> torch.Tensor:
        return self.log_weights.exp()

    def mean_point(self) -> torch.Tensor:
        """Weighted mean contact point ``(..., 3)`` (base frame)."""
        return (self.weights[..., None] * self.points).sum(-2)

    def best_point(self) -> torch.Tensor:
        """The highest-weight particle's point ``(..., 3)``."""
        i = self.log_weights.argmax(-1)
        return torch.gather(self.points, -2, i[..., None, None].expand(*i.shape, 1, 3))[..., 0, :]

    def mean_force(self) -> torch.Tensor:
        return (self.weights[..., None] * self.forces).sum(-2)

    def spread(self) -> torch.Tensor:
        """Weighted RMS distance ``(...)`` of the particles from their mean (m)."""
        d = self.points - self.mean_point()[..., None, :]
        return (self.weights * d.square().sum(-1)).sum(-1).sqrt()

    def link_probabilities(self) -> torch.Tensor:
        """``(..., L)`` posterior mass on each link of ``link_names``."""
        L = len(self.link_names)
        w = self.weights
        out = torch.zeros(*w.shape[:-1], L, dtype=w.dtype, device=w.device)
        return out.scatter_add(-1, self.link, w)

    def map_link(self) -> torch.Tensor:
        """``(...)`` index of the most probable link."""
        return self.link_probabilities().argmax(-1)


def _as_float(x: Any, name: str, dtype=None, device=None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x if x.is_floating_point() else x.to(torch.float64)
    else:
        t = torch.as_tensor(np.asarray(x, dtype=np.float64))
    if dtype is not None:
        t = t.to(dtype=dtype, device=device)
    return t


class RobotCPF:
    """The CPF on the robot's links; ``run`` filters any batch of trials in one call."""

    def __init__(self, config: RobotCPFConfig | None = None) -> None:
        self.config = config or RobotCPFConfig()
        if not isinstance(self.config, RobotCPFConfig):
            raise TypeError(f"config must be a RobotCPFConfig, got {type(self.config).__name__}")

    def draw(
        self,
        batch_shape: tuple[int, ...] | torch.Size,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float64,
        device: Any = None,
        n_updates: int | None = None,
    ) -> RobotCPFDraws:
        """The random numbers of one run; ``n_updates`` measurement updates (default
        ``config.n_steps``; :meth:`run_series` makes one per sample)."""
        c = self.config
        b = tuple(batch_shape)
        m = c.n_steps if n_updates is None else int(n_updates)
        kw = dict(dtype=dtype, device=device, generator=generator)
        return RobotCPFDraws(
            init=torch.rand(*b, c.n_init, **kw),
            motion=torch.rand(m - 1, *b, c.n_particles, 3, **kw),
            resample=torch.rand(m, *b, **kw),
        )

    def _check(self, robot, q, gamma, sigma_tau):
        n = robot.n_joints
        q = robot._as_q(q, "q")
        gamma = _as_float(gamma, "gamma", q.dtype, q.device)
        sig = _as_float(sigma_tau, "sigma_tau", q.dtype, q.device)
        if gamma.shape != q.shape:
            raise ValueError(
                f"gamma must have the shape of q {tuple(q.shape)} (..., {n}); "
                f"got {tuple(gamma.shape)}"
            )
        if not bool(torch.isfinite(gamma).all()):
            raise ValueError("gamma contains NaN or inf")
        if sig.ndim == 0:
            sig = sig.expand(n)
        if sig.shape[-1] != n:
            raise ValueError(
                f"sigma_tau must be a scalar, ({n},) or (..., {n}); got {tuple(sig.shape)}"
            )
        try:
            sig = sig.expand_as(q)
        except RuntimeError:
            raise ValueError(
                f"sigma_tau {tuple(sig.shape)} does not broadcast to q {tuple(q.shape)}"
            ) from None
        if not bool(torch.isfinite(sig).all()) or bool((sig <= 0).any()):
            raise ValueError("sigma_tau must be finite and > 0 (joint torque noise std, N m)")
        if self.config.gain_std > 0:
            sig = (sig.square() + (self.config.gain_std * gamma).square()).sqrt()
        z = (gamma / sig).norm(dim=-1)
        low = z < self.config.min_torque_sigma
        if bool(low.any()):
            raise NoContactError(
                f"no contact: the residual torques are within {self.config.min_torque_sigma} "
                f"sigma of zero (whitened norm {float(z.min()):.3g}) in "
                f"{int(low.sum())} of {low.numel()} trials"
            )
        return q, gamma, sig

    def run(
        self,
        robot: Any,
        q: Any,
        gamma: Any,
        sigma_tau: Any,
        generator: torch.Generator | None = None,
        *,
        draws: RobotCPFDraws | None = None,
        gripper_width: float | None = None,
    ) -> RobotContactBelief:
        """Locate one contact per trial from one residual measurement (``config.n_steps``
        updates, all with the same ``gamma``: the paper's Alg. 1).

        Args:
            robot: the :class:`~scope_torch.robot.Robot`.
            q: joint positions ``(..., n)`` at the event (rad).
            gamma: residual (external) joint torques ``(..., n)`` (N m), ``tau_ext = J_c^T f``:
                one sample, or a window's bias-corrected mean
                (:func:`~scope_torch.observer.window_residual`).
            sigma_tau: the noise std of ``gamma`` (N m): scalar, ``(n,)`` or ``(..., n)``; for
                a window mean, its ``sem`` (not the per-sample std).
            generator: torch.Generator for the draws (ignored with ``draws``).
            draws: replay a :class:`RobotCPFDraws`.
            gripper_width: finger opening (m) for the finger surfaces (default 0.08).
        Returns:
            :class:`RobotContactBelief` with the batch shape of ``q``.
        """
        c = self.config
        q, gamma, sig = self._check(robot, q, gamma, sigma_tau)
        n = robot.n_joints
        gam = gamma[..., None, :].expand(*gamma.shape[:-1], c.n_steps, n)
        return self._filter(robot, q, gam, sig, generator, draws, gripper_width)

    def run_series(
        self,
        robot: Any,
        q: Any,
        gamma: Any,
        sigma_tau: Any,
        generator: torch.Generator | None = None,
        *,
        t: Any = None,
        draws: RobotCPFDraws | None = None,
        gripper_width: float | None = None,
    ) -> RobotContactBelief:
        """The CPF over a residual time series (Manuelli & Tedrake 2016): one measurement
        update per sample while the contact persists, the particles carried from sample to
        sample by the motion model.

        Args:
            robot: the :class:`~scope_torch.robot.Robot`.
            q: joint positions ``(..., n)``: the (held) configuration over the window.
            gamma: residual samples ``(..., T, n)`` (N m), bias-corrected (e.g.
                :attr:`~scope_torch.observer.ResidualWindow.samples`).
            sigma_tau: the per-sample noise std (N m): scalar, ``(n,)`` or ``(..., n)``
                (e.g. :attr:`~scope_torch.observer.ResidualWindow.std`).
            t: optional time stamps ``(T,)`` or ``(..., T)`` (s): checked (finite, strictly
                increasing, one per sample); the filter itself is sampled.
            generator, draws, gripper_width: as :meth:`run` (``draws`` with ``T`` updates:
                ``self.draw(batch, n_updates=T)``).

        Each update weighs the particles by the current sample only (``log w = spread *
        QP(gamma_k | r) / qp_scale``), then resamples and moves them: information accumulates
        through the particle set, not through the weights. ``config.n_steps`` is not used.
        The contact check (``min_torque_sigma``) is on the series mean, whitened by
        ``sigma_tau / sqrt(T)``. ``config.gain_std`` is an error shared by all samples: its
        variance ``(gain_std * mean gamma)^2`` is counted once over the series (``T`` times
        per sample).
        """
        n = robot.n_joints
        qt = robot._as_q(q, "q")
        g = _as_float(gamma, "gamma", qt.dtype, qt.device)
        if g.ndim < 2 or g.shape[-1] != n:
            raise ValueError(f"gamma must have shape (..., T, {n}); got {tuple(g.shape)}")
        if tuple(g.shape[:-2]) != tuple(qt.shape[:-1]):
            raise ValueError(
                f"gamma (..., T, n) must have the batch shape of q {tuple(qt.shape[:-1])}; "
                f"got {tuple(g.shape)}"
            )
        T = g.shape[-2]
        bad = ~torch.isfinite(g)
        if bool(bad.any()):
            k = int(torch.nonzero(bad.reshape(-1, T, n).any(-1).any(0))[0, 0])
            raise ValueError(f"gamma contains NaN or inf (first at sample {k})")
        if t is not None:
            tt = _as_float(t, "t", qt.dtype, qt.device)
            if tt.ndim < 1 or tt.shape[-1] != T:
                raise ValueError(
                    f"t must have one time stamp per sample: shape (T,) or (..., T) with "
                    f"T = {T}; got {tuple(tt.shape)}"
                )
            if not bool(torch.isfinite(tt).all()):
                raise ValueError("t contains NaN or inf")
            if T > 1 and bool((tt.diff(dim=-1) <= 0).any()):
                k = int(torch.nonzero((tt.diff(dim=-1) <= 0).reshape(-1, T - 1).any(0))[0, 0])
                raise ValueError(
                    f"time stamps must be strictly increasing: t[{k + 1}] <= t[{k}] "
                    "(duplicated or out-of-order samples)"
                )
        # the shape and contact checks on the series mean (noise std / sqrt(T))
        sig_t = _as_float(sigma_tau, "sigma_tau", qt.dtype, qt.device)
        qt, _, sig = self._check(robot, qt, g.mean(-2), sig_t / math.sqrt(T))
        sig = sig * math.sqrt(T)
        return self._filter(robot, qt, g, sig, generator, draws, gripper_width)

    def _filter(
        self,
        robot: Any,
        q: torch.Tensor,
        gam_series: torch.Tensor,
        sig: torch.Tensor,
        generator: torch.Generator | None,
        draws: RobotCPFDraws | None,
        gripper_width: float | None,
    ) -> RobotContactBelief:
        """The filter: ``gam_series (..., M, n)`` is the measurement of each of the ``M``
        updates (the first sweep uses the first), ``sig (..., n)`` its noise std."""
        c = self.config
        batch = tuple(q.shape[:-1])
        dtype, device = q.dtype, q.device
        n = robot.n_joints
        B = math.prod(batch)
        M = gam_series.shape[-2]
        qf, wf = q.reshape(B, n), (1.0 / sig.reshape(B, n)) ** 2
        gs = gam_series.reshape(B, M, n)
        surf = robot_surface(robot, c.spacing, gripper_width)
        st = surf.as_(dtype, device)
        dyn = dynamics_model(robot, surf.gripper_width)
        prism = dyn._c(dtype, device)["prismatic"]
        if draws is None:
            draws = self.draw(batch, generator, dtype, device, n_updates=M)
        elif tuple(draws.init.shape) != (*batch, c.n_init) or tuple(draws.motion.shape) != (
            M - 1,
            *batch,
            c.n_particles,
            3,
        ):
            raise ValueError(
                f"draws do not match the run (batch {batch}, n_init {c.n_init}, "
                f"n_particles {c.n_particles}, {M} updates)"
            )
        d_init = draws.init.reshape(B, c.n_init).to(dtype=dtype, device=device)
        d_mot = draws.motion.reshape(M - 1, B, c.n_particles, 3).to(dtype=dtype, device=device)
        d_res = draws.resample.reshape(M, B).to(dtype=dtype, device=device)
        with torch.no_grad():
            R, p, z = _body_poses(dyn, qf)
            X, Nw = _world_samples(st, R, p)
            valid = ~_buried(surf, X, R, p, c.bury_tol)
            if c.links is not None:
                allowed = torch.tensor(
                    [surf.link_index(ln) for ln in c.links], dtype=torch.long, device=device
                )
                valid &= torch.isin(st["link"], allowed)[None, :]
            counts = valid.sum(1)
            if bool((counts == 0).any()):
                raise ValueError("no valid surface samples for some trial (check config.links)")
            # two grids: most moved points have a sample within step_size (fine grid, few
            # candidates); the rest are answered exactly by the sqrt(3) step_size grid
            fine = TrialGrid(X, valid, max(c.step_size, 2 * c.spacing))
            coarse = TrialGrid(X, valid, max(math.sqrt(3.0) * c.step_size, 2 * c.spacing))
            # the first sweep: uniform over each trial's valid samples
            rank = (d_init * counts[:, None]).long().clamp(max=counts[:, None] - 1)
            cum = valid.long().cumsum(1)
            idx = torch.searchsorted(cum, rank + 1)
        edges = friction_cone_edges(c.mu, c.n_edges, dtype=dtype, device=device)
        rows = torch.arange(B, device=device)[:, None]
        wt = wf[:, None, :]
        history: list[dict[str, torch.Tensor]] | None = [] if c.record_history else None

        def score(idx, k):
            gam = gs[:, k, None, :]
            x = X[rows, idx]  # (B, N, 3)
            body = st["body"][idx]
            JT = contact_jacobians(z[:, None], p[:, None], x, body, prism)  # (B, N, n, 3)
            Rc = R[rows, body] @ st["frames"][idx]  # (B, N, 3, 3)
            res = cone_nnls(JT @ Rc, edges, gam, wt, check=False)
            bad = ~torch.isfinite(res.cost)
            if bool(bad.any()):  # a degenerate fit never wins, and never poisons the means
                res = type(res)(
                    torch.where(bad[..., None], 0.0, res.alpha),
                    torch.where(bad[..., None], 0.0, res.force),
                    torch.where(bad, torch.inf, res.cost),
                )
            return x, Rc, res

        x, Rc, res = score(idx, 0)
        log_w = normalize_log_weights(c.spread * res.cost / c.qp_scale)
        if history is not None:
            history.append({"indices": idx, "points": x, "log_weights": log_w})
        for step in range(1, M):
            pick = low_variance_resample(log_w, n=c.n_particles, u=d_res[step - 1])
            idx = torch.gather(idx, -1, pick)
            if c.step_size > 0:
                with torch.no_grad():
                    xm = X[rows, idx] + (2.0 * d_mot[step - 1] - 1.0) * c.step_size
                    new, found = fine.query(xm)
                    d2 = (X[rows, new] - xm).square().sum(-1)
                    redo = ~found | (d2 > fine.cell**2)
                    if bool(redo.any()):
                        tb, pb = torch.nonzero(redo, as_tuple=True)
                        n2, f2 = coarse.query_points(tb, xm[tb, pb])
                        new[tb, pb] = n2
                        found[tb, pb] = f2
                    idx = torch.where(found, new, idx)
            x, Rc, res = score(idx, step)
            log_w = normalize_log_weights(c.spread * res.cost / c.qp_scale)
            if history is not None:
                history.append({"indices": idx, "points": x, "log_weights": log_w})
        if M == 1:  # only the first sweep: keep the n_particles best-resampled
            pick = low_variance_resample(log_w, n=c.n_particles, u=d_res[0])
            idx = torch.gather(idx, -1, pick)
            x, Rc, res = score(idx, 0)
            log_w = normalize_log_weights(c.spread * res.cost / c.qp_scale)
        N = c.n_particles
        f_w = _mv(Rc, res.force)
        shape = (*batch, N)
        return RobotContactBelief(
            indices=idx.reshape(shape),
            link=st["link"][idx].reshape(shape),
            link_names=list(surf.link_names),
            points=x.reshape(*shape, 3),
            normals=Nw[rows, idx].reshape(*shape, 3),
            forces=f_w.reshape(*shape, 3),
            forces_contact=res.force.reshape(*shape, 3),
            costs=res.cost.reshape(shape),
            log_weights=log_w.reshape(shape),
            history=history,
        )


# --------------------------------------------------------------------------------------------
# evaluation on simulated single contacts
# --------------------------------------------------------------------------------------------


def _sample_contacts(
    robot, trials: int, gen: torch.Generator, links, force_range, mu_true, width, margin=0.05
):
    """Random q, a random unburied surface point on a random link of ``links``, a push inside
    the friction cone. Returns q (B, n), link names, points (B, 3), normals, forces, tau.

    The points come from a finer sample set (1.7 mm) than the filter's, so they lie off its
    grid: 64 candidates per trial on the chosen link, the first one not buried in another link.
    """
    surf = robot_surface(robot, 0.0017, width)
    st = surf.as_(torch.float64, "cpu")
    dyn = dynamics_model(robot, width)
    lo, hi = robot.lower + margin, robot.upper - margin
    q = lo + torch.rand(trials, robot.n_joints, generator=gen, dtype=torch.float64) * (hi - lo)
    R, p, z = _body_poses(dyn, q)
    li = torch.randint(len(links), (trials,), generator=gen)
    want = torch.tensor([surf.link_index(links[int(i)]) for i in li])
    on_link = st["link"][None, :] == want[:, None]  # (B, S)
    counts = on_link.sum(1)
    u = torch.rand(trials, 64, generator=gen, dtype=torch.float64)
    rank = (u * counts[:, None]).long().clamp(max=counts[:, None] - 1)
    cand = torch.searchsorted(on_link.long().cumsum(1), rank + 1)  # (B, 64) sample indices
    body = st["body"][cand]
    rows = torch.arange(trials)[:, None]
    Xc = (R[rows, body] @ st["points"][cand][..., None])[..., 0] + p[rows, body]
    Nc = (R[rows, body] @ st["normals"][cand][..., None])[..., 0]
    bur = torch.zeros(trials, 64, dtype=torch.bool)
    for b2, kind, par, T in surf.prims:
        Rp, pp = _prim_pose(T, b2, R, p)
        xl = (Xc - pp[:, None, :]) @ Rp
        bur |= (primitive_sdf(kind, par, xl) < 0.0) & (body != b2)
    first = torch.where(~bur, torch.arange(64), 64).amin(1).clamp(max=63)
    r1 = torch.arange(trials)
    x, nrm, body = Xc[r1, first], Nc[r1, first], body[r1, first]
    # force: magnitude U(range), direction within a cone of half-angle atan(mu_true) about -n
    mag = force_range[0] + (force_range[1] - force_range[0]) * torch.rand(
        trials, generator=gen, dtype=torch.float64
    )
    phi = 2 * math.pi * torch.rand(trials, generator=gen, dtype=torch.float64)
    rho = mu_true * torch.rand(trials, generator=gen, dtype=torch.float64).sqrt()
    fc = torch.stack([rho * torch.cos(phi), rho * torch.sin(phi), -torch.ones_like(rho)], -1)
    fc = fc / fc.norm(dim=-1, keepdim=True) * mag[:, None]
    f = _mv(geo.rotation_from_z(nrm), fc)
    JT = contact_jacobians(z, p, x, body, dyn._c(q.dtype, q.device)["prismatic"])
    tau = (JT @ f[..., None])[..., 0]
    return q, [links[int(i)] for i in li], x, nrm, f, tau


MEASUREMENTS = ("window", "series", "sample")


def default_eval_config(
    measurement: str = "window", noise: Any = None, window_sigma: str = "sem"
) -> RobotCPFConfig:
    """The filter settings of :func:`eval_robot_cpf` per measurement model.

    ``"sample"``, and ``"window"`` with ``window_sigma="std"`` (the authors' pipeline: the
    per-sample ``Sigma_m`` with the window mean): :class:`RobotCPFConfig` defaults (their
    tempered likelihood, ``qp_scale`` 10). ``"window"`` (``window_sigma="sem"``) and
    ``"series"``: the measurement's noise is calibrated (the window mean's predicted std, or
    the per-sample std) and the sensor's relative accuracy ``noise.joint_gain_std`` (default
    ``sim.SensorNoise()``: 2 %) enters as ``gain_std``, so the paper's likelihood
    ``exp(-QP / 2)`` is used untempered (``qp_scale`` 1); that posterior is sharper, so the
    first sweep scores 5000 surface samples instead of 2000 (with 2000 it misses the true mode
    in a few trials; docs/proprioception.md).
    """
    if measurement not in MEASUREMENTS:
        raise ValueError(f"measurement must be one of {MEASUREMENTS}, got {measurement!r}")
    if measurement == "sample" or (measurement == "window" and window_sigma == "std"):
        return RobotCPFConfig()
    if noise is None:
        from .sim.noise import SensorNoise

        noise = SensorNoise()
    return RobotCPFConfig(qp_scale=1.0, gain_std=float(noise.joint_gain_std), n_init=5000)


def _residual_series(
    robot: Any,
    tau: torch.Tensor,
    win: Any,
    noise: Any,
    std: torch.Tensor,
    gen: torch.Generator,
    process: str,
    gain: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Residual series ``(B, T, n)`` and time stamps ``(T,)`` for true torques ``tau (B, n)``:
    the simulator's holding-arm model (:func:`scope_torch.sim.noise.simulate_joint_torques`,
    batched): a per-joint bias and gain error per trial, the contact profile ``[steady | ramp
    | contact]``, white noise ``std`` per sample. ``process="observer"``: the white noise is
    on the measured joint torques and, with the contact torques, reaches the residual through
    the observer's first-order lag ``K_I = gain`` (started 200 samples before the series, so
    its noise is stationary)."""
    from .sim.noise import contact_profile

    B, n = tau.shape
    T = win.length
    bias = torch.as_tensor(noise.joint_torque_bias_std, dtype=tau.dtype)
    bias = bias * torch.randn(B, n, generator=gen, dtype=tau.dtype)
    g = 1.0 + noise.joint_gain_std * torch.randn(B, n, generator=gen, dtype=tau.dtype)
    prof = contact_profile(win, tau.dtype)
    warm = 200 if process == "observer" else 0
    white = std * torch.randn(B, warm + T, n, generator=gen, dtype=tau.dtype)
    t = torch.arange(T, dtype=tau.dtype) / win.rate_hz
    x = torch.cat([torch.zeros(warm, dtype=tau.dtype), prof])[None, :, None] * (g * tau)[:, None]
    if process == "white":
        return bias[:, None] + x + white, t
    from .observer import ResidualObserver

    tw = torch.arange(warm + T, dtype=tau.dtype) / win.rate_hz
    z = torch.zeros_like(white)
    gamma = ResidualObserver(robot, gain).run_terms(tw, z, -(x + white), z)[:, warm:]
    return bias[:, None] + gamma, t


def eval_robot_cpf(
    trials: int = 10,
    seed: int = 0,
    noise_std: Any = None,
    links: tuple[str, ...] = EVAL_LINKS,
    force_range: tuple[float, float] = (5.0, 15.0),
    mu_true: float = 0.5,
    config: RobotCPFConfig | None = None,
    gripper_width: float = 0.08,
    robot: Any = None,
    measurement: str = "window",
    *,
    noise: Any = None,
    window: Any = None,
    noise_process: str = "white",
    window_sigma: str = "sem",
    observer_gain: float = 50.0,
) -> dict[str, Any]:
    """The robot-link CPF on simulated single contacts (one batched run over all trials).

    Each trial: ``q`` uniform within the joint limits (5 cm / 0.05 rad inside), a link drawn
    uniformly from ``links``, a surface point of it drawn uniformly (not buried in another
    link), a push of ``force_range`` newtons inside a cone of ``mu_true`` about the inward
    normal, true residual ``tau = J_c^T f``. Errors are distances from the weighted-mean
    particle (and from the best particle) to the true point.

    ``measurement`` (what the filter sees; docs/proprioception.md):

    - ``"window"`` (default): the simulator's holding-arm measurement. A 1 kHz residual series
      ``[n_steady | n_ramp | n_contact]`` (``window``, default ``sim.WindowConfig()``: 300,
      50, 100 samples) with the per-joint bias, the 2 % gain error and white per-sample noise
      of ``noise`` (default ``sim.SensorNoise()``), reduced with
      :func:`~scope_torch.observer.window_residual`: bias and per-sample std calibrated on the
      steady window (the paper's ``Sigma_m``), the bias-corrected contact-window mean as
      ``gamma``, its predicted std (``window_sigma="sem"``) as ``sigma_tau``;
      ``window_sigma="std"`` passes the per-sample std instead (the paper's ``Sigma_m`` used
      as is, for comparison).
    - ``"series"``: the same series; :meth:`RobotCPF.run_series` makes one update per
      bias-corrected contact-window sample with the per-sample std.
    - ``"sample"``: the old single-sample model, ``gamma = tau + N(0, noise_std^2)``,
      ``sigma_tau = noise_std`` (no bias, no gain error).

    ``config`` defaults to :func:`default_eval_config` of the measurement (window / series:
    ``qp_scale`` 1 and ``gain_std = noise.joint_gain_std``; sample and window with
    ``window_sigma="std"``: the authors' defaults).
    ``sigma_tau_mean`` in the result is the per-joint mean of the ``sigma_tau`` passed (before
    ``gain_std``), ``measurement_error_rms`` the rms of ``gamma - J_c^T f`` over the trials.

    ``noise_std`` (scalar or (n,), N m) replaces ``noise.joint_torque_std``, the per-sample
    white noise (default: the Franka profile 0.18, 0.15, 0.15, 0.12, 0.03, 0.03, 0.03).
    ``noise_process="observer"`` puts that noise on the measured joint torques, which reach
    the residual through the observer's lag (gain ``observer_gain``) instead of on the
    residual itself (the simulator's model, ``"white"``).
    """
    from .robot import load_robot
    from .sim.noise import SensorNoise, WindowConfig

    if measurement not in MEASUREMENTS:
        raise ValueError(f"measurement must be one of {MEASUREMENTS}, got {measurement!r}")
    if noise_process not in ("white", "observer"):
        raise ValueError(f"noise_process must be 'white' or 'observer', got {noise_process!r}")
    if window_sigma not in ("sem", "std"):
        raise ValueError(f"window_sigma must be 'sem' or 'std', got {window_sigma!r}")
    robot = robot or load_robot("panda")
    noise = noise or SensorNoise()
    win = window or WindowConfig()
    if win.reduce != "mean":
        raise ValueError(
            "eval_robot_cpf reduces the window by its mean (measurement='sample' "
            "is the single-sample model)"
        )
    if noise_std is None:
        noise_std = noise.joint_torque_std
    cfg = config or default_eval_config(measurement, noise, window_sigma)
    gen = torch.Generator().manual_seed(int(seed))
    q, tlinks, x, _nrm, f, tau = _sample_contacts(
        robot, trials, gen, tuple(links), force_range, mu_true, gripper_width
    )
    sig = _as_float(noise_std, "noise_std").expand(robot.n_joints)
    cpf = RobotCPF(cfg)
    if measurement == "sample":
        gamma = tau + sig * torch.randn(tau.shape, generator=gen, dtype=torch.float64)
        sigma_tau = sig.expand_as(gamma)
        t0 = time.perf_counter()
        bel = cpf.run(robot, q, gamma, sig, generator=gen, gripper_width=gripper_width)
    else:
        from .observer import window_residual

        series, t = _residual_series(robot, tau, win, noise, sig, gen, noise_process, observer_gain)
        rw = window_residual(series, win.steady, win.contact, t=t)
        gamma = rw.tau_ext
        t0 = time.perf_counter()
        if measurement == "window":
            sigma_tau = rw.sem if window_sigma == "sem" else rw.std
            bel = cpf.run(robot, q, gamma, sigma_tau, generator=gen, gripper_width=gripper_width)
        else:
            sigma_tau = rw.std
            a, b = win.contact
            bel = cpf.run_series(
                robot,
                q,
                rw.samples,
                rw.std,
                generator=gen,
                t=t[a:b],
                gripper_width=gripper_width,
            )
    elapsed = time.perf_counter() - t0
    meas_err = gamma - tau
    mean_err = (bel.mean_point() - x).norm(dim=-1) * 100
    best_err = (bel.best_point() - x).norm(dim=-1) * 100
    map_link = [bel.link_names[int(i)] for i in bel.map_link()]
    per_link: dict[str, float] = {}
    per_link_detail: dict[str, dict[str, float]] = {}
    for ln in links:
        sel = torch.tensor([t == ln for t in tlinks])
        if bool(sel.any()):
            per_link[ln] = float(mean_err[sel].mean())
            per_link_detail[ln] = {
                "trials": int(sel.sum()),
                "mean_error_cm": float(mean_err[sel].mean()),
                "median_error_cm": float(mean_err[sel].median()),
                "best_error_cm": float(best_err[sel].mean()),
                "link_accuracy": float(
                    np.mean([m == t for m, t, s in zip(map_link, tlinks, sel, strict=True) if s])
                ),
            }
    return {
        "trials": trials,
        "seed": seed,
        "measurement": measurement,
        "noise_process": noise_process if measurement != "sample" else "white",
        "window": None
        if measurement == "sample"
        else {
            "n_steady": win.n_steady,
            "n_ramp": win.n_ramp,
            "n_contact": win.n_contact,
            "rate_hz": win.rate_hz,
            "sigma": window_sigma if measurement == "window" else "std",
        },
        "noise_std": sig.tolist(),
        "sigma_tau_mean": sigma_tau.mean(0).tolist(),
        "measurement_error_rms": meas_err.square().mean(0).sqrt().tolist(),
        "links": list(links),
        "mean_error_cm": float(mean_err.mean()),
        "median_error_cm": float(mean_err.median()),
        "std_error_cm": float(mean_err.std()) if trials > 1 else 0.0,
        "best_particle_error_cm": float(best_err.mean()),
        "link_accuracy": float(np.mean([m == t for m, t in zip(map_link, tlinks, strict=True)])),
        "spread_cm": float(bel.spread().mean() * 100),
        "per_link": per_link,
        "per_link_detail": per_link_detail,
        "per_trial": [
            {
                "link": t,
                "map_link": m,
                "mean_error_cm": float(a),
                "best_error_cm": float(b),
                "force_n": float(fn),
            }
            for t, m, a, b, fn in zip(
                tlinks, map_link, mean_err, best_err, f.norm(dim=-1), strict=True
            )
        ],
        "elapsed_s": elapsed,
        "config": dict(cfg.__dict__),
    }


def format_robot_cpf(res: dict[str, Any]) -> str:
    """A text table of :func:`eval_robot_cpf`'s result."""
    ns = res["noise_std"]
    noise = f"{ns[0]:.3g}" if len(set(ns)) == 1 else "(" + ", ".join(f"{v:.3g}" for v in ns) + ")"
    meas = res.get("measurement", "sample")
    if meas == "sample":
        how = "one residual sample"
    else:
        w = res["window"]
        how = (
            f"{w['n_contact']}-sample contact window at {w['rate_hz']:g} Hz, "
            + ("mean, sigma " + w["sigma"] if meas == "window" else "one update per sample")
            + f", {res['noise_process']} noise"
        )
    lines = [
        f"CPF on the robot's links ({res['trials']} trials, seed {res['seed']}, joint torque "
        f"noise {noise} N m per sample; {meas}: {how})",
        f"{'link':16s}{'trials':>7s}{'mean (cm)':>11s}{'median':>9s}{'best':>8s}{'link ok':>9s}",
    ]
    for ln, d in res["per_link_detail"].items():
        lines.append(
            f"{ln:16s}{d['trials']:7d}{d['mean_error_cm']:11.2f}{d['median_error_cm']:9.2f}"
            f"{d['best_error_cm']:8.2f}{100 * d['link_accuracy']:8.0f}%"
        )
    lines.append(
        f"{'all':16s}{res['trials']:7d}{res['mean_error_cm']:11.2f}{res['median_error_cm']:9.2f}"
        f"{res['best_particle_error_cm']:8.2f}{100 * res['link_accuracy']:8.0f}%"
    )
    lines.append(
        f"particle spread {res['spread_cm']:.2f} cm; time {res['elapsed_s']:.2f} s for all trials"
    )
    return "\n".join(lines)

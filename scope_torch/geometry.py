"""Batched rigid-body geometry: SE(3), the hand-plane SE(2), skew matrices and wrench adjoints.

Conventions (used throughout scope_torch):

* Transforms are homogeneous ``(..., 4, 4)`` matrices. ``T_a_b`` maps coordinates in frame ``b``
  to frame ``a``: ``x_a = R x_b + p``. So ``T_a_c = compose(T_a_b, T_b_c)``.
* Twists are ``[v; w]`` and wrenches ``[f; m]`` (force first), as in pytorch-kinematics'
  geometric Jacobian rows. A wrench is always *expressed in* a frame and *taken about* that
  frame's origin.
* The hand plane of the end-effector frame E is its x-z plane; an in-hand pose perturbation is
  ``[x, z, theta]``: a translation ``(x, 0, z)`` and a rotation by ``theta`` about E's y axis.

pytorch-kinematics has 4x4 helpers in ``Transform3d`` and an ``adjoint`` in the *twist* form
``[[R, [p]x R], [0, R]]``; the wrench form needed here is its inverse transpose, so it is written
out below (a handful of tensor ops) rather than mixed with the twist form.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "skew",
    "make_transform",
    "compose",
    "invert",
    "transform_points",
    "transform_vectors",
    "se2_to_matrix",
    "matrix_to_se2",
    "rot_y",
    "wrench_adjoint",
    "paper_adjoint",
    "twist_adjoint",
    "transform_wrench",
    "rotation_from_z",
    "wrap_angle",
    "check_transform",
]


def _check_last(x: torch.Tensor, shape: tuple[int, ...], name: str) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if tuple(x.shape[x.dim() - len(shape) :]) != shape or x.dim() < len(shape):
        want = "(..., " + ", ".join(str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")


def check_transform(T: torch.Tensor, name: str = "T", tol: float = 1e-4) -> None:
    """Raise ValueError unless ``T`` is a finite ``(..., 4, 4)`` rigid transform."""
    _check_last(T, (4, 4), name)
    if not torch.isfinite(T).all():
        raise ValueError(f"{name} contains NaN or inf")
    R = T[..., :3, :3]
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    ortho = (R.transpose(-1, -2) @ R - eye).detach().abs().amax() if T.numel() else 0.0
    bottom = T[..., 3, :] - torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype, device=T.device)
    if float(ortho) > tol or (T.numel() and float(bottom.abs().amax()) > tol):
        raise ValueError(
            f"{name} is not a rigid transform (rotation block not orthonormal or last row "
            f"not [0, 0, 0, 1]; max deviation {float(ortho):.2e})"
        )
    if T.numel() and float(torch.linalg.det(R).amin()) < 0:
        raise ValueError(f"{name} has a reflection (det R < 0), not a rotation")


def skew(v: torch.Tensor) -> torch.Tensor:
    """``[v]x``: ``(..., 3) -> (..., 3, 3)`` with ``skew(a) @ b == cross(a, b)``."""
    _check_last(v, (3,), "v")
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack(
        (
            torch.stack((o, -z, y), -1),
            torch.stack((z, o, -x), -1),
            torch.stack((-y, x, o), -1),
        ),
        -2,
    )


def make_transform(R: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Build ``(..., 4, 4)`` from a rotation ``(..., 3, 3)`` and a translation ``(..., 3)``."""
    _check_last(R, (3, 3), "R")
    _check_last(p, (3,), "p")
    batch = torch.broadcast_shapes(R.shape[:-2], p.shape[:-1])
    top = torch.cat((R.expand(*batch, 3, 3), p.expand(*batch, 3).unsqueeze(-1)), -1)
    bottom = torch.zeros(*batch, 1, 4, dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat((top, bottom), -2)


def compose(*Ts: torch.Tensor) -> torch.Tensor:
    """``compose(T_a_b, T_b_c, ...) = T_a_b @ T_b_c @ ...`` with broadcasting."""
    if not Ts:
        raise ValueError("compose needs at least one transform")
    out = Ts[0]
    for T in Ts[1:]:
        out = out @ T
    return out


def invert(T: torch.Tensor) -> torch.Tensor:
    """Inverse of a rigid transform, using ``R^T`` (exact for rotations)."""
    _check_last(T, (4, 4), "T")
    Rt = T[..., :3, :3].transpose(-1, -2)
    p = T[..., :3, 3]
    return make_transform(Rt, -(Rt @ p.unsqueeze(-1)).squeeze(-1))


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply ``T (..., 4, 4)`` to ``points (..., N, 3)``; batch dims broadcast."""
    _check_last(T, (4, 4), "T")
    _check_last(points, (3,), "points")
    return points @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def transform_vectors(T_or_R: torch.Tensor, vectors: torch.Tensor) -> torch.Tensor:
    """Rotate directions ``(..., N, 3)`` by a rotation ``(..., 3, 3)`` or a transform's rotation."""
    R = T_or_R[..., :3, :3]
    _check_last(vectors, (3,), "vectors")
    return vectors @ R.transpose(-1, -2)


def rot_y(theta: torch.Tensor) -> torch.Tensor:
    """Rotation about y by ``theta`` (rad): ``(...,) -> (..., 3, 3)``."""
    c, s = torch.cos(theta), torch.sin(theta)
    o, i = torch.zeros_like(theta), torch.ones_like(theta)
    return torch.stack(
        (torch.stack((c, o, s), -1), torch.stack((o, i, o), -1), torch.stack((-s, o, c), -1)), -2
    )


def se2_to_matrix(xzt: torch.Tensor) -> torch.Tensor:
    """Hand-plane pose ``[x, z, theta] (..., 3)`` -> ``(..., 4, 4)``.

    Translation ``(x, 0, z)`` and rotation ``theta`` about the y axis (the finger closing axis).
    """
    _check_last(xzt, (3,), "xzt")
    x, z, t = xzt.unbind(-1)
    c, s = torch.cos(t), torch.sin(t)
    o, i = torch.zeros_like(t), torch.ones_like(t)
    # the 16 entries in one stack (the same values as make_transform(rot_y(t), (x, 0, z)), in
    # a third of the ops: this runs for every pose particle of every SCOPE iteration)
    rows = (c, o, s, x, o, i, o, o, -s, o, c, z, o, o, o, i)
    return torch.stack(rows, -1).unflatten(-1, (4, 4))


def matrix_to_se2(T: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`se2_to_matrix` for x-z-plane transforms: ``(..., 4, 4) -> (..., 3)``.

    For a transform that is not planar, this is the projection that keeps x, z and the rotation
    angle of the x axis about y.
    """
    _check_last(T, (4, 4), "T")
    theta = torch.atan2(T[..., 0, 2], T[..., 0, 0])
    return torch.stack((T[..., 0, 3], T[..., 2, 3], theta), -1)


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Wrap angles to ``[-pi, pi)``."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def wrench_adjoint(T_a_b: torch.Tensor) -> torch.Tensor:
    """``(..., 6, 6)`` matrix carrying a wrench ``[f; m]`` expressed in b (about b's origin) to a.

    ``f_a = R f_b`` and ``m_a = R m_b + p x (R f_b)``: the block matrix ``[[R, 0], [[p]x R, R]]``,
    the inverse transpose of the twist adjoint, so ``twist_a . wrench_a == twist_b . wrench_b``.
    """
    _check_last(T_a_b, (4, 4), "T_a_b")
    R = T_a_b[..., :3, :3]
    p = T_a_b[..., :3, 3]
    z = torch.zeros_like(R)
    return torch.cat((torch.cat((R, z), -1), torch.cat((skew(p) @ R, R), -1)), -2)


def twist_adjoint(T_a_b: torch.Tensor) -> torch.Tensor:
    """``(..., 6, 6)`` twist adjoint for ``[v; w]`` twists: ``[[R, [p]x R], [0, R]]``."""
    _check_last(T_a_b, (4, 4), "T_a_b")
    R = T_a_b[..., :3, :3]
    p = T_a_b[..., :3, 3]
    z = torch.zeros_like(R)
    return torch.cat((torch.cat((R, skew(p) @ R), -1), torch.cat((z, R), -1)), -2)


def paper_adjoint(R: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """The SCOPE paper's ``Adj = [[R^T, 0], [-R^T [p]x, R^T]]`` for a rotation R and offset p.

    It equals ``wrench_adjoint(invert(make_transform(R, p)))``: with ``(R, p)`` the pose of frame
    E in frame c it carries a wrench in c to E.
    """
    Rt = R.transpose(-1, -2)
    z = torch.zeros_like(Rt)
    return torch.cat((torch.cat((Rt, z), -1), torch.cat((-Rt @ skew(p), Rt), -1)), -2)


def transform_wrench(T_a_b: torch.Tensor, wrench_b: torch.Tensor) -> torch.Tensor:
    """Carry wrenches ``(..., 6)`` from frame b to frame a without forming the 6x6 matrix."""
    _check_last(wrench_b, (6,), "wrench")
    R = T_a_b[..., :3, :3]
    p = T_a_b[..., :3, 3]
    f = (R @ wrench_b[..., :3, None]).squeeze(-1)
    m = (R @ wrench_b[..., 3:, None]).squeeze(-1) + torch.linalg.cross(p.expand_as(f), f)
    return torch.cat((f, m), -1)


def rotation_from_z(n: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """A rotation ``(..., 3, 3)`` whose third column (image of z) is the unit vector along ``n``.

    Uses the branch-free orthonormal basis of Duff et al. (2017), which is well defined for every
    direction, including ``n = -z`` (where the naive "rotate about z x n" construction breaks).
    ``n`` need not be normalised; a zero vector raises ValueError.
    """
    _check_last(n, (3,), "n")
    norm = n.norm(dim=-1, keepdim=True)
    if n.numel() and float(norm.detach().amin()) <= eps:
        raise ValueError("rotation_from_z: n contains a zero-length vector")
    n = n / norm
    nx, ny, nz = n.unbind(-1)
    sign = torch.where(nz >= 0, torch.ones_like(nz), -torch.ones_like(nz))
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    t1 = torch.stack((1.0 + sign * nx * nx * a, sign * b, -sign * nx), -1)
    t2 = torch.stack((b, sign + ny * ny * a, -ny), -1)
    return torch.stack((t1, t2, n), -1)


def se2_weighted_mean(xzt: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted mean in SE(2) of the hand plane: ``(..., N, 3), (..., N) -> (..., 3)``.

    Translations average linearly; the angle is the circular mean ``atan2(sum w sin, sum w cos)``.
    """
    w = weights / weights.sum(-1, keepdim=True)
    xz = (w[..., None] * xzt[..., :2]).sum(-2)
    th = torch.atan2((w * xzt[..., 2].sin()).sum(-1), (w * xzt[..., 2].cos()).sum(-1))
    return torch.cat((xz, th[..., None]), -1)

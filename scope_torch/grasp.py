"""Grasp validity of in-hand pose hypotheses, batched (shared by SCOPE and the simulator).

The paper's criterion: a pose of the grasped object is valid when some surface point of the moved
object lies within 1 mm of the gripper-finger centre. The finger centres are the pad centres
``(0, +-width/2, 0)`` in E; "some surface point within ``tol``" is evaluated exactly as
``|sdf(centre)| <= tol`` with the object's signed distance field, rather than against a finite
sample of surface points (which would make the test depend on the sampling density).
"""

from __future__ import annotations

from typing import Any

import torch

from . import geometry as geo

__all__ = [
    "finger_centres",
    "finger_penetration",
    "grasp_valid",
    "grasp_valid_xzt",
    "pick_valid",
    "se2_pose",
]


def finger_centres(width: torch.Tensor | float, dtype=None, device=None) -> torch.Tensor:
    """``(..., 2, 3)`` pad centres in E for gripper opening(s) ``width (...)`` in metres."""
    w = torch.as_tensor(width, dtype=dtype or torch.float64, device=device)
    z = torch.zeros_like(w)
    return torch.stack((torch.stack((z, -w / 2, z), -1), torch.stack((z, w / 2, z), -1)), -2)


def se2_pose(xzt: torch.Tensor, T_ee_obj_nominal: torch.Tensor) -> torch.Tensor:
    """``T_ee_obj = se2(xzt) @ T_ee_obj_nominal``: an in-hand-plane perturbation of a grasp."""
    return geo.se2_to_matrix(xzt) @ T_ee_obj_nominal.to(xzt)


def grasp_valid(
    obj: Any, T_ee_obj: torch.Tensor, width: torch.Tensor | float, tol: float = 0.001
) -> torch.Tensor:
    """``(...)`` bool: both pad centres lie within ``tol`` of the object's surface.

    ``T_ee_obj (..., 4, 4)``, ``width`` broadcastable to ``(...)``.
    """
    c = finger_centres(width, T_ee_obj.dtype, T_ee_obj.device)  # (w..., 2, 3)
    c_obj = geo.transform_points(geo.invert(T_ee_obj), c)
    if not bool(torch.isfinite(c_obj).all()):
        raise ValueError("grasp_valid: T_ee_obj or width contains NaN or inf")
    if hasattr(obj, "min_sdf") and c_obj.dtype in (torch.float32, torch.float64):
        # one fused lookup per pad (scope_torch.fast where available): the pad centres as
        # placements of the origin, so the kernel reads exactly the points c_obj
        T = torch.zeros(*c_obj.shape[:-1], 4, 4, dtype=c_obj.dtype, device=c_obj.device)
        T[..., :3, 3] = c_obj.detach()
        origin = torch.zeros(1, 3, dtype=c_obj.dtype, device=c_obj.device)
        with torch.no_grad():
            d, _ = obj.min_sdf(T, origin)
    else:
        d, _ = obj.sdf(c_obj, compute_grad=False)
    return (d.abs() <= tol).all(-1)


def finger_penetration(
    obj: Any, T_ee_obj: torch.Tensor, pad_points_ee: torch.Tensor
) -> torch.Tensor:
    """``(...)`` deepest penetration (m, >= 0) of the finger-pad points into the object."""
    p_obj = geo.transform_points(geo.invert(T_ee_obj), pad_points_ee.to(T_ee_obj))
    d, _ = obj.sdf(p_obj)
    return (-d).clamp(min=0).amax(-1)


def grasp_valid_xzt(m: Any, xzt: torch.Tensor, tol: float) -> torch.Tensor:
    """``(*B, n)`` grasp validity of hand-plane poses ``xzt (*B, n, 3)`` of arm ``m``'s object
    (the same test as SCOPE's, op for op)."""
    nominal = torch.as_tensor(m.object.T_ee_obj_nominal).to(xzt)
    T = geo.se2_to_matrix(xzt) @ nominal
    width = m.gripper_width.to(xzt).reshape(
        *m.batch_shape, *([1] * (xzt.dim() - 1 - len(m.batch_shape)))
    )
    return grasp_valid(m.object, T, width, tol)


def pick_valid(
    cand: torch.Tensor,
    valid: torch.Tensor,
    n: int,
    gen: torch.Generator,
    label: str,
    min_acceptance: float,
    grasp_tol: float,
) -> torch.Tensor:
    """``n`` of the valid candidates ``cand (*B, M, 3)`` per batch element, in random order,
    filling a shortfall with random valid repeats. Consumes ``gen`` exactly as SCOPE's own
    initialisation does (one ``rand`` of the validity mask's shape, one ``multinomial``)."""
    frac = valid.to(cand.dtype).mean(-1)
    if bool((frac < min_acceptance).any()):
        raise ValueError(
            f"could not initialise the {label} pose particles: only "
            f"{float(frac.min()) * 100:.2f}% of {cand.shape[-2]} candidates satisfy grasp "
            f"validity (pad centre within {grasp_tol * 1e3:.1f} mm of the surface); check the "
            "gripper width, the nominal grasp and the prior's box"
        )
    key = valid.to(cand.dtype) + 0.5 * torch.rand(
        valid.shape, dtype=cand.dtype, device=cand.device, generator=gen
    )
    top = key.topk(n, dim=-1).indices
    ok = torch.gather(valid, -1, top)
    fill = torch.multinomial(
        valid.reshape(-1, valid.shape[-1]).to(cand.dtype), n, replacement=True, generator=gen
    ).reshape(top.shape)
    pick = torch.where(ok, top, fill)
    return torch.gather(cand, -2, pick[..., None].expand(*pick.shape, 3))

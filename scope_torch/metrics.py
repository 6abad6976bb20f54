"""Pose errors as the paper reports them, and its aggregate error E_agg.

* translation error (cm): distance between the estimated and true object-frame origins in E,
  in the hand plane (x-z of E);
* rotation error (deg): angle of the relative rotation ``R_est^T R_true`` (for poses in the hand
  plane this is ``|theta_est - theta_true|`` wrapped to [0, 180]);
* ``E_agg = E_t(poker) + E_t(tool) + r_G,poker E_r(poker) + r_G,tool E_r(tool)`` with
  translations and radii of gyration in cm and rotations in radians (the paper's rows check out
  this way: 1.03 + 1.16 + 5.25 * 0.0862 + 5 * 0.1124 = 3.20).
"""

from __future__ import annotations

import math
from typing import Any

import torch

__all__ = ["pose_errors", "e_agg", "rotation_angle", "summarize"]


def rotation_angle(R_a: torch.Tensor, R_b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (rad) between rotations ``(..., 3, 3)``, stable near 0 and pi."""
    R = R_a.transpose(-1, -2) @ R_b
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    skew = torch.stack(
        (R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]), -1
    )
    sin = skew.norm(dim=-1) / 2
    return torch.atan2(sin, cos)


def e_agg(
    trans_cm: dict[str, Any], rot_deg: dict[str, Any], radius_of_gyration_m: dict[str, float]
) -> Any:
    """E_agg from per-object translation (cm) and rotation (deg) errors and radii (m)."""
    out = 0.0
    for k in ("poker", "tool"):
        out = out + trans_cm[k] + 100.0 * radius_of_gyration_m[k] * rot_deg[k] * math.pi / 180.0
    return out


def pose_errors(
    result_or_estimate: Any,
    truth: Any,
    radius_of_gyration: dict[str, float] | None = None,
) -> dict[str, Any]:
    """Errors of a SCOPE result (or an estimate dict ``{"poker": T, "tool": T}``) against truth.

    Args:
        result_or_estimate: a :class:`~scope_torch.scope.ScopeResult` or a dict of estimated
            ``T_ee_obj (..., 4, 4)``.
        truth: a :class:`~scope_torch.events.GroundTruth` or a dict of true ``T_ee_obj``.
        radius_of_gyration: {"poker": m, "tool": m}; taken from the result when omitted
            (required for a raw estimate dict).

    Returns:
        ``{"poker": {"trans_cm", "rot_deg"}, "tool": {...}, "e_agg"}``: floats for one event,
        tensors ``(B,)`` for a batch.
    """
    if hasattr(result_or_estimate, "estimate"):
        est = result_or_estimate.estimate()
        rg = radius_of_gyration or result_or_estimate.radius_of_gyration
    else:
        est = result_or_estimate
        rg = radius_of_gyration
    if rg is None:
        raise ValueError(
            "pose_errors needs radius_of_gyration={'poker': m, 'tool': m} for a raw estimate"
        )
    true = truth.T_ee_obj if hasattr(truth, "T_ee_obj") else truth
    out: dict[str, Any] = {}
    tc, rd = {}, {}
    for k in ("poker", "tool"):
        Te, Tt = est[k], true[k].to(est[k])
        dp = Te[..., :3, 3] - Tt[..., :3, 3]
        tc[k] = 100.0 * dp[..., [0, 2]].norm(dim=-1)
        rd[k] = torch.rad2deg(rotation_angle(Te[..., :3, :3], Tt[..., :3, :3]))
    agg = e_agg(tc, rd, rg)
    scalar = tc["poker"].dim() == 0

    def conv(v: torch.Tensor) -> Any:
        return float(v) if scalar else v

    for k in ("poker", "tool"):
        out[k] = {"trans_cm": conv(tc[k]), "rot_deg": conv(rd[k])}
    out["e_agg"] = conv(agg)
    return out


def summarize(errors: list[dict[str, Any]] | dict[str, Any]) -> dict[str, Any]:
    """Mean and std per column over trials, the paper's table row; E_agg from the means."""
    if isinstance(errors, dict):  # batched tensors
        cols = {
            f"{k}_{m}": torch.as_tensor(errors[k][m]).double()
            for k in ("poker", "tool")
            for m in ("trans_cm", "rot_deg")
        }
    else:
        cols = {
            f"{k}_{m}": torch.tensor([float(e[k][m]) for e in errors], dtype=torch.float64)
            for k in ("poker", "tool")
            for m in ("trans_cm", "rot_deg")
        }
    row: dict[str, Any] = {}
    for name, v in cols.items():
        std = float(v.std()) if v.numel() > 1 else 0.0
        row[name] = {"mean": float(v.mean()), "std": std}
    row["trials"] = int(next(iter(cols.values())).numel())
    return row

"""Geometry of an event: true in-hand poses (rejection sampled) and poker-on-tool contacts.

Everything here is batched over candidates: a batch of candidates is drawn, checked at once,
and the first valid one (in draw order) is kept, so the result only depends on the generator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .. import geometry as geo
from ..grasp import finger_penetration, grasp_valid
from ._common import SimulationError, axis_angle, rot_z, uniform
from .gripper import FINGER_HALF_X, PAD_TOP_Z, KeepOut

__all__ = [
    "InHandPose",
    "sample_in_hand_pose",
    "reachable_contact_points",
    "tip_points",
    "normal_strata",
    "draw_stratified",
    "place_poker",
    "friction_cone_force",
    "overlap",
]


@dataclass
class InHandPose:
    """A sampled true grasp: ``T_ee_obj = T_cal @ se2(xzt) @ T_ee_obj_nominal``."""

    T_ee_obj: torch.Tensor  # (4, 4)
    xzt: torch.Tensor  # (3,) the hand-plane part
    T_cal: torch.Tensor  # (4, 4) the out-of-model calibration error (identity if none)
    accepted: int  # valid candidates among those drawn (1: sampling stops at the first)
    drawn: int  # candidates considered up to and including the accepted one

    @property
    def acceptance(self) -> float:
        return self.accepted / max(self.drawn, 1)


def _calibration_error(gen, n, trans_std: float, rot_std: float) -> torch.Tensor:
    """``(n, 4, 4)`` small SE(3) errors: Gaussian translation and rotation vector per axis."""
    t = trans_std * torch.randn(n, 3, generator=gen, dtype=torch.float64)
    w = rot_std * torch.randn(n, 3, generator=gen, dtype=torch.float64)
    return geo.make_transform(axis_angle(w), t)


def sample_in_hand_pose(
    obj,
    gen: torch.Generator,
    spread: tuple[float, float, float],
    width: float,
    pad_points: torch.Tensor | None,
    keepout: KeepOut | None,
    calibration: tuple[float, float] = (0.0, 0.0),
    tol: float = 1e-3,
    max_finger_penetration: float = 2e-4,
    batch: int = 256,
    max_batches: int = 40,
    role: str = "object",
    chunk: int = 8,
) -> InHandPose:
    """Draw the true in-hand pose of ``obj`` uniformly among the valid ones in the spread box.

    A candidate ``xzt ~ U(-spread, spread)`` (plus the calibration error, when given) is valid
    when the paper's grasp test holds (both pad centres within ``tol`` of the surface), no pad
    point penetrates the object by more than ``max_finger_penetration``, and no surface point of
    the object lies inside the gripper's keep-out volumes (shrunk by the same tolerance).
    Candidates come in batches of ``batch``; the first valid one (in draw order) is returned,
    with ``drawn`` = the number of candidates up to and including it (so that summed over
    events, accepted / drawn is the acceptance rate). Raises SimulationError after
    ``max_batches`` batches without a valid candidate.
    """
    spread_t = torch.as_tensor(spread, dtype=torch.float64)
    T_nom = obj.T_ee_obj_nominal.to(torch.float64)
    pts = obj.surface_points.to(torch.float64)
    drawn = 0
    for _ in range(max_batches):
        xzt = uniform(gen, (batch, 3), -spread_t, spread_t)
        T = geo.se2_to_matrix(xzt) @ T_nom
        if calibration[0] > 0 or calibration[1] > 0:
            T_cal = _calibration_error(gen, batch, *calibration)
        else:
            T_cal = torch.eye(4, dtype=torch.float64).expand(batch, 4, 4)
        T = T_cal @ T
        # the cheap pad-centre test on the whole batch; the finger and gripper checks on its
        # survivors, in draw order, a few at a time, until the first fully valid one
        valid = torch.nonzero(grasp_valid(obj, T, width, tol=tol))[:, 0]
        for start in range(0, len(valid), chunk):
            sel = valid[start : start + chunk]
            ok = torch.ones(len(sel), dtype=torch.bool)
            if pad_points is not None and len(pad_points):
                ok &= finger_penetration(obj, T[sel], pad_points) <= max_finger_penetration
            if keepout is not None and len(keepout):
                pe = geo.transform_points(T[sel], pts)
                ok &= ~keepout.inside(pe, shrink=max_finger_penetration).any(-1)
            if bool(ok.any()):
                i = int(sel[torch.nonzero(ok)[0, 0]])
                drawn += i + 1
                return InHandPose(T[i].clone(), xzt[i].clone(), T_cal[i].clone(), 1, drawn)
        drawn += batch
    raise SimulationError(
        f"no valid in-hand pose of the {role} {obj.name!r} among {drawn} candidates in "
        f"x, z +-{spread[0] * 100:.1f}/{spread[1] * 100:.1f} cm, theta +-"
        f"{math.degrees(spread[2]):.1f} deg (grasp width {width * 1e3:.1f} mm, pad-centre "
        f"tolerance {tol * 1e3:.1f} mm, finger penetration <= {max_finger_penetration * 1e3:.2f} "
        "mm); check the object's grasp metadata (T_ee_obj_nominal, grasp_width)"
    )


def reachable_contact_points(obj, T_ee_obj: torch.Tensor, width: float, clearance: float):
    """Indices of the surface points of a grasped tool that a poker may touch.

    Excludes the fingers' region: points whose E coordinates lie within ``clearance`` of the
    finger column (|x| <= finger half width, z <= pad top, |y| <= width / 2 + 3 cm).
    """
    p = geo.transform_points(T_ee_obj, obj.surface_points.to(torch.float64))
    in_fingers = (
        (p[:, 0].abs() <= FINGER_HALF_X + clearance)
        & (p[:, 2] <= PAD_TOP_Z + clearance)
        & (p[:, 1].abs() <= width / 2 + 0.03)
    )
    mask = obj.contact_region.to(torch.bool) & ~in_fingers
    return torch.nonzero(mask)[:, 0]


def normal_strata(normals: torch.Tensor, idx: torch.Tensor) -> list[torch.Tensor]:
    """Split point indices ``idx`` into up to six groups by the dominant axis and sign of their
    normals (in the object frame); empty groups are dropped."""
    n = normals[idx]
    a = n.abs().argmax(-1)
    sgn = (n.gather(-1, a[:, None])[:, 0] > 0).long()
    label = 2 * a + sgn
    return [idx[label == k] for k in range(6) if bool((label == k).any())]


def draw_stratified(gen: torch.Generator, strata: list[torch.Tensor], k: int) -> torch.Tensor:
    """``k`` indices: a stratum uniformly at random, then a point uniformly within it."""
    s = torch.randint(len(strata), (k,), generator=gen)
    u = torch.rand(k, generator=gen, dtype=torch.float64)
    sizes = torch.tensor([len(x) for x in strata])
    j = (u * sizes[s]).long().clamp_max(sizes[s] - 1)
    flat = torch.cat(strata)
    offset = torch.cumsum(torch.cat((torch.zeros(1, dtype=torch.long), sizes[:-1])), 0)
    return flat[offset[s] + j]


def tip_points(poker, max_tilt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Contact-region points of the poker whose outward normal is within ``max_tilt`` of the
    poker's axis (the E z axis at the nominal grasp); returns (indices, tilt angles)."""
    n = poker.surface_normals.to(torch.float64)
    axis = poker.T_ee_obj_nominal.to(torch.float64)[2, :3]  # E's z in the object frame
    tilt = torch.acos((n @ axis).clamp(-1.0, 1.0))
    mask = poker.contact_region.to(torch.bool) & (tilt <= max_tilt)
    idx = torch.nonzero(mask)[:, 0]
    return idx, tilt[idx]


def place_poker(
    c_w: torch.Tensor, n_w: torch.Tensor, p_tip: torch.Tensor, m_tip: torch.Tensor, roll
) -> torch.Tensor:
    """World pose ``(K, 4, 4)`` of the poker object touching the tool at ``c_w`` (K, 3).

    The poker's tip point ``p_tip`` (K, 3, poker frame) goes to the contact, its outward normal
    ``m_tip`` is turned onto ``-n_w`` (the tool's outward normal, reversed), and ``roll`` (K,)
    rotates the poker about the contact normal.
    """
    R_a = geo.rotation_from_z(m_tip)  # poker frame <- tip frame (z = poker normal)
    R_b = geo.rotation_from_z(-n_w) @ rot_z(roll)  # world <- tip frame
    R = R_b @ R_a.transpose(-1, -2)
    t = c_w - (R @ p_tip[..., None])[..., 0]
    return geo.make_transform(R, t)


def friction_cone_force(
    gen: torch.Generator, n_w: torch.Tensor, mu: float, f_range: tuple[float, float]
) -> torch.Tensor:
    """Forces ``(K, 3)`` on the tool: pushing into it (along ``-n_w``), inside the friction cone
    of coefficient ``mu`` (tangential part uniform over the cone's disk, direction uniform),
    magnitude uniform in ``f_range`` newtons."""
    K = n_w.shape[0]
    R = geo.rotation_from_z(n_w)
    r = mu * torch.sqrt(torch.rand(K, generator=gen, dtype=torch.float64))
    phi = uniform(gen, (K,), 0.0, 2 * math.pi)
    mag = uniform(gen, (K,), f_range[0], f_range[1])
    d_local = torch.stack((r * torch.cos(phi), r * torch.sin(phi), -torch.ones_like(r)), -1)
    d = (R @ d_local[..., None])[..., 0]
    return d / d.norm(dim=-1, keepdim=True) * mag[:, None]


def overlap(obj_a, T_w_a: torch.Tensor, points_b_w: torch.Tensor) -> torch.Tensor:
    """``(K,)`` deepest penetration (>= 0, m) of world points ``(K, N, 3)`` into object a."""
    p = geo.transform_points(geo.invert(T_w_a), points_b_w)
    d, _ = obj_a.sdf(p, compute_grad=False)
    return (-d).clamp_min(0).amax(-1)

"""Whole-arm collision checks of a sampled configuration (batched over candidates).

Each arm's volume is its URDF collision primitives (``Robot.collision_primitives``) placed by
``Robot.link_poses``. A candidate event is rejected when the two arms overlap (with a clearance),
when an object overlaps the *other* arm, or when an arm link (other than the two base links that
stand on it) or an object dips below the table top. Overlap between primitives is tested with a
coarse grid of surface points of one set against the volumes of the other (both ways), which is
conservative with a clearance of a few millimetres.
"""

from __future__ import annotations

import torch

from .. import geometry as geo
from ._common import Arm
from .gripper import _KINDS, points_in_primitives, primitive_surface_points

__all__ = ["ArmGeometry", "collision_report"]

_GROUND_LINKS = ("panda_link0", "panda_link1")


class ArmGeometry:
    """An arm's collision primitives (fingers at a fixed opening) and surface samples."""

    def __init__(self, arm: Arm, width: float, n_samples: int = 4):
        self.arm = arm
        self.width = float(width)
        links, kinds, sizes, Ts = [], [], [], []
        for prim in arm.robot.collision_primitives:
            kind = prim["type"]
            if kind not in _KINDS:
                continue
            par = prim["params"]
            if kind == "box":
                size = [v / 2 for v in par["size"]]
            elif kind in ("cylinder", "capsule"):
                size = [par["radius"], par["length"] / 2, 0.0]
            else:
                size = [par["radius"], 0.0, 0.0]
            links.append(prim["link"])
            kinds.append(_KINDS[kind])
            sizes.append(size)
            Ts.append(prim["T_link_prim"].to(torch.float64))
        self.links = links
        self.kind = torch.tensor(kinds, dtype=torch.long)
        self.size = torch.tensor(sizes, dtype=torch.float64).reshape(-1, 3)
        self.T_link_prim = torch.stack(Ts) if Ts else torch.zeros(0, 4, 4, dtype=torch.float64)
        samples = primitive_surface_points(self.kind, self.size, n_samples)
        self.sample_prim = (
            torch.cat([torch.full((len(s),), i, dtype=torch.long) for i, s in enumerate(samples)])
            if samples
            else torch.zeros(0, dtype=torch.long)
        )
        self.samples_local = torch.cat(samples) if samples else torch.zeros(0, 3)
        self.ground = torch.tensor([ln in _GROUND_LINKS for ln in links], dtype=torch.bool)

    def world_primitives(self, q: torch.Tensor) -> torch.Tensor:
        """``(B, M, 4, 4)`` world poses of the primitives at joints ``q (B, 7)``."""
        poses = self.arm.robot.link_poses(q, width=self.width)
        T_wb = self.arm.T_world_base.to(q)
        T = torch.stack([poses[ln] for ln in self.links], 1)  # (B, M, 4, 4)
        return T_wb @ T @ self.T_link_prim.to(q)

    def world_samples(self, T_world_prim: torch.Tensor) -> torch.Tensor:
        """``(B, P, 3)`` surface samples in the world."""
        T = T_world_prim[:, self.sample_prim]  # (B, P, 4, 4)
        p = self.samples_local.to(T)
        return (T[..., :3, :3] @ p[None, :, :, None])[..., 0] + T[..., :3, 3]


def collision_report(
    geo_a: ArmGeometry,
    q_a: torch.Tensor,
    geo_b: ArmGeometry,
    q_b: torch.Tensor,
    obj_a_points: torch.Tensor,
    obj_b_points: torch.Tensor,
    table_top: float | None,
    clearance: float = 0.005,
) -> dict[str, torch.Tensor]:
    """``{reason: (B,) bool}`` collisions of two arms at ``q_a``, ``q_b (B, 7)`` holding objects
    whose surface points are ``obj_a_points``, ``obj_b_points (B, N, 3)`` (world). Reasons:
    ``arm_arm``, ``object_arm`` (an object inside the other arm), ``table``."""
    Ta = geo_a.world_primitives(q_a)
    Tb = geo_b.world_primitives(q_b)
    Sa = geo_a.world_samples(Ta)
    Sb = geo_b.world_samples(Tb)
    inv_a, inv_b = geo.invert(Ta), geo.invert(Tb)
    arm_arm = points_in_primitives(Sa, inv_b, geo_b.kind, geo_b.size, -clearance).any(-1)
    arm_arm |= points_in_primitives(Sb, inv_a, geo_a.kind, geo_a.size, -clearance).any(-1)
    obj_arm = points_in_primitives(obj_a_points, inv_b, geo_b.kind, geo_b.size, 0.0).any(-1)
    obj_arm |= points_in_primitives(obj_b_points, inv_a, geo_a.kind, geo_a.size, 0.0).any(-1)
    out = {"arm_arm": arm_arm, "object_arm": obj_arm}
    if table_top is not None:
        za = Sa[:, ~geo_a.ground[geo_a.sample_prim]][..., 2]
        zb = Sb[:, ~geo_b.ground[geo_b.sample_prim]][..., 2]
        low = (za.amin(-1) < table_top + clearance) | (zb.amin(-1) < table_top + clearance)
        low |= (obj_a_points[..., 2].amin(-1) < table_top) | (
            obj_b_points[..., 2].amin(-1) < table_top
        )
        out["table"] = low
    return out


def single_arm_report(
    geo_a: ArmGeometry,
    q_a: torch.Tensor,
    obj_points: torch.Tensor,
    table_top: float | None,
    obstacles: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    clearance: float = 0.005,
) -> dict[str, torch.Tensor]:
    """Collisions of one arm with the table and with fixed obstacles ``(T_world_prim (M, 4, 4),
    kind (M,), size (M, 3))`` (the table-mounted sensor of the poke setup)."""
    Ta = geo_a.world_primitives(q_a)
    Sa = geo_a.world_samples(Ta)
    out: dict[str, torch.Tensor] = {}
    if obstacles is not None:
        T_o, k_o, s_o = obstacles
        inv_o = geo.invert(T_o.to(Sa))
        hit = points_in_primitives(Sa, inv_o, k_o, s_o, -clearance).any(-1)
        out["arm_obstacle"] = hit
    if table_top is not None:
        za = Sa[:, ~geo_a.ground[geo_a.sample_prim]][..., 2]
        out["table"] = (za.amin(-1) < table_top + clearance) | (
            obj_points[..., 2].amin(-1) < table_top
        )
    return out

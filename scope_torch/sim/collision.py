"""Whole-arm collision checks of a sampled configuration (batched over candidates).

Each arm's volume is its URDF collision primitives (``Robot.collision_primitives``) placed by
``Robot.link_poses``. A candidate event is rejected when the two arms overlap (with a clearance),
when an object overlaps the *other* arm, or when an arm link (other than the two base links that
stand on it) or an object dips below the table top. Overlap between primitives is tested with a
coarse grid of surface points of one set against the volumes of the other (both ways), which is
conservative with a clearance of a few millimetres.

The tests run on all candidates at once and are culled exactly: points are grouped (an arm's
samples by primitive, an object's by 2 cm voxels), and a group is tested against a primitive
only where the group's bounding sphere meets the primitive's (inflated) bounding sphere; a
point of a group whose sphere misses cannot be inside (:func:`any_point_in_primitives`). An arm
whose joints are the same for every candidate (the holding arm of a touch rig) is placed once.
"""

from __future__ import annotations

import torch

from .. import geometry as geo
from ._common import Arm
from .gripper import (
    _KINDS,
    _bounding_radius,
    _inside_local,
    points_in_primitives,
    primitive_surface_points,
)

__all__ = [
    "ArmGeometry",
    "collision_report",
    "any_point_in_primitives",
    "any_placed_point_in_primitives",
    "point_groups",
]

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
        # the samples grouped by primitive, padded: (M, L) indices into samples_local, -1 pad
        self.groups = _pad_groups(self.sample_prim, len(links))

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


def _pad_groups(gid: torch.Tensor, G: int) -> torch.Tensor:
    """``(G, L)`` the indices of the members of each group ``gid (N,)`` (in order), padded with
    -1 to the largest group's size ``L``."""
    if G == 0 or gid.numel() == 0:
        return torch.full((max(G, 0), 0), -1, dtype=torch.long)
    counts = torch.bincount(gid, minlength=G)
    order = torch.argsort(gid, stable=True)
    start = torch.cumsum(counts, 0) - counts
    rank = torch.arange(gid.numel()) - start[gid[order]]
    out = torch.full((G, int(counts.max())), -1, dtype=torch.long)
    out[gid[order], rank] = order
    return out


def _group_spheres(
    points: torch.Tensor, groups: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The groups ``(G, L)`` (indices padded with -1; None: :func:`point_groups` of the first
    ``(N, 3)`` row) of ``points (..., N, 3)``: the real slots ``(G, L)``, their points
    ``(..., G, L, 3)`` (a padding slot repeats point 0), bounding-sphere centres ``(..., G, 3)``
    (the members' mean) and radii ``(..., G)`` (the largest member distance)."""
    if groups is None:
        groups = point_groups(points.reshape(-1, *points.shape[-2:])[0])
    valid = groups >= 0
    gp = points[..., groups.clamp_min(0), :]
    w = valid.to(points)[..., None]
    gc = (gp * w).sum(-2) / w.sum(-2).clamp_min(1)
    gr = torch.where(valid, (gp - gc[..., None, :]).norm(dim=-1), 0.0).amax(-1)
    return valid, gp, gc, gr


def _mark_inside(out, rows, T, p, kind, size, shrink: float, valid) -> torch.Tensor:
    """Set ``out[rows[k]]`` where a valid point of ``p (K, L, 3)``, placed by ``T (K, 4, 4)``
    in its primitive's frame, lies inside that primitive (``kind (K,)``, ``size (K, 3)``);
    returns ``out``."""
    pl = torch.einsum("kij,klj->kli", T[:, :3, :3], p) + T[:, None, :3, 3]
    inside = _inside_local(pl.transpose(0, 1), kind, size, shrink).T & valid  # (K, L)
    out[rows[inside.any(-1)]] = True
    return out


def point_groups(points: torch.Tensor, cell: float = 0.02) -> torch.Tensor:
    """``(G, L)`` groups of the points ``(N, 3)`` by cubic cells of side ``cell`` (m), as
    indices padded with -1 (the grouping :func:`any_point_in_primitives` culls with)."""
    key = torch.floor(points.detach().double() / cell).long()
    _, gid = torch.unique(key, dim=0, return_inverse=True)
    return _pad_groups(gid, int(gid.max()) + 1 if gid.numel() else 0)


def any_point_in_primitives(
    points: torch.Tensor,
    T_prim_frame: torch.Tensor,
    kind: torch.Tensor,
    size: torch.Tensor,
    shrink: float = 0.0,
    groups: torch.Tensor | None = None,
) -> torch.Tensor:
    """``(B,)`` bool: some point of ``points (B, N, 3)`` (or ``(1, N, 3)``, shared) lies inside
    one of the primitives (``T_prim_frame (B, M, 4, 4)``, ``(1, M, 4, 4)`` or ``(M, 4, 4)`` maps
    the points' frame to each primitive's frame; ``kind``, ``size``, ``shrink`` as in
    :func:`~scope_torch.sim.gripper.points_in_primitives`, which gives the same answer).

    ``groups (G, L)`` (indices padded with -1; default :func:`point_groups` of the first row)
    partitions the points: per row, a group's bounding sphere (its centre and largest member
    distance in that row) is tested against each primitive's bounding sphere, and only the
    (row, group, primitive) triples that meet are tested point by point. Exact for any
    grouping; fast where the groups are compact."""
    T = T_prim_frame.to(points)
    if T.dim() == 3:
        T = T[None]
    Bp, N = points.shape[:2]
    Bt = T.shape[0]
    if Bp != Bt and 1 not in (Bp, Bt):
        raise ValueError(f"points have {Bp} rows but T_prim_frame {Bt}: use B or 1 of each")
    B = max(Bp, Bt)
    out = torch.zeros(B, dtype=torch.bool, device=points.device)
    if kind.numel() == 0 or N == 0 or B == 0:
        return out
    valid, gp, gc, gr = _group_spheres(points, groups)  # (B, G, L, 3), (B, G, 3), (B, G)
    R_t = T[..., :3, :3]
    pc = -(R_t.transpose(-1, -2) @ T[..., :3, 3:])[..., 0]  # (B or 1, M, 3) primitive origins
    pr = _bounding_radius(kind, size.to(points)) + max(-shrink, 0.0)  # (M,)
    # a small slack (1 um) keeps the cull conservative under rounding
    meet = (gc[:, :, None] - pc[:, None]).norm(dim=-1) < gr[..., None] + pr + 1e-6
    b, g, m = torch.nonzero(meet.expand(B, -1, -1), as_tuple=True)  # (row, group, primitive)
    if len(b) == 0:
        return out
    Tm = T[b if Bt > 1 else torch.zeros_like(b), m]  # (K, 4, 4)
    p = gp[b if Bp > 1 else torch.zeros_like(b), g]  # (K, L, 3)
    return _mark_inside(out, b, Tm, p, kind[m], size[m], shrink, valid[g])


def _distance_local(p: torch.Tensor, kind: torch.Tensor, size: torch.Tensor, shrink: float):
    """``(K, G)`` distance from points ``p (K, G, 3)`` (each in its primitive's frame) to the
    primitive ``kind (K,)``, ``size (K, 3)`` shrunk by ``shrink`` as :func:`_inside_local`
    reads it (0 inside): a point of :func:`_inside_local` lies within this distance of any
    point at most that far from it."""
    s = size.to(p)[:, None]  # (K, 1, 3)
    r = (s[..., 0] - shrink).clamp_min(0)
    h = s[..., 1]
    rxy = p[..., :2].norm(dim=-1)
    az = p[..., 2].abs()
    box = (p.abs() - (s - shrink)).clamp_min(0).norm(dim=-1)
    cyl = torch.hypot((rxy - r).clamp_min(0), (az - (h - shrink)).clamp_min(0))
    cap = (torch.hypot(rxy, (az - h).clamp_min(0)) - r).clamp_min(0)
    sph = (p.norm(dim=-1) - r).clamp_min(0)
    k = kind.to(p.device)[:, None]
    return torch.where(k == 0, box, torch.where(k == 1, cyl, torch.where(k == 2, cap, sph)))


def any_placed_point_in_primitives(
    points: torch.Tensor,
    T_frame_points: torch.Tensor,
    T_prim_frame: torch.Tensor,
    kind: torch.Tensor,
    size: torch.Tensor,
    shrink: float = 0.0,
    groups: torch.Tensor | None = None,
) -> torch.Tensor:
    """``(B,)`` bool: the rigid point set ``points (N, 3)`` (its own frame), placed by
    ``T_frame_points (B, 4, 4)``, has a point inside one of the primitives ``T_prim_frame
    (M, 4, 4)`` (as :func:`any_point_in_primitives` of the placed points, which gives the same
    answer). The groups' spheres are computed once in the points' frame and placed by their
    centres; only the (placement, group, primitive) triples whose spheres meet place their
    points."""
    B = T_frame_points.shape[0]
    out = torch.zeros(B, dtype=torch.bool, device=points.device)
    if kind.numel() == 0 or points.shape[0] == 0 or B == 0:
        return out
    valid, gp, gc, gr = _group_spheres(points, groups)  # (G, L, 3), (G, 3), (G,)
    Tf = T_frame_points.to(points)
    T = T_prim_frame.to(points)
    # level 0: the whole set's sphere against each primitive, per placement: its centre's
    # distance to the (shrunk) primitive below the radius (1 um slack against rounding)
    c0 = points.mean(0)
    r0 = (points - c0).norm(dim=-1).amax() + 1e-6
    A = T[None] @ Tf[:, None]  # (B, M, 4, 4): points' frame -> each primitive
    c0p = A[..., :3, :3] @ c0 + A[..., :3, 3]  # (B, M, 3)
    d0 = _distance_local(c0p.transpose(0, 1), kind, size, shrink).T  # (B, M)
    b, m = torch.nonzero(d0 < r0, as_tuple=True)
    if len(b) == 0:
        return out
    # level 1: each group's sphere, for the (placement, primitive) pairs that met
    Ab = A[b, m]  # (K1, 4, 4)
    gcp = torch.einsum("kij,gj->kgi", Ab[:, :3, :3], gc) + Ab[:, None, :3, 3]  # (K1, G, 3)
    d = _distance_local(gcp, kind[m], size[m], shrink)  # (K1, G)
    k, g = torch.nonzero(d < gr + 1e-6, as_tuple=True)
    if len(k) == 0:
        return out
    b, m = b[k], m[k]
    return _mark_inside(out, b, Ab[k], gp[g], kind[m], size[m], shrink, valid[g])


def collision_report(
    geo_a: ArmGeometry,
    q_a: torch.Tensor,
    geo_b: ArmGeometry,
    q_b: torch.Tensor,
    obj_a_points: torch.Tensor,
    obj_b_points: torch.Tensor,
    table_top: float | None,
    clearance: float = 0.005,
    obj_groups: tuple[torch.Tensor | None, torch.Tensor | None] | None = None,
) -> dict[str, torch.Tensor]:
    """``{reason: (B,) bool}`` collisions of two arms at ``q_a``, ``q_b (B, 7)`` holding objects
    whose surface points are ``obj_a_points``, ``obj_b_points (B, N, 3)`` (world). Reasons:
    ``arm_arm``, ``object_arm`` (an object inside the other arm), ``table``. ``obj_groups``:
    the objects' point groups for the cull (:func:`point_groups`; default: from the first
    row's points, every call)."""
    B = q_b.shape[0]
    Ta = _place(geo_a, q_a)  # (B or 1, M_a, 4, 4): placed once when q_a is one configuration
    Tb = _place(geo_b, q_b)
    Sa = geo_a.world_samples(Ta)
    Sb = geo_b.world_samples(Tb)
    inv_a, inv_b = geo.invert(Ta), geo.invert(Tb)
    ga, gb = geo_a.groups, geo_b.groups

    def hit(pts, inv, g_, other, shrink):
        return any_point_in_primitives(pts, inv, other.kind, other.size, shrink, g_).expand(B)

    arm_arm = hit(Sa, inv_b, ga, geo_b, -clearance) | hit(Sb, inv_a, gb, geo_a, -clearance)
    oa, ob = _shared(obj_a_points), _shared(obj_b_points)
    g_oa, g_ob = obj_groups if obj_groups is not None else (None, None)
    g_oa = _groups(oa) if g_oa is None else g_oa
    g_ob = _groups(ob) if g_ob is None else g_ob
    obj_arm = hit(oa, inv_b, g_oa, geo_b, 0.0) | hit(ob, inv_a, g_ob, geo_a, 0.0)
    out = {"arm_arm": arm_arm, "object_arm": obj_arm}
    if table_top is not None:
        za = Sa[:, ~geo_a.ground[geo_a.sample_prim]][..., 2].amin(-1).expand(B)
        zb = Sb[:, ~geo_b.ground[geo_b.sample_prim]][..., 2].amin(-1).expand(B)
        low = (za < table_top + clearance) | (zb < table_top + clearance)
        low |= (oa[..., 2].amin(-1) < table_top).expand(B) | (
            ob[..., 2].amin(-1) < table_top
        ).expand(B)
        out["table"] = low
    return out


def _place(g_: ArmGeometry, q: torch.Tensor) -> torch.Tensor:
    """World primitives at ``q (B, 7)``; ``(1, M, 4, 4)`` when every row is the same."""
    if q.shape[0] > 1 and bool((q == q[:1]).all()):
        q = q[:1]
    return g_.world_primitives(q)


def _shared(points: torch.Tensor) -> torch.Tensor:
    """``points (B, N, 3)`` as ``(1, N, 3)`` when every row is the same (an expanded tensor or
    a fixed object), else unchanged."""
    if points.shape[0] > 1 and (points.stride(0) == 0 or bool((points == points[:1]).all())):
        return points[:1]
    return points


def _groups(points: torch.Tensor) -> torch.Tensor | None:
    return point_groups(points[0]) if points.shape[0] and points.shape[1] else None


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

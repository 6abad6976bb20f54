"""Keep-out volumes of an end effector in its E frame, for the simulator's collision checks.

The simulator only lets geometry touch where the event says it does: the grasped object touches
the finger pads, the poker's tip touches the tool, and nothing else overlaps. The hardware near
the objects is taken from the robot's own collision primitives (``Robot.collision_primitives``,
read from the URDF: boxes, cylinders, capsules, spheres): every link that is rigidly attached to
E (the last arm link, the flange, the hand and its fingers at the given opening; or the
force-torque sensor and the poker mount) is expressed once in E.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .. import geometry as geo

__all__ = [
    "KeepOut",
    "keepout_from_robot",
    "points_in_primitives",
    "primitive_surface_points",
    "FINGER_HALF_X",
    "PAD_TOP_Z",
]

# finger column extents in E (robots/panda.urdf finger boxes): x half-width, top of the pads.
# Used to keep sampled tool contacts out of the region the fingers cover.
FINGER_HALF_X = 0.011
PAD_TOP_Z = 0.009

_KINDS = {"box": 0, "cylinder": 1, "capsule": 2, "sphere": 3}


@dataclass(frozen=True)
class KeepOut:
    """Primitives in E: ``T_prim_ee (M, 4, 4)`` (E -> primitive frame), ``kind (M,)`` (0 box,
    1 cylinder along z, 2 capsule along z, 3 sphere) and ``size (M, 3)``: box half extents;
    cylinder / capsule (radius, half length of the straight part, 0); sphere (radius, 0, 0)."""

    T_prim_ee: torch.Tensor
    kind: torch.Tensor
    size: torch.Tensor
    links: tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.kind.numel())

    def inside(self, points: torch.Tensor, shrink: float = 0.0) -> torch.Tensor:
        """``(...)`` bool: the point ``(..., 3)`` (in E) lies inside some primitive shrunk by
        ``shrink`` metres (a negative ``shrink`` inflates them)."""
        lead = points.shape[:-1]
        P = points.reshape(1, -1, 3)
        return points_in_primitives(P, self.T_prim_ee, self.kind, self.size, shrink)[0].reshape(
            lead
        )

    def surface_samples(self, n: int = 5) -> torch.Tensor:
        """``(P, 3)`` points on the primitives' surfaces (a coarse grid), in E."""
        T_ee_prim = geo.invert(self.T_prim_ee.to(torch.float64))
        out = [
            geo.transform_points(T_ee_prim[i], P)
            for i, P in enumerate(primitive_surface_points(self.kind, self.size, n))
        ]
        return torch.cat(out) if out else torch.zeros(0, 3, dtype=torch.float64)


def _bounding_radius(kind: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """``(M,)`` radius of a sphere about each primitive's origin that encloses it."""
    box = size.norm(dim=-1)
    cyl = torch.sqrt(size[:, 0] ** 2 + size[:, 1] ** 2)
    cap = size[:, 0] + size[:, 1]
    sph = size[:, 0]
    return torch.where(
        kind == 0, box, torch.where(kind == 1, cyl, torch.where(kind == 2, cap, sph))
    )


def _inside_local(p: torch.Tensor, kind: torch.Tensor, size: torch.Tensor, shrink: float):
    """``(..., M)`` inside tests of points already in each primitive's frame ``(..., M, 3)``."""
    s = size.to(p)
    r, h = (s[:, 0] - shrink).clamp_min(0), s[:, 1]
    rxy2 = (p[..., :2] ** 2).sum(-1)
    az = p[..., 2].abs()
    box = (p.abs() < s - shrink).all(-1)
    cyl = (rxy2 < r**2) & (az < h - shrink)
    cap = rxy2 + (az - h).clamp_min(0) ** 2 < r**2
    sph = (p**2).sum(-1) < r**2
    k = kind.to(p.device)
    return torch.where(k == 0, box, torch.where(k == 1, cyl, torch.where(k == 2, cap, sph)))


def points_in_primitives(
    points: torch.Tensor,
    T_prim_frame: torch.Tensor,
    kind: torch.Tensor,
    size: torch.Tensor,
    shrink: float = 0.0,
) -> torch.Tensor:
    """``(B, N)`` bool: point ``points (B, N, 3)`` lies inside one of the primitives whose poses
    ``T_prim_frame (B, M, 4, 4)`` or ``(M, 4, 4)`` map the points' frame to each primitive's
    frame; ``kind (M,)``, ``size (M, 3)`` as in :class:`KeepOut`. ``shrink`` shrinks (inflates
    if negative) every primitive.

    Points are first screened against one sphere enclosing all primitives (per batch element),
    and only those inside it are tested against each primitive.
    """
    B, N = points.shape[:2]
    M = kind.numel()
    out = torch.zeros(B, N, dtype=torch.bool, device=points.device)
    if M == 0 or N == 0:
        return out
    T = T_prim_frame.to(points)
    if T.dim() == 3:
        T = T.expand(B, M, 4, 4)
    R_t = T[..., :3, :3]
    centres = -(R_t.transpose(-1, -2) @ T[..., :3, 3:])[..., 0]  # (B, M, 3) prim origins
    rad = _bounding_radius(kind, size.to(points)) + max(-shrink, 0.0)
    c0 = centres.mean(1, keepdim=True)  # (B, 1, 3)
    R0 = ((centres - c0).norm(dim=-1) + rad).amax(-1)  # (B,)
    near = ((points - c0) ** 2).sum(-1) < (R0**2)[:, None]
    bi, ni = torch.nonzero(near, as_tuple=True)
    if len(bi) == 0:
        return out
    p = points[bi, ni]  # (S, 3)
    if T_prim_frame.dim() == 3:  # one set of primitives for the whole batch: no gather
        Tm = T[0]
        pl = torch.einsum("mij,sj->smi", Tm[:, :3, :3], p) + Tm[:, :3, 3]
    else:
        Tb = T[bi]  # (S, M, 4, 4)
        pl = torch.einsum("smij,sj->smi", Tb[..., :3, :3], p) + Tb[..., :3, 3]
    out[bi, ni] = _inside_local(pl, kind, size, shrink).any(-1)
    return out


def primitive_surface_points(kind: torch.Tensor, size: torch.Tensor, n: int = 5):
    """Per primitive, ``(P_i, 3)`` points on its surface in its own frame (a coarse grid)."""
    g = torch.linspace(-1.0, 1.0, n, dtype=torch.float64)
    uu, vv = torch.meshgrid(g, g, indexing="ij")
    uu, vv = uu.reshape(-1), vv.reshape(-1)
    th = torch.linspace(0, 2 * torch.pi, 4 * n + 1, dtype=torch.float64)[:-1]
    out = []
    for i in range(kind.numel()):
        k, s = int(kind[i]), size[i].to(torch.float64)
        pts = []
        if k == 0:
            for axis in range(3):
                a, b = [j for j in range(3) if j != axis]
                for sign in (-1.0, 1.0):
                    q = torch.zeros(len(uu), 3, dtype=torch.float64)
                    q[:, axis] = sign
                    q[:, a] = uu
                    q[:, b] = vv
                    pts.append(q * s)
        elif k in (1, 2):
            r, h = float(s[0]), float(s[1])
            for z in torch.linspace(-h, h, n, dtype=torch.float64):
                pts.append(torch.stack((r * th.cos(), r * th.sin(), z.expand_as(th)), -1))
            for sign in (-1.0, 1.0):
                tip = 0.0 if k == 1 else r
                pts.append(torch.tensor([[0.0, 0.0, sign * (h + tip)]], dtype=torch.float64))
                if k == 1:  # end faces
                    for rr in (0.5 * r, r):
                        pts.append(
                            torch.stack(
                                (rr * th.cos(), rr * th.sin(), torch.full_like(th, sign * h)), -1
                            )
                        )
        else:
            r = float(s[0])
            for z in torch.linspace(-r, r, n, dtype=torch.float64):
                rr = max(r * r - float(z) ** 2, 0.0) ** 0.5
                pts.append(torch.stack((rr * th.cos(), rr * th.sin(), z.expand_as(th)), -1))
        out.append(torch.cat(pts))
    return out


def _rigid_links(robot, width: float, q_ref: torch.Tensor) -> dict[str, torch.Tensor]:
    """``{link: T_ee_link}`` for the links whose pose relative to E does not depend on q."""
    gen = torch.Generator().manual_seed(12345)
    qs = torch.stack((q_ref.to(torch.float64), robot.sample_configurations(1, gen)[0].double()))
    poses = robot.link_poses(qs, width=width)
    T_be = robot.forward_kinematics(qs)
    out = {}
    for name, T_bl in poses.items():
        T_el = geo.invert(T_be) @ T_bl
        if float((T_el[0] - T_el[1]).abs().amax()) < 1e-9:
            out[name] = T_el[0]
    return out


def keepout_from_robot(robot, width: float, q_ref: torch.Tensor | None = None) -> KeepOut:
    """The collision primitives of every link rigidly attached to ``robot``'s E frame, with the
    fingers (if any) at opening ``width``, expressed in E."""
    if q_ref is None:
        q_ref = (robot.lower + robot.upper).double() / 2
    rigid = _rigid_links(robot, width, q_ref)
    Ts, kinds, sizes, links = [], [], [], []
    for prim in robot.collision_primitives:
        link = prim["link"]
        if link not in rigid:
            continue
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
        T_ee_prim = rigid[link] @ prim["T_link_prim"].to(torch.float64)
        Ts.append(geo.invert(T_ee_prim))
        kinds.append(_KINDS[kind])
        sizes.append(size)
        links.append(link)
    if not Ts:
        return KeepOut(
            torch.zeros(0, 4, 4, dtype=torch.float64),
            torch.zeros(0, dtype=torch.long),
            torch.zeros(0, 3, dtype=torch.float64),
        )
    return KeepOut(
        torch.stack(Ts),
        torch.tensor(kinds, dtype=torch.long),
        torch.tensor(sizes, dtype=torch.float64),
        tuple(links),
    )

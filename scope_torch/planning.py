"""Planning the next pokes from the current belief: :func:`plan_touches`.

After a touch the robot knows the in-hand poses to a few millimetres and degrees
(:attr:`ScopeResult.poses`, the kept pose pairs, or the posterior samples). A poke planned for
the *nominal* grasp (the touch rig's fixed candidates) aims at a tool that is not there; a poke
planned from the belief aims at the tool where the belief places it, and its stroke is long
enough to meet the tool wherever the belief allows it to be.

:func:`plan_touches` reads only the result and its latest event (both arms' hand poses and
joint states, the object models) and the rig description of ``robots/`` (the arms' URDFs, base
poses, the table): never an event's truth or info, nothing from :mod:`scope_torch.sim`. It runs
in a fixed number of batched stages (no Python loop over proposals or trials):

1. **Proposals** (``PlanConfig.proposals`` per trial): a point of the tool's surface (its
   surface samples, object frame) placed by the belief mean; tip pokes (the poker's apex
   leads, approach within ``tip_tilt`` of the inward normal) and shaft pokes (the rod's side
   ``shaft_offset`` behind the apex leads, the rod across the approach, within
   ``shaft_tilt``), with random rolls. Rim points (normals within ``rim_angle`` of the grasp
   plane, the hand's x-z plane) are drawn ``rim_share`` of the time, from face interiors (at
   least ``edge_margin`` from the nearest sample of another face, a normal more than
   ``edge_angle`` away).
2. **Cheap checks** on all proposals: the poking hand approaches from its own side (its z
   within ``approach_cone`` of the shoulder-to-hand line), and the poker, at the long stroke's
   start and at the target under the belief mean, stays ``keepout_margin`` clear of the
   holding hand's hardware (the collision primitives of every link rigidly attached to its E
   frame), and the tool clear of the poking hand's.
3. **A preliminary score** ranks them: rim and face-interior targets, far from the earlier
   contacts (their points on the tool under the belief mean) and with poking-hand
   orientations far from the earlier touches' (so that the poker's offset and the tool's
   separate). The best ``pool`` x k go on to **IK at the target** (the fused damped
   least squares of :mod:`scope_torch.robot.ik`, from the poking arm's joints at the latest
   touch; from its home joints and ``ik_restarts`` random ones only where that fails; within
   the joint limits, ``limit_margin``) and **the mean's first contact** on the long stroke
   from ``standoff_max`` before the target to ``travel_max`` past it, which must be the
   target (within ``target_tol``).
4. **The belief's prediction** for the best ``shortlist`` x k of the survivors
   (``filter_shortlist`` x k after one touch, where fewer pokes meet the widened belief)
   (:func:`scope_torch.stroke.line_contact`: conservative advancement along the long stroke,
   ``predict_step``, batched over shortlist x kept pairs and draws of a widened belief): each
   pose's hit, first-contact distance, contact normal and point. The widened belief: with a
   posterior (several touches), ``wide_draws`` draws about the mean with standard deviations
   ``wide_scale`` x the posterior's, at least ``wide_floor``, weighted ``wide_share``; after
   one touch (the filter's kept pairs, far narrower than their error), ``filter_draws``
   draws with the one-touch error's scale (``filter_floor`` for the tool,
   ``filter_floor_poker`` for the poker), clipped to the prior box (``ScopeConfig.init_box``),
   weighted ``filter_share``. A candidate's **standoff** is ``standoff_min`` or the earliest
   predicted contact plus ``travel_margin``, its **travel** the latest predicted contact
   plus ``travel_margin`` (a guarded move: it stops at the first contact, so the travel only
   bounds how far it goes when the tool is not there). A kept pair in contact at the long
   stroke's start rejects it; a widened draw there counts as no hit. The final score adds
   the predicted hit probability and the share of predicted hits on the target's own face,
   ``edge_margin`` clear of its edges, under the whole belief.
5. **Realisation** of the shortlist's strokes (``path_poses`` poses from the standoff to the
   travel): where the tool is not met the poker runs to the end, so the travel stops short of
   the holding hand's hardware under the mean (before the first path pose past the target
   within ``keepout_margin``; the stroke must still cover every kept pair's predicted
   contact) and every final pose is checked; IK of every pose from the target's joints (a few
   centimetres away: the kernel's rows stop on convergence, ``ik_tol``) within the joint
   limits, joints continuous along the stroke (``max_joint_step``); the poker clear of the
   holding hand's hardware by ``keepout_margin`` under every kept pair's poses at the
   stroke's start and at that pair's predicted stop (a widened draw within the margin is a
   pose the poke does not serve); and both whole arms at the stroke's start, target and end:
   arm-arm (``arm_clearance``), object-arm and table. The point sets' checks are culled
   exactly by bounding spheres (2 cm groups of an object's samples, each box's samples) and
   the holding arm is placed once per trial.
6. **Choice** of ``k`` among the realisable ones that stay on the tool under the whole
   widened belief: the weight of the poses the stroke meets clear of the holding hand's
   hardware at least ``min_hit`` (where none reaches it, within ``hit_slack`` of the trial's
   best); greedily
   by score, each pick lowering the score of the candidates aimed near it (``spread``), so
   that the set covers several faces.

Why the planner keeps off edges: at an edge or corner the contact normal is any in a cone
between the faces' normals, while the estimator's contact model takes the tool SDF's gradient
at the contact (docs/multitouch.md: "The contact model at the truth"); a contact there is
misfitted even at the true poses. A face interior has one normal, and rim faces (normals in the
grasp plane) constrain the in-plane pose (x, z, theta) directly, where the broad faces
(normals along the finger axis) do it only through the holding arm's noisy wrench.

Why the margins: ``keepout_margin`` (10 mm, as the touch rig's) covers the belief's spread of
the poker's pose in the holding hand's frame after a few touches (its posterior spread:
docs/multitouch.md) on top of the hardware's primitives; the check runs under every kept pair.

Why the one-touch floors: after the first touch the filter's kept pairs are far more
concentrated than the estimate's error, so pokes chosen under those pairs aimed at a tool that
was not there (measured: docs/multitouch.md, "Planning the next touches"). ``filter_floor`` and
``filter_floor_poker`` are per-axis standard deviations of that error's scale.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Any

import numpy as np
import torch

from . import geometry as geo
from .point_index import derived_table
from .poke_geometry import PokeMix, check_index, poker_frame, shaft_radius
from .robot.surfaces import primitive_sdf, sample_primitive_surface
from .stroke import axis_angle, line_contact

__all__ = [
    "PlanConfig",
    "PlanningError",
    "TouchCandidates",
    "edge_distance",
    "plan_touches",
    "posterior_spread",
    "touch_done",
]


class PlanningError(RuntimeError):
    """No realisable poke was found for a trial."""


# ------------------------------------------------------------------------------------------
# candidates
# ------------------------------------------------------------------------------------------
@dataclass
class TouchCandidates:
    """Commandable pokes (a batch of K, or one when indexed): the touch rig's fixed candidates
    (:class:`scope_torch.sim.TouchRig`, from the nominal grasps) or planned ones
    (:func:`plan_touches`, from the belief). Any executor runs ``T_world_ee_path`` /
    ``q_path`` as a guarded move: until the first contact, at most to the path's end.

    Attributes:
        part: ``"tip"`` (the poker's apex leads) or ``"shaft"`` (the side of the rod leads,
            ``shaft_offset`` from the apex; the rod lies across the approach), one per
            candidate.
        shaft_offset: ``(K,)`` m (0 for tip pokes).
        target_ee: ``(K, 3)`` the target on the tool surface (nominal, or the belief mean's),
            tool arm's E frame.
        direction_ee: ``(K, 3)`` unit approach direction, tool arm's E frame.
        axis_ee: ``(K, 3)`` the poker's axis (its E z) at the target, tool arm's E frame.
        aim_poker: ``(K, 3)`` the aimed point of the poker, poker's object frame.
        T_world_ee_path: ``(K, P, 4, 4)`` the commanded poking-hand poses, world frame: the
            stroke from ``standoff`` before the target to ``travel`` past it.
        q_path: ``(K, P, 7)`` the poking arm's joint vectors realising them (IK within the
            limits, no arm-arm, object-arm or table collision, the poker clear of the holding
            hand's hardware).
        s_target: ``(K,)`` the path parameter where the aimed points meet (nominal or belief
            mean).
        standoff, travel: ``(K,)`` m.
        T_world_ee_tool: ``(4, 4)`` the holding hand's (fixed) pose; ``q_tool (7,)``.
        p_hit: ``(K,)`` planned pokes: the belief's predicted hit probability (None for the
            rig's).
        score: ``(K,)`` planned pokes: the planner's score (None for the rig's).
        info: planning statistics and timing (planned pokes; shared by the entries).
    """

    part: tuple[str, ...] | str
    shaft_offset: torch.Tensor
    target_ee: torch.Tensor
    direction_ee: torch.Tensor
    axis_ee: torch.Tensor
    aim_poker: torch.Tensor
    T_world_ee_path: torch.Tensor
    q_path: torch.Tensor
    s_target: torch.Tensor
    standoff: torch.Tensor
    travel: torch.Tensor
    T_world_ee_tool: torch.Tensor
    q_tool: torch.Tensor
    p_hit: torch.Tensor | None = None
    score: torch.Tensor | None = None
    info: dict[str, Any] = field(default_factory=dict, repr=False)

    _BATCHED = (
        "shaft_offset",
        "target_ee",
        "direction_ee",
        "axis_ee",
        "aim_poker",
        "T_world_ee_path",
        "q_path",
        "s_target",
        "standoff",
        "travel",
    )
    _OPTIONAL = ("p_hit", "score")

    @property
    def batched(self) -> bool:
        return not isinstance(self.part, str)

    def __len__(self) -> int:
        if not self.batched:
            raise TypeError("a single TouchCandidates entry has no len()")
        return len(self.part)

    def __getitem__(self, i: Any) -> TouchCandidates:
        if not self.batched:
            raise TypeError("a single TouchCandidates entry cannot be indexed")
        i = check_index(i, len(self), "i")
        kw = {k: getattr(self, k)[i] for k in self._BATCHED}
        kw.update({k: getattr(self, k)[i] for k in self._OPTIONAL if getattr(self, k) is not None})
        return replace(self, part=self.part[i], **kw)


# ------------------------------------------------------------------------------------------
# options
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlanConfig(PokeMix):
    """Options of :func:`plan_touches` (SI units, angles in radians; see the module doc); the
    tip/shaft mix of the proposals: :class:`~scope_torch.poke_geometry.PokeMix`'s fields."""

    proposals: int = 256
    pool: float = 3.0
    shortlist: float = 1.5
    path_poses: int = 10
    standoff_min: float = 0.02
    standoff_max: float = 0.05
    travel_max: float = 0.06
    travel_margin: float = 0.005
    rim_share: float = 0.75
    rim_angle: float = math.radians(20.0)
    edge_angle: float = math.radians(30.0)
    edge_margin: float = 0.002
    keepout_margin: float = 0.01
    arm_clearance: float = 0.005
    approach_cone: float = math.radians(80.0)
    max_joint_step: float = 0.15
    limit_margin: float = 1e-3
    ik_iters: int = 60
    ik_tol: float = 1e-7
    ik_restarts: int = 4
    spread: float = 0.015
    predict_points: tuple[int, int] = (150, 300)
    wide_draws: int = 16
    wide_floor: tuple[float, float] = (0.005, math.radians(5.0))
    filter_floor: tuple[float, float] = (0.025, math.radians(25.0))
    filter_floor_poker: tuple[float, float] = (0.008, math.radians(7.0))
    filter_draws: int = 48
    filter_share: float = 1.0
    wide_scale: float = 2.0
    wide_share: float = 0.5
    min_hit: float = 0.8
    hit_slack: float = 0.1
    filter_shortlist: float = 3.0
    plane_weight: float = 2.0
    plane_share: float = 0.5
    target_tol: float = 0.003
    predict_step: float = 0.004
    rig: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("proposals", "path_poses", "ik_iters"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"PlanConfig.{name} must be an integer >= 1, got {v!r}")
        if isinstance(self.ik_restarts, bool) or not isinstance(
            self.ik_restarts, (int, np.integer)
        ):
            raise ValueError(
                f"PlanConfig.ik_restarts must be an integer >= 0, got {self.ik_restarts!r}"
            )
        if self.ik_restarts < 0:
            raise ValueError(
                f"PlanConfig.ik_restarts must be an integer >= 0, got {self.ik_restarts!r}"
            )
        for name in ("pool", "shortlist", "filter_shortlist"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 1:
                raise ValueError(f"PlanConfig.{name} must be a number >= 1 (x k), got {v!r}")
        if self.shortlist > self.pool:
            raise ValueError(
                f"PlanConfig: need shortlist <= pool, got {self.shortlist} > {self.pool}"
            )
        if self.filter_shortlist > self.pool:
            raise ValueError(
                "PlanConfig: need filter_shortlist <= pool, got "
                f"{self.filter_shortlist} > {self.pool}"
            )
        if not (isinstance(self.ik_tol, (int, float)) and 0 < self.ik_tol <= 1e-4):
            raise ValueError(
                f"PlanConfig.ik_tol must be in (0, 1e-4] (m and rad), got {self.ik_tol!r}"
            )
        if self.path_poses < 2:
            raise ValueError(f"PlanConfig.path_poses must be >= 2, got {self.path_poses}")
        for name in (
            "standoff_min",
            "standoff_max",
            "travel_max",
            "travel_margin",
            "keepout_margin",
            "arm_clearance",
            "edge_margin",
            "spread",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"PlanConfig.{name} must be a finite length >= 0 (m), got {v!r}")
        if not (isinstance(self.predict_step, (int, float)) and 0 < self.predict_step < 0.05):
            raise ValueError(
                f"PlanConfig.predict_step must be in (0, 0.05) m, got {self.predict_step!r}"
            )
        if not 0 < self.standoff_min <= self.standoff_max:
            raise ValueError("PlanConfig: need 0 < standoff_min <= standoff_max")
        if not self.travel_max > self.travel_margin:
            raise ValueError("PlanConfig: need travel_max > travel_margin")
        if not 0.0 <= self.rim_share <= 1.0:
            raise ValueError(f"PlanConfig.rim_share must be in [0, 1], got {self.rim_share}")
        for name in ("wide_draws", "filter_draws"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"PlanConfig.{name} must be an integer >= 0, got {v!r}")
        for name in ("wide_floor", "filter_floor", "filter_floor_poker"):
            v = getattr(self, name)
            ok = isinstance(v, (tuple, list)) and len(v) == 2
            ok = ok and all(isinstance(x, (int, float)) and math.isfinite(x) and x >= 0 for x in v)
            if not ok:
                raise ValueError(
                    f"PlanConfig.{name} must be (m >= 0, rad >= 0): a standard deviation of "
                    f"translation and of rotation, got {v!r}"
                )
        for name in ("wide_share", "filter_share", "min_hit", "hit_slack", "plane_share"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"PlanConfig.{name} must be a number in [0, 1], got {v!r}")
            if (
                name in ("wide_share", "filter_share")
                and v > 0
                and not (self.wide_draws if name == "wide_share" else self.filter_draws)
            ):
                raise ValueError(
                    f"PlanConfig.{name} = {v} gives weight to widened draws, but their number "
                    f"({'wide_draws' if name == 'wide_share' else 'filter_draws'}) is 0"
                )
        if isinstance(self.plane_weight, bool) or not (
            isinstance(self.plane_weight, (int, float))
            and math.isfinite(self.plane_weight)
            and self.plane_weight >= 0
        ):
            raise ValueError(
                f"PlanConfig.plane_weight must be a finite number >= 0, got {self.plane_weight!r}"
            )
        if not (isinstance(self.wide_scale, (int, float)) and self.wide_scale >= 0):
            raise ValueError(
                f"PlanConfig.wide_scale must be a number >= 0, got {self.wide_scale!r}"
            )


# ------------------------------------------------------------------------------------------
# the robots' geometry (robots/ only)
# ------------------------------------------------------------------------------------------
_GROUND_LINKS = ("panda_link0", "panda_link1")


class _ArmShape:
    """An arm's collision primitives (URDF) as the planner checks them: the round ones
    (capsules; cylinders and spheres by their bounding capsules) as segments with radii, the
    boxes by surface samples (1 cm) and their exact signed distance; and the primitives of the
    links rigidly attached to its E frame (its hand's hardware), in E."""

    def __init__(self, robot: Any, T_world_base: torch.Tensor, q_home: torch.Tensor, width):
        self.robot, self.width = robot, float(width)
        self.T_wb = T_world_base.to(torch.float64)
        self.q_home = q_home.to(torch.float64)
        prims = [
            (p["link"], p["type"], dict(p["params"]), p["T_link_prim"].to(torch.float64))
            for p in robot.collision_primitives
            if p["type"] in ("box", "cylinder", "capsule", "sphere")
        ]
        self.links = sorted({ln for ln, *_ in prims}, key=[ln for ln, *_ in prims].index)
        li = {ln: i for i, ln in enumerate(self.links)}
        seg_link, seg_T, seg_h, seg_r, seg_up = [], [], [], [], []
        box_link, box_pts, box_prims = [], [], []
        for ln, kind, par, T in prims:
            if kind == "box" and ln in _GROUND_LINKS:
                continue  # the bases stand on the table, 1.1 m apart
            if kind == "box":
                p, _n = sample_primitive_surface(kind, par, 0.01)
                p = torch.as_tensor(p, dtype=torch.float64) @ T[:3, :3].T + T[:3, 3]
                box_pts.append(p)
                box_link.append(torch.full((len(p),), li[ln], dtype=torch.long))
                box_prims.append((li[ln], par, geo.invert(T)))
                continue
            h = 0.0 if kind == "sphere" else par["length"] / 2
            seg_link.append(li[ln])
            seg_T.append(T)
            seg_h.append(h)
            seg_r.append(par["radius"])
            seg_up.append(ln not in _GROUND_LINKS)
        self.seg_link = torch.tensor(seg_link, dtype=torch.long)
        self.seg_T = torch.stack(seg_T)
        self.seg_h = torch.tensor(seg_h, dtype=torch.float64)
        self.seg_r = torch.tensor(seg_r, dtype=torch.float64)
        self.seg_up = torch.tensor(seg_up)
        self.box_link = torch.cat(box_link) if box_link else torch.zeros(0, dtype=torch.long)
        self.box_pts = torch.cat(box_pts) if box_pts else torch.zeros(0, 3, dtype=torch.float64)
        self.box_prims = box_prims
        # the box samples grouped by box (each group rigid with its link): for the cull
        gid = (
            torch.cat([torch.full((len(p),), i, dtype=torch.long) for i, p in enumerate(box_pts)])
            if box_pts
            else torch.zeros(0, dtype=torch.long)
        )
        self.box_groups = _groups_by_id(self.box_pts, gid)
        # the hand's hardware: links whose pose in E does not depend on the joints
        qs = torch.stack((self.q_home, (robot.lower + robot.upper).double() / 2))
        poses = robot.link_poses(qs, width=self.width)
        T_be = robot.forward_kinematics(qs)
        self.hand = []
        for link, kind, par, T_lp in prims:
            T_el = geo.invert(T_be) @ poses[link]
            if float((T_el[0] - T_el[1]).abs().amax()) < 1e-9:
                self.hand.append((kind, par, geo.invert(T_el[0] @ T_lp)))  # E -> primitive
        # each hardware primitive's bounding sphere in E (the keep-out's cull)
        self.hand_spheres = [
            (-(T[:3, :3].T @ T[:3, 3]), _bounding_radius(kind, par)) for kind, par, T in self.hand
        ]
        self.box_spheres = [_bounding_radius("box", par) for _, par, _ in self.box_prims]

    def place(self, q: torch.Tensor) -> dict[str, torch.Tensor]:
        """The arm at joints ``q (N, 7)``: segments ``a, b (N, G, 3)``, box samples ``(N, Q,
        3)`` and the link poses ``(N, L, 4, 4)``, world frame."""
        poses = self.robot.link_poses(q, width=self.width)
        T_l = self.T_wb @ torch.stack([poses[ln] for ln in self.links], 1)  # (N, L, 4, 4)
        T_s = T_l[:, self.seg_link] @ self.seg_T  # (N, G, 4, 4)
        ax = T_s[..., :3, 2] * self.seg_h[:, None]
        c = T_s[..., :3, 3]
        Tb = T_l[:, self.box_link]
        xb = (Tb[..., :3, :3] @ self.box_pts[:, :, None])[..., 0] + Tb[..., :3, 3]
        return {"a": c - ax, "b": c + ax, "box": xb, "T_link": T_l}

    def box_sdf(self, x: torch.Tensor, placed: dict[str, torch.Tensor]) -> torch.Tensor:
        """``(N, S)`` smallest signed distance of world points ``x (N, S, 3)`` to the boxes."""
        out = torch.full(x.shape[:-1], math.inf, dtype=x.dtype)
        for li, par, T_pl in self.box_prims:
            T = T_pl @ geo.invert(placed["T_link"][:, li])  # world -> box frame
            xl = (T[:, None, :3, :3] @ x[..., None])[..., 0] + T[:, None, :3, 3]
            out = torch.minimum(out, primitive_sdf("box", par, xl))
        return out

    def hand_near(self, x_ee: torch.Tensor, groups: _Groups, margin: float) -> torch.Tensor:
        """``(R,)`` bool: some point of the rigid sets ``x_ee (R, N, 3)`` (the arm's E frame,
        grouped by ``groups``) lies within ``margin`` of its hand's hardware (signed distance
        ``<= margin``): :meth:`hand_sdf`'s answer, evaluated only for the (row, group,
        primitive) triples whose bounding spheres meet."""
        bad = torch.zeros(x_ee.shape[0], dtype=torch.bool)
        gc = groups.centres(x_ee)  # (R, G, 3)
        for (kind, par, T_pe), (o, rho) in zip(self.hand, self.hand_spheres, strict=True):
            near = (gc - o).norm(dim=-1) < groups.radii + rho + margin + 1e-9
            r, g = torch.nonzero(near, as_tuple=True)
            if len(r) == 0:
                continue
            p = groups.gather(x_ee, r, g)  # (n, L, 3)
            d = primitive_sdf(kind, par, p @ T_pe[:3, :3].T + T_pe[:3, 3])
            hit = ((d <= margin) & groups.valid[g]).any(-1)
            bad[r[hit]] = True
        return bad

    def boxes_contain(self, x: torch.Tensor, groups: _Groups, placed: dict) -> torch.Tensor:
        """``(R,)`` bool: some point of the rigid sets ``x (R, N, 3)`` (world) lies inside one
        of the arm's boxes placed as ``placed`` (rows of ``placed`` match ``x``, or one
        placement for all): :meth:`box_sdf` ``< 0``, culled by bounding spheres."""
        bad = torch.zeros(x.shape[0], dtype=torch.bool)
        gc = groups.centres(x)
        for (li, par, T_pl), rho in zip(self.box_prims, self.box_spheres, strict=True):
            T = T_pl @ geo.invert(placed["T_link"][:, li])  # (R or 1, 4, 4) world -> box
            o = placed["T_link"][:, li] @ geo.invert(T_pl)  # box -> world
            near = (gc - o[:, None, :3, 3]).norm(dim=-1) < groups.radii + rho + 1e-9
            r, g = torch.nonzero(near, as_tuple=True)
            if len(r) == 0:
                continue
            p = groups.gather(x, r, g)
            Tr = T[r if T.shape[0] > 1 else torch.zeros_like(r)]
            xl = p @ Tr[:, :3, :3].transpose(-1, -2) + Tr[:, None, :3, 3]
            hit = ((primitive_sdf("box", par, xl) < 0) & groups.valid[g]).any(-1)
            bad[r[hit]] = True
        return bad

    def hand_sdf(self, x_ee: torch.Tensor) -> torch.Tensor:
        """``(...)`` smallest signed distance of points ``x_ee (..., 3)`` (the arm's E frame)
        to its hand's hardware."""
        out = torch.full(x_ee.shape[:-1], math.inf, dtype=x_ee.dtype)
        for kind, par, T_pe in self.hand:
            xl = x_ee @ T_pe[:3, :3].T + T_pe[:3, 3]
            out = torch.minimum(out, primitive_sdf(kind, par, xl))
        return out


def _bounding_radius(kind: str, par: dict[str, Any]) -> float:
    """The radius of a primitive's bounding sphere about its origin."""
    if kind == "box":
        return 0.5 * math.sqrt(sum(float(v) ** 2 for v in par["size"]))
    if kind == "cylinder":
        return math.hypot(float(par["radius"]), float(par["length"]) / 2)
    if kind == "capsule":
        return float(par["radius"]) + float(par["length"]) / 2
    return float(par["radius"])


class _Groups:
    """A rigid point set's partition into groups (indices ``idx (G, L)`` padded, ``valid``),
    each with its bounding sphere's radius about the group's mean (rigid motions keep it):
    the culls test a group's sphere before its points."""

    def __init__(self, points: torch.Tensor, gid: torch.Tensor):
        G = int(gid.max()) + 1 if gid.numel() else 0
        counts = torch.bincount(gid, minlength=G)
        order = torch.argsort(gid, stable=True)
        rank = torch.arange(gid.numel()) - (torch.cumsum(counts, 0) - counts)[gid[order]]
        L = int(counts.max()) if G else 0
        self.idx = torch.zeros(G, L, dtype=torch.long)
        self.valid = torch.zeros(G, L, dtype=torch.bool)
        self.idx[gid[order], rank] = order
        self.valid[gid[order], rank] = True
        # (G, N) the groups' means as one matrix product
        self.w = torch.zeros(G, gid.numel(), dtype=points.dtype)
        self.w[gid, torch.arange(gid.numel())] = 1.0 / counts.clamp_min(1).to(points.dtype)[gid]
        c = self.centres(points[None])[0]
        d = (points[self.idx] - c[:, None]).norm(dim=-1)
        d = torch.where(self.valid, d, torch.zeros_like(d))
        self.radii = (d.amax(-1) if L else torch.zeros(G, dtype=d.dtype)) + 1e-9  # (G,)

    def centres(self, x: torch.Tensor) -> torch.Tensor:
        """``(R, G, 3)`` the groups' centres in the placed sets ``x (R, N, 3)``."""
        R, N = x.shape[:2]
        flat = x.transpose(1, 2).reshape(R * 3, N)  # one matrix product for all rows
        return (flat @ self.w.to(x.dtype).T).reshape(R, 3, -1).transpose(1, 2).contiguous()

    def gather(self, x: torch.Tensor, r: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """``(n, L, 3)`` the points of groups ``g`` in rows ``r`` of ``x (R, N, 3)``."""
        return x[r[:, None], self.idx[g]]


def _groups_by_id(points: torch.Tensor, gid: torch.Tensor) -> _Groups:
    return _Groups(points, gid)


def _cell_groups(points: torch.Tensor, cell: float = 0.02) -> _Groups:
    """Groups of ``points (N, 3)`` (one object's samples, its own frame) by cubic cells."""
    key = torch.floor(points.double() / cell).long()
    _, gid = torch.unique(key, dim=0, return_inverse=True)
    return _Groups(points.double(), gid)


def _near_segments(
    x: torch.Tensor, groups: _Groups, a: torch.Tensor, b: torch.Tensor, rad: torch.Tensor
) -> torch.Tensor:
    """``(R,)`` bool: some point of the rigid sets ``x (R, N, 3)`` is closer than ``rad (H,)``
    to one of the segments ``a, b (R, H, 3)`` (:func:`_point_segment`'s answer), testing the
    points only of the (row, group, segment) triples whose group sphere comes that close."""
    bad = torch.zeros(x.shape[0], dtype=torch.bool)
    if x.shape[1] == 0 or a.shape[1] == 0:
        return bad
    gc = groups.centres(x)
    near = _point_segment(gc, a, b) < groups.radii[:, None] + rad  # (R, G, H)
    r, g, h = torch.nonzero(near, as_tuple=True)
    if len(r) == 0:
        return bad
    p = groups.gather(x, r, g)  # (n, L, 3)
    d = _point_segment(p, a[r, h][:, None], b[r, h][:, None])[..., 0]  # (n, L)
    hit = ((d < rad[h][:, None]) & groups.valid[g]).any(-1)
    bad[r[hit]] = True
    return bad


def _point_segment(x: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``(N, S, G)`` distances of points ``x (N, S, 3)`` to segments ``a, b (N, G, 3)``."""
    ab = b - a
    t = ((x[:, :, None] - a[:, None]) * ab[:, None]).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-18)[
        :, None
    ]
    p = a[:, None] + t.clamp(0, 1)[..., None] * ab[:, None]
    return (x[:, :, None] - p).norm(dim=-1)


def _segment_segment(a0, a1, b0, b1) -> torch.Tensor:
    """``(N, G, H)`` distances between segments ``a0, a1 (N, G, 3)`` and ``b0, b1 (N, H, 3)``:
    the closest points' parameters in closed form, clamped (Ericson, Real-Time Collision
    Detection 5.1.9), and, as a guard, the distances of the four end points."""
    d1 = (a1 - a0)[:, :, None]
    d2 = (b1 - b0)[:, None]
    r = a0[:, :, None] - b0[:, None]
    aa = (d1 * d1).sum(-1).clamp_min(1e-18)
    ee = (d2 * d2).sum(-1).clamp_min(1e-18)
    f = (d2 * r).sum(-1)
    c = (d1 * r).sum(-1)
    bb = (d1 * d2).sum(-1)
    den = aa * ee - bb * bb
    s = torch.where(den > 1e-18, ((bb * f - c * ee) / den.clamp_min(1e-18)), 0 * den).clamp(0, 1)
    t = (bb * s + f) / ee
    s = torch.where(
        t < 0, (-c / aa).clamp(0, 1), torch.where(t > 1, ((bb - c) / aa).clamp(0, 1), s)
    )
    t = t.clamp(0, 1)
    p = a0[:, :, None] + s[..., None] * d1
    q = b0[:, None] + t[..., None] * d2
    return (p - q).norm(dim=-1)


@lru_cache(maxsize=8)
def _rig(path: str | None, width_tool: float, width_poker: float) -> dict[str, Any]:
    from .robot.rig import load_rig

    rig = load_rig(path)
    arms = {}
    for k, w in (("tool", width_tool), ("poker", width_poker)):
        a = rig.arms[k]
        arms[k] = _ArmShape(a.robot, a.T_world_base, a.q_home, w)
    shoulder = {
        k: (rig.arms[k].T_world_base @ torch.tensor([0.0, 0.0, 0.333, 1.0], dtype=torch.float64))[
            :3
        ]
        for k in arms
    }
    table = getattr(rig, "table", None)
    return {
        "arms": arms,
        "shoulder": shoulder,
        "table_top": None if table is None else float(table.top_height),
    }


# ------------------------------------------------------------------------------------------
# the objects' geometry
# ------------------------------------------------------------------------------------------
def edge_distance(obj: Any, edge_angle: float = math.radians(30.0)) -> torch.Tensor:
    """``(N,)`` for each surface sample of ``obj``: the distance (m) to the nearest sample of
    another face, i.e. whose normal is more than ``edge_angle`` from its own (an upper bound
    of the distance to the edge, within the samples' spacing). Cached on the model."""

    def build() -> torch.Tensor:
        from scipy.spatial import cKDTree

        p = obj.surface_points.detach().double().cpu().numpy()
        n = obj.surface_normals.detach().double().cpu().numpy()
        tree = cKDTree(p)
        out = np.full(len(p), np.inf)
        # nearest neighbours in growing shells until each sample finds one of another face
        for k in (16, 64, 256, len(p)):
            todo = np.nonzero(~np.isfinite(out))[0]
            if len(todo) == 0:
                break
            kk = min(k, len(p))
            d, j = tree.query(p[todo], k=kk)
            d, j = d.reshape(len(todo), kk), j.reshape(len(todo), kk)
            other = (n[j] * n[todo, None]).sum(-1) < math.cos(edge_angle)
            hit = other.any(1)
            first = other.argmax(1)
            out[todo[hit]] = d[hit, first[hit]]
        return torch.as_tensor(out)

    return derived_table(obj, ("edge_distance", round(float(edge_angle), 9)), build)


def _point_set(obj: Any, stride: int) -> tuple[torch.Tensor, _Groups]:
    """Every ``stride``-th surface sample of ``obj`` (float64, its frame) and their 2 cm
    groups for the culled checks. Cached on the model."""

    def build() -> tuple[torch.Tensor, _Groups]:
        p = obj.surface_points.detach().to(torch.float64)[::stride]
        return p, _cell_groups(p)

    return derived_table(obj, ("plan_point_set", int(stride)), build)


# ------------------------------------------------------------------------------------------
# the belief
# ------------------------------------------------------------------------------------------
def posterior_spread(result: Any) -> dict[str, torch.Tensor]:
    """``{"poker", "tool"}: (..., 3)`` the belief's standard deviations of each object's
    hand-plane pose ``(x, z, theta)`` (m, m, rad): the posterior chains' (``result.posterior
    ["sd_*"]``) where they ran, else the weighted spread of the kept pose pairs (theta: the
    circular standard deviation about the weighted mean)."""
    out = {}
    for k, b in result.poses.items():
        x = b.xzt.to(torch.float64)
        w = b.weights.to(torch.float64)
        w = w / w.sum(-1, keepdim=True)
        m = (w[..., None] * x[..., :2]).sum(-2, keepdim=True)
        sd_xz = ((w[..., None] * (x[..., :2] - m) ** 2).sum(-2)).sqrt()
        c = (w * torch.cos(x[..., 2])).sum(-1)
        s = (w * torch.sin(x[..., 2])).sum(-1)
        r = torch.sqrt(c**2 + s**2).clamp(1e-12, 1.0)
        sd_t = torch.sqrt(-2.0 * torch.log(r))
        out[k] = torch.cat((sd_xz, sd_t[..., None]), -1)
    post = getattr(result, "posterior", None)
    if post is not None:
        u = post.used.to(torch.bool)[..., None]
        out = {k: torch.where(u, post.sd[k].to(v), v) for k, v in out.items()}
    return out


def touch_done(
    result: Any,
    sd_trans: float = 0.002,
    sd_rot: float = math.radians(1.5),
    budget: int | None = None,
) -> torch.Tensor:
    """``(...)`` bool: stop touching, because the tool's belief is tight (its posterior
    standard deviations of x and z at most ``sd_trans`` m and of theta at most ``sd_rot``
    rad, :func:`posterior_spread`) or the touch budget is spent (``len(result.events) >=
    budget``). Only a posterior's spread counts (the several-touch search's chains,
    ``result.posterior.used``): the filter's kept pairs after one touch are far narrower
    than its error (docs/multitouch.md, "Planning the next touches")."""
    if not (sd_trans >= 0 and sd_rot >= 0):
        raise ValueError(f"sd_trans and sd_rot must be >= 0, got {sd_trans!r}, {sd_rot!r}")
    if budget is not None and (isinstance(budget, bool) or int(budget) < 1):
        raise ValueError(f"budget must be None or an integer >= 1, got {budget!r}")
    sd = posterior_spread(result)["tool"]
    done = (sd[..., :2] <= sd_trans).all(-1) & (sd[..., 2] <= sd_rot)
    post = getattr(result, "posterior", None)  # the filter's kept pairs are no posterior
    done &= torch.zeros_like(done) if post is None else post.used.to(torch.bool)
    if budget is not None and len(result.events) >= int(budget):
        done = torch.ones_like(done)
    return done


# ------------------------------------------------------------------------------------------
# the planner
# ------------------------------------------------------------------------------------------
def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _frame(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rotations with columns ``(b', a x b', a)``: z along unit ``a``, x along ``b`` made
    orthogonal to ``a``."""
    b = _unit(b - (b * a).sum(-1, keepdim=True) * a)
    return torch.stack((b, torch.linalg.cross(a, b), a), -1)


def _rot_angle(Ra: torch.Tensor, Rb: torch.Tensor) -> torch.Tensor:
    tr = (Ra.transpose(-1, -2) @ Rb).diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.acos(((tr - 1) / 2).clamp(-1.0, 1.0))


def _check_result(result: Any) -> None:
    if not getattr(result, "events", None):
        raise ValueError("plan_touches needs a result that has seen at least one touch")
    ev = result.events[-1]
    for arm in ("poker", "tool"):
        if getattr(ev, arm).q is None:
            raise ValueError(
                f"plan_touches: the latest event's {arm} arm has no joint state (event.{arm}.q): "
                "the planner needs both arms' joints"
            )


def plan_touches(
    result: Any,
    k: int = 24,
    seed: int | None = None,
    config: PlanConfig | None = None,
    **options: Any,
) -> TouchCandidates | list[TouchCandidates]:
    """``k`` realisable pokes aimed at the tool surface as the belief of ``result`` places it
    (see the module doc for the stages, checks and margins). ``seed`` seeds the proposals
    (the same result and seed give the same plan). ``config``: a :class:`PlanConfig`;
    ``options`` override its fields. Returns a :class:`TouchCandidates` of ``k`` pokes for a
    single-trial result, a list of them (one per trial) for a batched one (trial batch
    ``(B,)``); ``info`` holds the planning time and the stages' survivors. Raises
    :class:`PlanningError` when a trial has no realisable poke (after two retries: four times
    the proposals, then also four times the pool and shortlists and 2/3 of ``travel_max``); a
    trial with fewer than ``k``
    repeats its best ones (``info["repeated"]``)."""
    t0 = time.perf_counter()
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be an integer >= 1, got {k!r}")
    cfg = config if config is not None else PlanConfig()
    if not isinstance(cfg, PlanConfig):
        raise TypeError(f"config must be a PlanConfig, got {type(cfg).__name__}")
    if options:
        cfg = replace(cfg, **options)
    _check_result(result)
    ev = result.events[-1]
    batch = tuple(ev.batch_shape)
    if len(batch) > 1:
        raise ValueError(f"plan_touches takes one trial or a (B,) batch, got batch {batch}")
    B = batch[0] if batch else 1
    with torch.no_grad():
        try:
            out = _plan(result, int(k), 0 if seed is None else int(seed), cfg, B)
        except PlanningError:  # once more with four times the proposals
            big = replace(cfg, proposals=4 * cfg.proposals)
            s0 = 0 if seed is None else int(seed)
            try:
                out = _plan(result, int(k), 1 + s0, big, B)
            except PlanningError:  # a last time: four times the pool, shorter travels
                big = replace(
                    big,
                    pool=4 * cfg.pool,
                    shortlist=4 * cfg.shortlist,
                    filter_shortlist=4 * cfg.filter_shortlist,
                    travel_max=max(cfg.travel_margin * 2, 2 * cfg.travel_max / 3),
                )
                out = _plan(result, int(k), 2 + s0, big, B)
            for c in out:
                c.info["retried"] = True
    dt = time.perf_counter() - t0
    for c in out:
        c.info["plan_s"] = dt / B
        c.info["plan_call_s"] = dt
    return out if batch else out[0]


def _plan(result: Any, K: int, seed: int, cfg: PlanConfig, B: int) -> list[TouchCandidates]:
    f64 = torch.float64
    ev = result.events[-1]
    tool, poker = ev.tool.object, ev.poker.object
    rig = _rig(
        cfg.rig,
        float(torch.as_tensor(ev.tool.gripper_width).reshape(-1)[0]),
        float(torch.as_tensor(ev.poker.gripper_width).reshape(-1)[0]),
    )
    arm_t, arm_p = rig["arms"]["tool"], rig["arms"]["poker"]
    gen = torch.Generator().manual_seed(seed)
    stats: dict[str, Any] = {}
    stage_s: dict[str, float] = {}
    t_last = [time.perf_counter()]

    def lap(name: str) -> None:  # wall time of each stage (info["stage_s"])
        t = time.perf_counter()
        stage_s[name] = t - t_last[0]
        t_last[0] = t

    def bt(x: torch.Tensor, tail: int) -> torch.Tensor:  # (B, ...) view of a (*batch, ...)
        return x.to(f64).reshape(B, *x.shape[x.dim() - tail :])

    T_w_te = bt(ev.tool.T_world_ee, 2)  # (B, 4, 4)
    q_tool = bt(ev.tool.q, 1)
    q_pk = bt(ev.poker.q, 1)
    est = result.estimate()
    T_to_m = bt(est["tool"], 2)  # (B, 4, 4) belief mean, tool E -> object
    T_po_m = bt(est["poker"], 2)
    T_to_n = bt(result.poses["tool"].T_ee_obj, 3)  # (B, n, 4, 4) kept pairs
    T_po_n = bt(result.poses["poker"].T_ee_obj, 3)
    w_n = bt(result.poses["tool"].weights, 1)
    w_n = w_n / w_n.sum(-1, keepdim=True)
    M = cfg.proposals

    # ---- 1. proposals -------------------------------------------------------------------
    pts = tool.surface_points.to(f64)
    nrm = tool.surface_normals.to(f64)
    e_dist = edge_distance(tool, cfg.edge_angle).to(f64)
    y_obj = T_to_m[:, :3, :3].transpose(-1, -2) @ torch.tensor([0.0, 1.0, 0.0], dtype=f64)
    rim = (nrm[None] @ y_obj[..., None])[..., 0].abs() <= math.sin(cfg.rim_angle)  # (B, N)
    interior = (e_dist >= cfg.edge_margin + 1e-3)[None].expand_as(rim)
    # the holding hand's hardware: targets (belief mean) clear of it by the margin
    tgt_all_e = geo.transform_points(T_to_m, pts)  # (B, N, 3) tool E
    free = arm_t.hand_sdf(tgt_all_e) > cfg.keepout_margin
    # and facing the poking arm (a face turned away cannot be approached from its side)
    n_all_w = geo.transform_vectors(T_w_te @ T_to_m, nrm[None].expand(B, -1, -1))
    to_sh = _unit(rig["shoulder"]["poker"] - geo.transform_points(T_w_te @ T_to_m, pts))
    free &= (n_all_w * to_sh).sum(-1) >= math.cos(cfg.approach_cone)
    w_rim = (rim & interior & free).to(f64)
    w_any = (interior & free).to(f64) + 1e-3 * free.to(f64)
    if not bool((w_any.sum(-1) > 0).all()):
        raise PlanningError("plan_touches: a trial has no tool surface point clear of the hand")
    use_rim = (torch.rand(B, M, generator=gen, dtype=f64) < cfg.rim_share) & (
        w_rim.sum(-1, keepdim=True) > 0
    )
    i_rim = torch.multinomial(w_rim + (w_rim.sum(-1, keepdim=True) == 0), M, True, generator=gen)
    i_any = torch.multinomial(w_any, M, True, generator=gen)
    it = torch.where(use_rim, i_rim, i_any)  # (B, M) tool surface samples
    tgt_o = pts[it]  # object frame
    nrm_o = nrm[it]
    T_w_to = T_w_te @ T_to_m  # (B, 4, 4)
    tgt_w = geo.transform_points(T_w_to, tgt_o)
    n_w = _unit((T_w_to[:, None, :3, :3] @ nrm_o[..., None])[..., 0])
    shaft = torch.rand(B, M, generator=gen, dtype=f64) < cfg.shaft_fraction
    tilt = (
        torch.where(shaft, cfg.shaft_tilt, cfg.tip_tilt)
        * torch.rand(B, M, generator=gen, dtype=f64).sqrt()
    )
    ax = torch.randn(B, M, 3, generator=gen, dtype=f64)
    ax = _unit(ax - (ax * n_w).sum(-1, keepdim=True) * n_w)
    d_w = _unit((axis_angle(ax * tilt[..., None]) @ (-n_w)[..., None])[..., 0])
    spin = 2 * math.pi * torch.rand(B, M, generator=gen, dtype=f64)
    psi = 2 * math.pi * torch.rand(B, M, generator=gen, dtype=f64)
    # after one touch (no posterior): plane_share of the rim proposals approach in the holding
    # hand's plane, and their tip pokes roll the poking hand's plane parallel to it (below):
    # the belief's errors are in-plane motions of each hand's plane, so such a line stays in
    # the tool's plane wherever the belief puts the tool
    post = getattr(result, "posterior", None)
    has_post = (
        torch.zeros(B, dtype=torch.bool) if post is None else post.used.to(torch.bool).reshape(B)
    )
    y_te = T_w_te[:, None, :3, 1]  # (B, 1, 3) the holding hand's plane normal
    flat = (
        (~has_post)[:, None]
        & torch.gather(rim, 1, it)
        & (torch.rand(B, M, generator=gen, dtype=f64) < cfg.plane_share)
    )
    d_in = _unit(d_w - (d_w * y_te).sum(-1, keepdim=True) * y_te)
    d_w = torch.where(flat[..., None], d_in, d_w)
    lo, hi = cfg.shaft_offset
    off = torch.where(shaft, lo + (hi - lo) * torch.rand(B, M, generator=gen, dtype=f64), 0.0)
    pg = poker_frame(poker)
    a_po, u0 = pg["axis"], pg["u0"]
    Rd = geo.rotation_from_z(d_w)
    rod = torch.cos(spin)[..., None] * Rd[..., 0] + torch.sin(spin)[..., None] * Rd[..., 1]
    # the poker's object frame in the world: its axis along d (tip, rolled by psi about it) or
    # along the rod (shaft, the side u0 leading along d, towards the tool)
    F_po = _frame(a_po.expand(B, M, 3), u0.expand(B, M, 3))  # (B, M, 3, 3) object -> frame
    R_tip = _frame(d_w, rod)
    R_shaft = _frame(rod, d_w)  # x (the leading side) along d
    R_frame = torch.where(shaft[..., None, None], R_shaft, R_tip)
    # the roll that turns the poking hand's y (its plane's normal) closest to the holding
    # hand's: u, E's y in the rolled frame's coordinates, t the target direction there
    u_y = (F_po.transpose(-1, -2) @ T_po_m[:, None, :3, :3].transpose(-1, -2))[..., :, 1]
    t_y = (R_tip.transpose(-1, -2) @ y_te[..., None])[..., 0]
    psi_p = torch.atan2(
        t_y[..., 1] * u_y[..., 0] - t_y[..., 0] * u_y[..., 1],
        t_y[..., 0] * u_y[..., 0] + t_y[..., 1] * u_y[..., 1],
    )
    psi = torch.where(flat, psi_p, psi)
    roll = torch.where(shaft, torch.zeros_like(psi), psi)
    R_roll = axis_angle(torch.stack((0 * roll, 0 * roll, roll), -1))
    R_po = R_frame @ R_roll @ F_po.transpose(-1, -2)  # world <- poker object
    r_sh = torch.where(shaft, shaft_radius(pg, off), torch.zeros_like(off))
    aim = pg["apex"] - off[..., None] * a_po + (r_sh[..., None] * u0)  # object frame
    axis_w = torch.where(shaft[..., None], rod, d_w)
    T_w_po = geo.make_transform(R_po, tgt_w - (R_po @ aim[..., None])[..., 0])
    T_w_pe0 = T_w_po @ geo.invert(T_po_m)[:, None]  # hand pose at the target (B, M, 4, 4)

    lap("proposals")

    def shift(T: torch.Tensor, d: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        out = T.clone()
        out[..., :3, 3] = out[..., :3, 3] + s[..., None] * d
        return out

    # ---- 2. cheap checks on every proposal ----------------------------------------------------
    z = T_w_pe0[..., :3, 2]
    u = _unit(T_w_pe0[..., :3, 3] - rig["shoulder"]["poker"])
    ok = (z * u).sum(-1) >= math.cos(cfg.approach_cone)
    stats["proposals"] = B * M
    stats["rejected_approach"] = int((~ok).sum())
    pk_sub, pk_g = _point_set(poker, 6)
    tl_sub, tl_g = _point_set(tool, 4)
    T_te_w = geo.invert(T_w_te)[:, None]
    clear = torch.ones_like(ok)
    km = cfg.keepout_margin
    for s in (-cfg.standoff_max, 0.0):  # a guarded stroke stops at the first contact
        T_pe = shift(T_w_pe0, d_w, torch.full_like(tilt, s))
        x_te = geo.transform_points(T_te_w @ T_pe @ T_po_m[:, None], pk_sub)  # (B, M, S, 3)
        clear &= ~arm_t.hand_near(x_te.reshape(B * M, -1, 3), pk_g, km).reshape(B, M)
        x_pe = geo.transform_points(geo.invert(T_pe) @ T_w_to[:, None], tl_sub)
        clear &= ~arm_p.hand_near(x_pe.reshape(B * M, -1, 3), tl_g, km).reshape(B, M)
    stats["rejected_keepout_mean"] = int((ok & ~clear).sum())
    ok &= clear
    lap("cheap_checks")

    # ---- 3. preliminary score, a pool: IK at the target, the mean's first contact ----------
    prev_c, prev_R, prev_ok = _earlier(result, B, T_to_m, T_po_m, poker, tool)
    spread_c = _min_dist(tgt_o, prev_c, prev_ok)  # (B, M) m, inf if none
    R_hand = T_w_pe0[..., :3, :3]
    ang = _rot_angle(R_hand[:, :, None], prev_R[:, None]).amin(-1)  # every earlier touch
    rim_p = torch.gather(rim, 1, it).to(f64)
    edge_p = e_dist[it]
    score0 = (
        1.0 * rim_p
        + (edge_p / 0.004).clamp(max=1.0)
        + (spread_c / 0.03).clamp(max=1.0)
        + (ang / math.radians(45.0)).clamp(max=1.0)
        + 0.3 * torch.rand(B, M, generator=gen, dtype=f64)
    )
    # after one touch (no posterior): pokes whose line stays in the tool's grasp plane under
    # the belief's errors (those are in-plane: x, z, theta of each hand's plane): the approach
    # in the holding hand's plane and the poking hand's plane parallel to it
    in_plane = 1.0 - ((d_w * y_te).sum(-1).abs() / math.sin(cfg.rim_angle)).clamp(max=1.0)
    parallel = (T_w_pe0[..., :3, 1] * y_te).sum(-1).abs()
    score0 = score0 + torch.where(
        has_post[:, None], 0.0, cfg.plane_weight * (in_plane + parallel) / 2
    )
    score0 = torch.where(ok, score0, torch.full_like(score0, -math.inf))
    S1 = min(M, max(K, math.ceil(cfg.pool * K)))
    top = score0.topk(S1, dim=-1).indices  # (B, S1)
    alive = torch.gather(ok, 1, top)

    def pick(x: torch.Tensor, idx_: torch.Tensor) -> torch.Tensor:
        n_ = idx_.shape[1]
        idx = idx_.reshape(B, n_, *([1] * (x.dim() - 2))).expand(B, n_, *x.shape[2:])
        return torch.gather(x, 1, idx)

    names = ("d_w", "T_w_pe0", "tgt_o", "nrm_o", "shaft", "off", "aim", "axis_w", "score0")
    vals = (d_w, T_w_pe0, tgt_o, nrm_o, shaft, off, aim, axis_w, score0)
    cand = dict(zip(names, vals, strict=True))
    cand = {k_: pick(v, top) for k_, v in cand.items()}
    # IK at the target: from the poking arm's joints at the latest touch; from home where that
    # fails (the fused DLS kernel; rows stop on convergence)
    robot = arm_p.robot
    lo_q = robot.lower.to(f64) + cfg.limit_margin
    hi_q = robot.upper.to(f64) - cfg.limit_margin
    T_bw = geo.invert(arm_p.T_wb)
    T_t = (T_bw @ cand["T_w_pe0"]).reshape(-1, 4, 4)
    q_t, c_t = robot.inverse_kinematics(
        T_t,
        q0=q_pk[:, None].expand(B, S1, 7).reshape(-1, 7),
        n_restarts=0,
        tol=cfg.ik_tol,
        max_iter=cfg.ik_iters,
    )
    c_t &= ((q_t > lo_q) & (q_t < hi_q)).all(-1)
    again = torch.nonzero(~c_t & alive.reshape(-1)).flatten()
    if len(again):
        q_h, c_h = robot.inverse_kinematics(
            T_t[again],
            q0=arm_p.q_home.expand(len(again), 7),
            n_restarts=cfg.ik_restarts,
            generator=gen,
            tol=cfg.ik_tol,
            max_iter=cfg.ik_iters,
        )
        c_h &= ((q_h > lo_q) & (q_h < hi_q)).all(-1)
        q_t[again] = torch.where(c_h[:, None], q_h, q_t[again])
        c_t[again] = c_h
    q_t, c_t = q_t.reshape(B, S1, 7), c_t.reshape(B, S1)
    stats["rejected_ik"] = int((alive & ~c_t).sum())
    alive &= c_t
    lap("ik_target")
    # the mean's first contact on a long stroke must be the target (within target_tol)
    span = cfg.standoff_max + cfg.travel_max
    f32 = torch.float32
    npk, ntl = cfg.predict_points
    from .active import _reverse_margin, _subset

    stroke_kw = {
        "step": cfg.predict_step,
        "n_bisect": 5,
        "poker_points": _subset(poker.surface_points, npk, f32),
        "tool_points": _subset(tool.surface_points, ntl, f32),
        "indexed_detail": True,
        "reverse_margin": _reverse_margin(poker, tool, npk),
    }

    def ends(T0: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a_ = shift(T0, d, torch.full(T0.shape[:-2], -cfg.standoff_max, dtype=f64))
        return a_.to(f32), shift(T0, d, torch.full(T0.shape[:-2], cfg.travel_max, dtype=f64)).to(
            f32
        )

    sc_m = line_contact(
        poker,
        tool,
        *ends(cand["T_w_pe0"], cand["d_w"]),  # (B, S1, 4, 4)
        T_po_m[:, None].to(f32),
        T_w_te[:, None].to(f32),
        T_to_m[:, None].to(f32),
        **stroke_kw,
    )
    intended = sc_m.hit & (
        (sc_m.contact_tool.to(f64) - cand["tgt_o"]).norm(dim=-1) <= cfg.target_tol
    )
    stats["rejected_mean_contact"] = int((alive & ~intended).sum())
    alive &= intended
    lap("mean_contact")

    # ---- 4. the shortlist: the belief's prediction on the long stroke ----------------------
    short = cfg.shortlist if bool(has_post.all()) else max(cfg.shortlist, cfg.filter_shortlist)
    S = min(S1, max(K, math.ceil(short * K)))
    sc0 = torch.where(alive, cand["score0"], torch.full_like(cand["score0"], -math.inf))
    top2 = sc0.topk(S, dim=-1).indices  # (B, S)
    alive = torch.gather(alive, 1, top2)
    cand = {k_: pick(v, top2) for k_, v in cand.items()}
    q_t = pick(q_t, top2)
    d_w, T_w_pe0, tgt_o, nrm_o = cand["d_w"], cand["T_w_pe0"], cand["tgt_o"], cand["nrm_o"]
    shaft, off, aim, axis_w, score0 = (cand[k_] for k_ in names[4:])
    stats["pool"], stats["shortlist"] = S1, S

    # the prediction's poses: the kept pairs and draws of a widened belief about the mean (the
    # kept pairs can be far narrower than the error, above all after one touch: the filter's
    # pairs, without a posterior, get the one-touch error's scale, clipped to the prior box)
    n_keep = T_po_n.shape[1]
    xzt_m = {k_: v.to(f64).reshape(B, 3) for k_, v in result.estimate_xzt().items()}
    sd = {k_: v.to(f64).reshape(B, 3) for k_, v in posterior_spread(result).items()}
    W = cfg.wide_draws if bool(has_post.all()) else max(cfg.wide_draws, cfg.filter_draws)
    share = torch.where(
        has_post,
        torch.tensor(cfg.wide_share if cfg.wide_draws else 0.0, dtype=f64),
        torch.tensor(cfg.filter_share if cfg.filter_draws else 0.0, dtype=f64),
    )  # (B,) the widened draws' weight

    def sd3(v: tuple[float, float]) -> torch.Tensor:
        return torch.tensor([v[0]] * 2 + [v[1]], dtype=f64)

    box = getattr(getattr(result, "config", None), "init_box", None) or {}
    wide = {}
    for k_ in ("poker", "tool"):  # two objects, not a loop over proposals
        fl_f = sd3(cfg.filter_floor if k_ == "tool" else cfg.filter_floor_poker)
        floor = torch.where(has_post[:, None], sd3(cfg.wide_floor), fl_f)  # (B, 3)
        z_ = torch.randn(B, W, 3, generator=gen, dtype=f64)
        xw = xzt_m[k_][:, None] + torch.maximum(cfg.wide_scale * sd[k_], floor)[:, None] * z_
        if k_ in box:  # the prior's support: nothing outside it is possible
            half = torch.tensor(box[k_], dtype=f64)
            xw = torch.maximum(torch.minimum(xw, half), -half)
        wide[k_] = geo.se2_to_matrix(xw) @ result.nominal[k_].to(f64)
    T_po_x = torch.cat((T_po_n, wide["poker"]), 1)  # (B, n + W, 4, 4)
    T_to_x = torch.cat((T_to_n, wide["tool"]), 1)
    if W:
        w_x = torch.cat(((1 - share[:, None]) * w_n, (share[:, None] / W).expand(B, W)), 1)
    else:
        w_x = w_n
    nx = T_po_x.shape[1]
    a_, e_ = ends(T_w_pe0, d_w)
    sc = line_contact(
        poker,
        tool,
        a_[:, :, None],  # (B, S, 1, 4, 4)
        e_[:, :, None],
        T_po_x[:, None].to(f32),  # (B, 1, nx, 4, 4)
        T_w_te[:, None, None].to(f32),
        T_to_x[:, None].to(f32),
        **stroke_kw,
    )
    dist = -cfg.standoff_max + sc.s.to(f64) * span
    at_start = sc.hit & (sc.s <= 0)  # in contact at the long stroke's start
    hit = sc.hit & ~at_start  # (B, S, nx) met on the way
    w_p = w_x[:, None]
    p_hit = (w_p * hit.to(f64)).sum(-1)
    start_share = (w_p * at_start.to(f64)).sum(-1)
    inf = torch.full_like(dist, math.inf)
    d_first = torch.where(hit, dist, inf).amin(-1)
    d_last = torch.where(hit, dist, -inf).amax(-1)
    standoff = torch.maximum(
        torch.full_like(d_first, cfg.standoff_min), -d_first + cfg.travel_margin
    ).clamp(max=cfg.standoff_max)
    travel = (d_last + cfg.travel_margin).clamp(min=cfg.travel_margin, max=cfg.travel_max)
    travel = torch.where(p_hit > 0, travel, torch.full_like(travel, cfg.travel_max))
    # predicted contacts on the target's face, clear of its edges, under every pose
    ct = sc.contact_tool.to(f64)  # (B, S, nx, 3) tool object frame of pose i
    nt = _unit(
        (
            sc.normal.to(f64)[..., None, :]
            @ T_w_te[:, None, None, :3, :3]
            @ T_to_x[:, None, :, :3, :3]
        )[..., 0, :]
    )  # object frame
    j = torch.cdist(ct.reshape(B, -1, 3), pts[None].expand(B, -1, -1)).argmin(-1)
    e_pred = e_dist[j].reshape(B, S, nx)
    same = (nt * nrm_o[:, :, None]).sum(-1) >= math.cos(cfg.edge_angle)
    face_ok = hit & same & (e_pred >= cfg.edge_margin)
    face = (w_p * face_ok.to(f64)).sum(-1) / p_hit.clamp_min(1e-12)
    edge_share = (w_p * (hit & ~face_ok).to(f64)).sum(-1)
    score = score0 + 3.0 * p_hit + 2.0 * face - 3.0 * edge_share - 3.0 * start_share
    # a kept pair in contact at the start: the stroke would start in the tool (rejected); a
    # widened draw there only lowers the score (and counts as no hit)
    bad_pred = at_start[..., :n_keep].any(-1) | (p_hit <= 0)
    stats["rejected_prediction"] = int((alive & bad_pred).sum())
    alive &= ~bad_pred
    lap("prediction")

    # ---- 5. realisation: paths, IK, keep-out under every pair, collisions ---------------------
    P = cfg.path_poses
    uu = torch.linspace(0.0, 1.0, P, dtype=f64)

    def mean_near(s_: torch.Tensor) -> torch.Tensor:
        """(B, S, Q) the stroke at positions s_ (B, S, Q) under the mean: the poker within
        the margin of the holding hand's hardware, or the tool of the poking hand's."""
        T_ = T_w_pe0[:, :, None].expand(*s_.shape, 4, 4).clone()
        T_[..., :3, 3] = T_[..., :3, 3] + s_[..., None] * d_w[:, :, None]
        x_ = geo.transform_points(T_te_w[:, :, None] @ T_ @ T_po_m[:, None, None], pk_sub)
        n_ = arm_t.hand_near(x_.reshape(-1, len(pk_sub), 3), pk_g, km)
        x_ = geo.transform_points(geo.invert(T_) @ T_w_to[:, None, None], tl_sub)
        n_ |= arm_p.hand_near(x_.reshape(-1, len(tl_sub), 3), tl_g, km)
        return n_.reshape(s_.shape)

    # where the tool is not met the stroke runs to its end: the travel stops short of the
    # holding hand's hardware under the mean (before the first path pose past the target
    # within the margin), and every pose of the final path is checked
    s_path = -standoff[..., None] + uu * (standoff + travel)[..., None]  # (B, S, P)
    bad_s = mean_near(s_path) & (s_path > 0)
    j_bad = torch.where(bad_s, torch.arange(P).expand_as(bad_s), P).amin(-1)  # (B, S)
    s_prev = torch.gather(s_path, 2, (j_bad - 1).clamp(min=0)[..., None])[..., 0]
    travel = torch.where(j_bad < P, s_prev.clamp(min=cfg.travel_margin), travel)
    s_path = -standoff[..., None] + uu * (standoff + travel)[..., None]
    near_path = mean_near(s_path).any(-1)
    # the (possibly shortened) stroke must still cover every kept pair's predicted contact;
    # a widened draw met past its end is a pose the poke does not serve
    covered = hit & (dist <= travel[..., None])
    near_path |= (hit & ~covered)[..., :n_keep].any(-1)
    stats["rejected_keepout_path"] = int((alive & near_path).sum())
    alive &= ~near_path
    path = T_w_pe0[:, :, None].expand(B, S, P, 4, 4).clone()
    path[..., :3, 3] = path[..., :3, 3] + s_path[..., None] * d_w[:, :, None]
    s_target = (P - 1) * standoff / (standoff + travel)
    j0 = s_target.round().long().clamp(0, P - 1)
    # every stroke pose from the target's joints (a few cm away: a few DLS steps)
    qp, cp = robot.inverse_kinematics(
        (T_bw @ path).reshape(-1, 4, 4),
        q0=q_t[:, :, None].expand(B, S, P, 7).reshape(-1, 7),
        n_restarts=0,
        tol=cfg.ik_tol,
        max_iter=cfg.ik_iters,
    )
    qp = qp.reshape(B, S, P, 7).to(f64)
    ok_ik = cp.reshape(B, S, P).all(-1) & ((qp > lo_q) & (qp < hi_q)).all(-1).all(-1)
    ok_ik &= (qp[:, :, 1:] - qp[:, :, :-1]).abs().amax((-1, -2)) <= cfg.max_joint_step
    stats["rejected_ik_path"] = int((alive & ~ok_ik).sum())
    alive &= ok_ik
    lap("ik_path")
    # the poker under every predicted pose (kept pairs and widened draws) clear of the holding
    # hand's hardware, and the tool of the poking hand's: under pose i the stroke runs from its
    # start to pose i's predicted stop (or, for a pose it misses, to its end)
    js = torch.stack((torch.zeros_like(j0), j0, torch.full_like(j0, P - 1)), -1)  # (B, S, 3)
    T_c = torch.gather(path, 2, js[..., None, None].expand(B, S, 3, 4, 4))  # (B, S, 3, 4, 4)
    s_i = torch.where(covered, dist, travel[..., None])  # (B, S, nx)
    T_stop = T_w_pe0[:, :, None].expand(B, S, nx, 4, 4).clone()
    T_stop[..., :3, 3] = T_stop[..., :3, 3] + s_i[..., None] * d_w[:, :, None]
    T_chk = torch.cat(
        (T_c[:, :, :1].expand(B, S, nx, 4, 4)[:, :, None], T_stop[:, :, None]), 2
    )  # (B, S, 2, nx, 4, 4)
    pk_in = T_te_w[:, :, None, None] @ T_chk @ T_po_x[:, None, None]
    x_te = geo.transform_points(pk_in, pk_sub).reshape(-1, len(pk_sub), 3)
    near_x = arm_t.hand_near(x_te, pk_g, km).reshape(B, S, 2, nx).any(2)  # (B, S, nx)
    tl_in = geo.invert(T_chk) @ T_w_te[:, None, None, None] @ T_to_x[:, None, None]
    x_pe = geo.transform_points(tl_in, tl_sub).reshape(-1, len(tl_sub), 3)
    near_x |= arm_p.hand_near(x_pe, tl_g, km).reshape(B, S, 2, nx).any(2)
    # a kept pair within the margin rejects the poke; a widened draw within it counts as a
    # pose the poke does not serve (the choice below asks for hits clear of the hardware)
    near = near_x[..., :n_keep].any(-1)
    p_clear = (w_p * (covered & ~near_x).to(f64)).sum(-1)  # (B, S)
    stats["rejected_keepout_belief"] = int((alive & near).sum())
    alive &= ~near
    lap("keepout_belief")
    # whole arms at the three poses (the mean's objects): arm-arm, object-arm, table; the
    # holding arm placed once per trial; point sets tested only where their groups' spheres
    # come near a primitive
    rb = torch.arange(B).repeat_interleave(S * 3)  # row -> trial
    A_p = arm_p.place(torch.gather(qp, 2, js[..., None].expand(B, S, 3, 7)).reshape(-1, 7))
    A_t1 = arm_t.place(q_tool)  # (B, ...): the holding arm does not move
    A_t = {k_: v[rb] for k_, v in A_t1.items()}
    clr = cfg.arm_clearance
    seg_pt = arm_p.seg_r[:, None] + arm_t.seg_r + clr
    bad = (_segment_segment(A_p["a"], A_p["b"], A_t["a"], A_t["b"]) < seg_pt).flatten(1).any(-1)
    bad |= _near_segments(A_p["box"], arm_p.box_groups, A_t["a"], A_t["b"], arm_t.seg_r + clr)
    bad |= _near_segments(A_t["box"], arm_t.box_groups, A_p["a"], A_p["b"], arm_p.seg_r + clr)
    pk3, pk3_g = _point_set(poker, 3)
    tl3, tl3_g = _point_set(tool, 3)
    pk_w = geo.transform_points(T_c.reshape(-1, 4, 4) @ T_po_m[rb], pk3)  # (R3, N, 3)
    tl_w = geo.transform_points(T_w_to, tl3)[rb]  # (R3, N, 3)
    bad |= _near_segments(pk_w, pk3_g, A_t["a"], A_t["b"], arm_t.seg_r)
    bad |= arm_t.boxes_contain(pk_w, pk3_g, A_t)
    bad |= _near_segments(tl_w, tl3_g, A_p["a"], A_p["b"], arm_p.seg_r)
    bad |= arm_p.boxes_contain(tl_w, tl3_g, A_p)
    top_z = rig["table_top"]
    if top_z is not None:
        for A, arm in ((A_p, arm_p), (A_t, arm_t)):
            z = torch.minimum(A["a"][..., 2], A["b"][..., 2]) - arm.seg_r
            bad |= z[:, arm.seg_up].amin(-1) < top_z + clr
            if A["box"].shape[1]:
                bad |= A["box"][..., 2].amin(-1) < top_z + clr
        bad |= (pk_w[..., 2].amin(-1) < top_z) | (tl_w[..., 2].amin(-1) < top_z)
    bad = bad.reshape(B, S, 3).any(-1)
    stats["rejected_collision"] = int((alive & bad).sum())
    alive &= ~bad
    lap("collision")

    # ---- 6. choose k: greedy by score, spread over the tool ---------------------------------
    n_ok = alive.sum(-1)
    if bool((n_ok == 0).any()):
        b = int(torch.nonzero(n_ok == 0)[0, 0])
        raise PlanningError(
            f"plan_touches: no realisable poke for trial {b} among {S} shortlisted of {M} "
            f"proposals; rejections: {stats}"
        )
    # targets that stay on the tool under the whole (widened) belief: the predicted share of
    # poses the stroke meets, clear of the holding hand's hardware, at least min_hit, or,
    # where no realisable poke reaches it, the trial's best
    stats["realisable"] = int(n_ok.sum())
    p_best = torch.where(alive, p_clear, torch.zeros_like(p_clear)).amax(-1, keepdim=True)
    floor_hit = torch.minimum(p_best - cfg.hit_slack, torch.full_like(p_best, cfg.min_hit))
    sure = p_clear >= floor_hit - 1e-9
    stats["rejected_min_hit"] = int((alive & ~sure).sum())
    alive &= sure
    n_ok = alive.sum(-1)
    sc_live = torch.where(alive, score, torch.full_like(score, -math.inf))
    d2 = torch.cdist(tgt_o, tgt_o) ** 2  # (B, S, S)
    chosen = torch.zeros(B, K, dtype=torch.long)
    cur = sc_live.clone()
    ar = torch.arange(B)
    for m in range(K):  # K picks of vectorised ops (not a loop over proposals)
        c = cur.argmax(-1)
        chosen[:, m] = c
        cur = cur - 1.5 * torch.exp(-d2[ar, c] / (2 * cfg.spread**2))
        cur[ar, c] = -math.inf
        # a trial out of live candidates starts over from its best (repeats, reported)
        out_of = ~torch.isfinite(cur.amax(-1))
        cur = torch.where(out_of[:, None], sc_live, cur)
    repeated = (K - n_ok).clamp_min(0)
    stats["kept"] = int(n_ok.sum())
    lap("choice")
    stats["stage_s"] = stage_s

    def sel(x: torch.Tensor) -> torch.Tensor:
        idx = chosen.reshape(B, K, *([1] * (x.dim() - 2))).expand(B, K, *x.shape[2:])
        return torch.gather(x, 1, idx)

    R_te = T_w_te[:, None, :3, :3].transpose(-1, -2)
    tgt_e = geo.transform_points(T_to_m, tgt_o)  # (B, S, 3) tool E (mean)
    fields_b = {
        "shaft_offset": sel(off),
        "target_ee": sel(tgt_e),
        "direction_ee": sel((R_te @ d_w[..., None])[..., 0]),
        "axis_ee": sel((R_te @ axis_w[..., None])[..., 0]),
        "aim_poker": sel(aim),
        "T_world_ee_path": sel(path),
        "q_path": sel(qp),
        "s_target": sel(s_target),
        "standoff": sel(standoff),
        "travel": sel(travel),
        "p_hit": sel(p_hit),
        "score": sel(score),
    }
    shaft_k = sel(shaft)
    out = []
    for b in range(B):  # packing per trial (views), after all the work
        info = dict(stats)
        info["stage_s"] = dict(stage_s)
        info["repeated"] = int(repeated[b])
        out.append(
            TouchCandidates(
                part=tuple("shaft" if s else "tip" for s in shaft_k[b].tolist()),
                T_world_ee_tool=T_w_te[b],
                q_tool=q_tool[b],
                info=info,
                **{k_: v[b] for k_, v in fields_b.items()},
            )
        )
    return out


def _earlier(result, B, T_to_m, T_po_m, poker, tool):
    """The earlier touches under the belief mean: each hit's contact point on the tool
    (object frame; the poker's contact-region sample nearest the tool at the stop) and every
    touch's poking-hand rotation (world). Returns ``(c (B, E, 3), R (B, E, 3, 3), hit (B, E))``
    (misses have ``hit`` False; their rotations still count as tried orientations)."""
    f64 = torch.float64
    T_st = torch.stack([e.poker.T_world_ee.to(f64).reshape(B, 4, 4) for e in result.events], 1)
    T_te = torch.stack([e.tool.T_world_ee.to(f64).reshape(B, 4, 4) for e in result.events], 1)
    miss = torch.stack(
        [torch.as_tensor(e.miss).reshape(-1).expand(B) for e in result.events], 1
    ).to(torch.bool)
    reg = poker.surface_points.to(f64)[poker.contact_region.to(torch.bool)]
    T_to_po = geo.invert(T_te @ T_to_m[:, None]) @ T_st @ T_po_m[:, None]  # (B, E, 4, 4)
    x = geo.transform_points(T_to_po, reg)  # (B, E, R, 3) tool object frame
    d, g = tool.sdf(x.to(tool.surface_points.dtype), compute_grad=True)
    i = d.argmin(-1)
    xi = torch.gather(x, 2, i[..., None, None].expand(B, x.shape[1], 1, 3))[:, :, 0]
    di = torch.gather(d.to(f64), 2, i[..., None])[..., 0]
    gi = _unit(torch.gather(g.to(f64), 2, i[..., None, None].expand(B, x.shape[1], 1, 3))[:, :, 0])
    c = xi - di[..., None] * gi
    return c, T_st[..., :3, :3], ~miss


def _min_dist(p: torch.Tensor, c: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    """``(B, M)`` distance of points ``p (B, M, 3)`` to the nearest of ``c (B, E, 3)`` where
    ``ok (B, E)``; inf where none."""
    d = torch.cdist(p, c)
    return torch.where(ok[:, None], d, torch.full_like(d, math.inf)).amin(-1)

"""Several touches on one rig: fixed hidden grasps, a set of commandable pokes, their outcomes.

``TouchRig(tool, poker, seed)`` draws the tool hand's pose and K candidate pokes from what the
robot knows (the nominal grasps and the arm poses; the stream of ``seed``), and one hidden
pair of true in-hand poses (the stream of ``truth_seed``, default ``seed``) that stays fixed
over all touches (no slip). ``rig.touch(i)`` executes candidate ``i`` with the true poses: the
poking hand moves along the candidate's straight stroke until the true poker first meets the
true tool (:func:`scope_torch.stroke.stroke_contact`), then presses (see docs/sim.md,
"Several touches: TouchRig").
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np
import torch

from .. import geometry as geo
from ..events import ContactEvent, GroundTruth
from ..planning import TouchCandidates
from ..poke_geometry import PokeMix, poker_frame, shaft_radius
from ..stroke import interpolate_path, push_direction, stroke_contact
from . import noise as nz
from ._common import (
    SimulationError,
    axis_angle,
    ik_starts,
    random_rotation_small,
    rot_z,
    single_thread,
    solve_ik,
    uniform,
)
from .collision import (
    any_placed_point_in_primitives,
    collision_report,
    point_groups,
    single_arm_report,
)
from .dual_arm import DualArmConfig
from .gripper import FINGER_HALF_X
from .measure import RigContext as _Context
from .measure import force_detected as _detected
from .measure import measure_touch
from .placement import draw_stratified, normal_strata, reachable_contact_points, sample_in_hand_pose

__all__ = ["TouchRig", "TouchRigConfig", "TouchCandidates", "RigTruth", "build_touch_rigs"]


@dataclass(frozen=True)
class TouchRigConfig(PokeMix):
    """Options of the touch rig (SI units, angles in radians).

    Candidates:
        n_candidates: K, the number of commandable pokes (>= 1; default 24).
        standoff: the stroke starts this far before the target, along the approach (m).
        travel: the stroke ends this far past the target (m): a poke meets a tool that is up
            to ``travel`` deeper than the nominal one.
        first_travel: ``travel`` of the standard first poke (longer: it should touch).
        path_poses: P, commanded hand poses along a stroke (evenly spaced, ends included).
        record_poses: hand poses kept in an event's ``poker.path`` (start to stop).
        shaft_fraction, tip_tilt, shaft_tilt, shaft_offset: the candidates' mix of tip and
            shaft pokes (:class:`~scope_torch.poke_geometry.PokeMix`).
        target_tol: with the nominal grasps the first contact must lie this close to the
            target (on the tool) and to the aimed point (on the poker), m.
        keepout_margin: the nominal poker stays this far from the holding hand's hardware
            (and the tool from the poking hand's) over the whole stroke, m.
        max_joint_step: largest joint change between consecutive commanded poses (rad).
        proposal_batch, max_rounds: proposals drawn per round, rounds before giving up.
        check_chunk: proposals checked at once (in draw order, until K have passed).
        substeps: positions sampled per stroke segment in the contact search.
        sim: the :class:`~scope_torch.sim.DualArmConfig` for the grasp spreads and validity
            tests, the tool hand's jitter, the push (``mu``, ``force_range``), the sensors
            (``window``, ``cov``), detection (``min_force_sigma``, ``max_remeasure``), IK and
            clearances.
    """

    n_candidates: int = 24
    standoff: float = 0.04
    travel: float = 0.02
    first_travel: float = 0.03
    path_poses: int = 16
    record_poses: int = 12
    target_tol: float = 0.003
    keepout_margin: float = 0.01
    max_joint_step: float = 0.15
    proposal_batch: int = 128
    check_chunk: int = 128
    max_rounds: int = 30
    substeps: int = 4
    sim: DualArmConfig = field(default_factory=DualArmConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        k = self.n_candidates
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(f"n_candidates must be an integer >= 1, got {k!r}")
        object.__setattr__(self, "n_candidates", int(k))
        for name in ("standoff", "travel", "first_travel"):
            v = float(getattr(self, name))
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a positive length (m), got {v!r}")
        for name in ("path_poses", "record_poses"):
            if int(getattr(self, name)) < 2:
                raise ValueError(f"{name} must be >= 2")
        for name in ("proposal_batch", "check_chunk", "max_rounds", "substeps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1")
        if not isinstance(self.sim, DualArmConfig):
            raise TypeError(f"sim must be a DualArmConfig, got {type(self.sim).__name__}")


@dataclass(frozen=True)
class RigTruth:
    """The rig's hidden grasps: ``T_ee_obj = {"poker", "tool"}: (4, 4)`` (as ``event.truth``),
    their hand-plane parts ``xzt`` and calibration errors ``T_cal``."""

    T_ee_obj: dict[str, torch.Tensor]
    xzt: dict[str, torch.Tensor]
    T_cal: dict[str, torch.Tensor]


def _take(prop: dict[str, Any], idx: torch.Tensor) -> dict[str, Any]:
    out = {}
    for k, v in prop.items():
        out[k] = [v[i] for i in idx.tolist()] if isinstance(v, list) else v[idx]
    return out


def _stream(seed: int, *keys: int) -> torch.Generator:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    state = np.random.SeedSequence([0x70C4, int(seed), *keys]).generate_state(1, np.uint64)[0]
    g = torch.Generator()
    g.manual_seed(int(state) & ((1 << 63) - 1))
    return g


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _align(u_a, w_a, u_b, w_b) -> torch.Tensor:
    """Rotations ``R (..., 3, 3)`` with ``R w_a = w_b`` and ``R u_a = u_b`` (u orthogonal to w,
    all unit)."""
    Fa = torch.stack((u_a, torch.linalg.cross(w_a, u_a), w_a), -1)
    Fb = torch.stack((u_b, torch.linalg.cross(w_b, u_b), w_b), -1)
    return Fb @ Fa.transpose(-1, -2)


def _perp(v: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """A unit vector orthogonal to unit ``v``, from ``ref`` (falls back to another axis)."""
    ref = ref.expand_as(v)
    u = ref - (ref * v).sum(-1, keepdim=True) * v
    alt = torch.tensor([0.0, 1.0, 0.0], dtype=v.dtype).expand_as(v)
    alt = alt - (alt * v).sum(-1, keepdim=True) * v
    bad = u.norm(dim=-1, keepdim=True) < 1e-6
    return _unit(torch.where(bad, alt, u))


class TouchRig:
    """A dual-arm rig with fixed hidden grasps and K commandable pokes (see the module doc).

    Args:
        tool, poker: objects as for :func:`~scope_torch.sim.sample_dual_arm_event`.
        seed: non-negative integer: the tool hand's pose and the candidates (and, unless
            ``truth_seed`` is given, the hidden grasps and the touches' forces and noise).
        truth_seed: the stream of the hidden grasps and of the touches (default ``seed``).
            Rigs with the same ``seed`` and different ``truth_seed`` have identical
            candidates: the candidates never read the truth.
        n_candidates: K (overrides ``config.n_candidates``).
        noise: the sensor model (default :class:`~scope_torch.sim.SensorNoise`).
        config: a :class:`TouchRigConfig`; ``options`` override its fields.
    Attributes:
        truth (:class:`RigTruth`), candidates (:class:`TouchCandidates`, K), first (the
        standard first poke), T_world_ee_tool, q_tool, tool, poker, config, n_touches,
        info (build statistics and timing).
    """

    def __init__(
        self,
        tool: Any = "wrench",
        poker: Any = "poker",
        seed: int = 0,
        truth_seed: int | None = None,
        n_candidates: int | None = None,
        noise: nz.SensorNoise | None = None,
        config: TouchRigConfig | None = None,
        **options: Any,
    ):
        t0 = time.perf_counter()
        if n_candidates is not None:
            options["n_candidates"] = n_candidates
        cfg = config if config is not None else TouchRigConfig()
        if not isinstance(cfg, TouchRigConfig):
            raise TypeError(f"config must be a TouchRigConfig, got {type(cfg).__name__}")
        known = {f.name for f in fields(TouchRigConfig)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise TypeError(f"unknown option(s) {unknown} for TouchRig; known: {sorted(known)}")
        cfg = replace(cfg, **options)
        if noise is None:
            noise = nz.SensorNoise()
        if not isinstance(noise, nz.SensorNoise):
            raise TypeError(f"noise must be a SensorNoise, got {type(noise).__name__}")
        truth_seed = seed if truth_seed is None else truth_seed
        self.seed, self.truth_seed = seed, truth_seed
        g_arm = _stream(seed, 0)
        g_truth = _stream(truth_seed, 1)
        self.config = cfg
        self.noise = noise
        self.n_touches = 0
        self.stats: Counter = Counter()
        with single_thread():
            ctx = self._ctx = _Context(tool, poker, noise, cfg.sim)
            self.tool, self.poker = ctx.tool, ctx.poker
            self._setup_poker_geometry()
            self.T_world_ee_tool, self.q_tool = self._tool_hand(g_arm)
            self.candidates = self._draw_candidates(g_arm, cfg.n_candidates)
            self.first = self._standard_poke()
            self.truth = self._draw_truth(g_truth)
        self.info = {
            "seed": seed,
            "truth_seed": truth_seed,
            "tool": self.tool.name,
            "poker": self.poker.name,
            "stats": dict(self.stats),
            "build_seconds": time.perf_counter() - t0,
        }

    # -- what the robot knows ------------------------------------------------------------
    def _setup_poker_geometry(self) -> None:
        self._frame = poker_frame(self.poker)
        self._axis_po = self._frame["axis"]  # E's z in the poker's object frame
        self._y_po = self.poker.T_ee_obj_nominal.to(torch.float64)[1, :3]
        self._apex = self._frame["apex"]
        self._u0 = self._frame["u0"]

    def _tool_hand(self, g) -> tuple[torch.Tensor, torch.Tensor]:
        """The holding hand's pose (jittered, rolled and tilted about the rig's home pose like
        the dual-arm sampler) and its IK solution, clear of the table."""
        ctx, cfg = self._ctx, self.config.sim
        arm = ctx.arms["tool"]
        T_nom = self.tool.T_ee_obj_nominal.to(torch.float64)
        for _ in range(cfg.max_tries):
            p = ctx.p_tool_nominal + uniform(g, (3,), -cfg.hand_jitter, cfg.hand_jitter)
            roll = uniform(g, (), -cfg.hand_roll, cfg.hand_roll)
            R = ctx.R_tool_nominal @ rot_z(roll) @ random_rotation_small(g, (), cfg.hand_tilt)
            T = geo.make_transform(R, p)
            q, ok = solve_ik(arm, T[None], ik_starts(arm, cfg.ik_starts, 1, g))
            if not bool(ok[0]):
                self.stats["tool_hand_ik_failed"] += 1
                continue
            T = arm.T_world_base @ arm.robot.forward_kinematics(q[0])
            pts = geo.transform_points(T @ T_nom, ctx.tool_pts)[None]
            rep = single_arm_report(ctx.geometry["tool"], q, pts, ctx.table_top)
            if any(bool(v[0]) for v in rep.values()):
                self.stats["tool_hand_table"] += 1
                continue
            return T, q[0]
        raise SimulationError(
            f"no reachable tool hand pose in {cfg.max_tries} tries: {dict(self.stats)}"
        )

    def _propose(self, g, B: int) -> dict[str, Any]:
        """``B`` random proposals on the nominal tool (the arm stream only)."""
        cfg = self.config
        ctx = self._ctx
        T_nom = self.tool.T_ee_obj_nominal.to(torch.float64)
        if not hasattr(self, "_strata"):
            allowed = reachable_contact_points(
                self.tool, T_nom, ctx.width["tool"], cfg.sim.finger_clearance
            )
            if len(allowed) == 0:
                raise SimulationError("no nominal tool surface point outside the fingers")
            self._strata = normal_strata(ctx.tool_nrm, allowed)
        it = draw_stratified(g, self._strata, B)
        target = geo.transform_points(T_nom, ctx.tool_pts[it])  # tool E
        normal = geo.transform_vectors(T_nom, ctx.tool_nrm[it])
        shaft = torch.rand(B, generator=g, dtype=torch.float64) < cfg.shaft_fraction
        tilt_max = torch.where(shaft, cfg.shaft_tilt, cfg.tip_tilt)
        ang = uniform(g, (B,), 0.0, 1.0) * tilt_max
        axis = torch.randn(B, 3, generator=g, dtype=torch.float64)
        axis = _unit(axis - (axis * normal).sum(-1, keepdim=True) * normal)
        d = (axis_angle(axis * ang[:, None]) @ (-normal)[..., None])[..., 0]
        psi = uniform(g, (B,), 0.0, 2 * math.pi)
        off = uniform(g, (B,), *cfg.shaft_offset)
        spin = uniform(g, (B,), 0.0, 2 * math.pi)  # shaft: the rod's direction about d
        # orientation of the poker's object frame in the tool's E
        a_po = self._axis_po.expand(B, 3)
        c, s = torch.cos(psi)[:, None], torch.sin(psi)[:, None]
        u_po = c * self._u0 + s * torch.linalg.cross(a_po, self._u0.expand(B, 3))
        R_d = geo.rotation_from_z(d)
        cs, ss = torch.cos(spin)[:, None], torch.sin(spin)[:, None]
        rod = cs * R_d[..., 0] + ss * R_d[..., 1]  # a unit vector across d
        # tip: axis -> d, u_po -> a direction across d set by psi (the roll about the axis)
        R_tip = _align(u_po, a_po, rod, d)
        # shaft: axis -> rod, u_po (the side that leads) -> d
        R_shaft = _align(u_po, a_po, d, rod)
        R = torch.where(shaft[:, None, None], R_shaft, R_tip)
        axis_ee = torch.where(shaft[:, None], rod, d)
        off = torch.where(shaft, off, torch.zeros_like(off))
        aim = (
            self._apex
            - off[:, None] * a_po
            + (
                torch.where(shaft, shaft_radius(self._frame, off), torch.zeros_like(off))[:, None]
                * u_po
            )
        )
        part = ["shaft" if b else "tip" for b in shaft.tolist()]
        return {
            "part": part,
            "offset": off,
            "target": target,
            "d": d,
            "axis": axis_ee,
            "R": R,
            "aim": aim,
            "travel": torch.full((B,), cfg.travel, dtype=torch.float64),
        }

    def _paths(self, prop: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        """World poking-hand paths ``(B, P, 4, 4)`` and the nominal contact parameter."""
        cfg = self.config
        T_pe_po = self.poker.T_ee_obj_nominal.to(torch.float64)
        R, aim, d, target = prop["R"], prop["aim"], prop["d"], prop["target"]
        T_te_po = geo.make_transform(R, target - (R @ aim[..., None])[..., 0])
        T_te_pe = T_te_po @ geo.invert(T_pe_po)
        P = cfg.path_poses
        u = torch.linspace(0.0, 1.0, P, dtype=torch.float64)
        s = -cfg.standoff + u[None] * (cfg.standoff + prop["travel"][:, None])  # (B, P)
        T = T_te_pe[:, None].expand(-1, P, 4, 4).clone()
        T[..., :3, 3] = T[..., :3, 3] + s[..., None] * d[:, None]
        s_target = (P - 1) * cfg.standoff / (cfg.standoff + prop["travel"])
        return self.T_world_ee_tool @ T, s_target

    def _realise(self, prop: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The proposals that a robot can execute as intended (nominal grasps): ``(ok (B,),
        paths (B, P, 4, 4), q (B, P, 7))``; the checks run cheapest first, on survivors
        (the approach, the keep-out, the nominal stroke's contact, IK, the whole arms)."""
        ctx, cfg, st = self._ctx, self.config, self.stats
        paths, s_target = self._paths(prop)
        B, P = paths.shape[:2]
        st["proposals"] += B
        q_all = torch.zeros(B, P, 7, dtype=torch.float64)
        ok = torch.ones(B, dtype=torch.bool)
        # 1. the poking hand approaches from its own side (at the target)
        j0 = int(round(float(s_target[0]))) if B else 0
        z = paths[:, j0, :3, 2]
        u = _unit(paths[:, j0, :3, 3] - ctx.shoulder["poker"])
        good = (z * u).sum(-1) >= math.cos(cfg.sim.approach_cone)
        st["rejected_approach"] += int((~good).sum())
        ok &= good
        T_pe_po = self.poker.T_ee_obj_nominal.to(torch.float64)
        T_te_to = self.tool.T_ee_obj_nominal.to(torch.float64)
        # 2. the nominal objects stay clear of the other hand's hardware over the stroke
        sel = torch.nonzero(ok)[:, 0]
        if len(sel):
            S = len(sel)
            T_pe = paths[sel].reshape(S * P, 4, 4)
            T_te_w = geo.invert(self.T_world_ee_tool)
            ko_t, ko_p = ctx.keepout["tool"], ctx.keepout["poker"]
            pts, grp = self._keepout_points()
            m = -cfg.keepout_margin

            def inside(key, T, ko, shrink):  # every placement of a rigid point set, culled
                return any_placed_point_in_primitives(
                    pts[key], T, ko.T_prim_ee, ko.kind, ko.size, shrink, grp[key]
                )

            # every third surface sample (<= 4.5 mm apart, well inside the margin)
            hit = inside("poker", T_te_w @ T_pe @ T_pe_po, ko_t, m)
            hit |= inside("tool", geo.invert(T_pe) @ self.T_world_ee_tool @ T_te_to, ko_p, m)
            hit |= inside("poker_hw", T_te_w @ T_pe, ko_t, -0.003)
            hit = hit.reshape(S, P).any(-1)
            st["rejected_gripper"] += int(hit.sum())
            ok[sel] = ~hit
        # 3. the nominal stroke's first contact is the intended one (the contact search
        # is the dearest test of the three: on the survivors of the keep-out)
        sel = torch.nonzero(ok)[:, 0]
        if len(sel):
            sc = stroke_contact(
                self.poker,
                self.tool,
                paths[sel],
                T_pe_po,
                self.T_world_ee_tool,
                T_te_to,
                substeps=2,
            )
            c_te = geo.transform_points(T_te_to, sc.contact_tool[:, None])[:, 0]
            good = sc.hit & ((c_te - prop["target"][sel]).norm(dim=-1) <= cfg.target_tol)
            good &= (sc.contact_poker - prop["aim"][sel]).norm(dim=-1) <= cfg.target_tol
            st["rejected_not_intended_contact"] += int((~good).sum())
            ok[sel] = good
        # 4. IK at the target (home and random starts from the arm stream), then along the path
        # from that solution; joints continuous along the stroke
        sel = torch.nonzero(ok)[:, 0]
        if len(sel):
            arm = ctx.arms["poker"]
            starts = ik_starts(arm, cfg.sim.ik_starts, len(sel), self._g_arm_ik)
            q0, ok0 = solve_ik(arm, paths[sel, j0], starts)
            # 0.1 um: the stop pose of a touch is solved again exactly
            qp, okp = solve_ik(
                arm,
                paths[sel].reshape(-1, 4, 4),
                q0[:, None, None].expand(-1, P, 1, 7).reshape(-1, 1, 7),
                tol=1e-7,
                max_iter=30,
            )
            qp = qp.reshape(len(sel), P, 7)
            good = ok0 & okp.reshape(len(sel), P).all(-1)
            good &= (qp[:, 1:] - qp[:, :-1]).abs().amax((-1, -2)) <= cfg.max_joint_step
            st["rejected_ik"] += int((~good).sum())
            q_all[sel] = qp
            ok[sel] = good
        # 5. whole arms along the stroke (every third commanded pose and the last: the links
        # move by less than 15 mm in between): arm-arm, object-arm, table
        sel = torch.nonzero(ok)[:, 0]
        if len(sel):
            js = torch.tensor(sorted(set(range(0, P, 3)) | {P - 1}))
            Pc = len(js)
            n = len(sel) * Pc
            T_w_to = self.T_world_ee_tool @ T_te_to
            tl = geo.transform_points(T_w_to, ctx.tool_pts).expand(n, -1, -1)
            pk = geo.transform_points(
                (paths[sel][:, js] @ T_pe_po).reshape(n, 1, 4, 4), ctx.poker_pts
            )
            rep = collision_report(
                ctx.geometry["tool"],
                self.q_tool.expand(n, 7),
                ctx.geometry["poker"],
                q_all[sel][:, js].reshape(n, 7),
                tl,
                pk.reshape(n, -1, 3),
                ctx.table_top,
                cfg.sim.arm_clearance,
                obj_groups=self._object_groups(),
            )
            bad = torch.zeros(n, dtype=torch.bool)
            for v in rep.values():
                bad |= v
            bad = bad.reshape(len(sel), Pc).any(-1)
            st["rejected_arm_collision"] += int(bad.sum())
            ok[sel] = ~bad
        return ok, paths, q_all, s_target

    def _keepout_points(self) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """The rigid point sets of the keep-out test (every third surface sample of each
        object, the poking hand's hardware samples) and their 1.5 cm groups (built once)."""
        if not hasattr(self, "_ko_pts"):
            ctx = self._ctx
            pts = {
                "poker": ctx.poker_pts[::3],
                "tool": ctx.tool_pts[::3],
                "poker_hw": ctx.keepout_samples["poker"].to(torch.float64),
            }
            self._ko_pts = (pts, {k: point_groups(v, 0.015) for k, v in pts.items()})
        return self._ko_pts

    def _object_groups(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The 2 cm groups of the tool's and the poker's surface samples (built once)."""
        if not hasattr(self, "_obj_groups"):
            ctx = self._ctx
            self._obj_groups = (point_groups(ctx.tool_pts), point_groups(ctx.poker_pts))
        return self._obj_groups

    def _draw_candidates(self, g, K: int) -> TouchCandidates:
        cfg = self.config
        self._g_arm_ik = g
        chosen: list[dict[str, Any]] = []
        n = 0
        for _ in range(cfg.max_rounds):
            prop_all = self._propose(g, cfg.proposal_batch)
            # the checks run on chunks in draw order, until K pokes passed
            ch = cfg.check_chunk
            for start in range(0, cfg.proposal_batch, ch):
                prop = _take(prop_all, torch.arange(start, min(start + ch, cfg.proposal_batch)))
                ok, paths, q, s_t = self._realise(prop)
                idx = torch.nonzero(ok)[:, 0][: K - n]
                if len(idx):
                    chosen.append(self._pack(prop, idx, paths, q, s_t))
                    n += len(idx)
                if n >= K:
                    break
            if n >= K:
                break
        if n < K:
            raise SimulationError(
                f"only {n} of n_candidates = {K} pokes are realisable after {cfg.max_rounds} "
                f"rounds of {cfg.proposal_batch} proposals; rejections: {dict(self.stats)}"
            )
        return self._cat(chosen)

    def _pack(self, prop, idx, paths, q, s_t) -> TouchCandidates:
        cfg = self.config
        m = len(idx)
        return TouchCandidates(
            part=tuple(prop["part"][i] for i in idx.tolist()),
            shaft_offset=prop["offset"][idx],
            target_ee=prop["target"][idx],
            direction_ee=prop["d"][idx],
            axis_ee=prop["axis"][idx],
            aim_poker=prop["aim"][idx],
            T_world_ee_path=paths[idx],
            q_path=q[idx],
            s_target=s_t[idx],
            standoff=torch.full((m,), cfg.standoff, dtype=torch.float64),
            travel=prop["travel"][idx],
            T_world_ee_tool=self.T_world_ee_tool,
            q_tool=self.q_tool,
        )

    @staticmethod
    def _cat(parts: list[TouchCandidates]) -> TouchCandidates:
        kw = {k: torch.cat([getattr(p, k) for p in parts]) for k in TouchCandidates._BATCHED}
        part = tuple(x for p in parts for x in p.part)
        return replace(parts[0], part=part, **kw)

    def _standard_poke(self) -> TouchCandidates:
        """The standard first poke: the poker's tip onto the nominal tool's face that looks
        along +z_E (towards the poking arm), on its centre line y_E = 0, approaching against
        +z_E in the common hand plane (the poker's E y = -y_E of the tool), with the stroke's
        ``first_travel``. The face's points outside the finger column are tried nearest the
        grasp (|x_E|) first and, for each, tilts in the hand plane of 0, +-10, ..., +-60 deg;
        the first realisable one is kept. No randomness: it depends on the nominal grasp and
        the tool hand only."""
        cfg, ctx = self.config, self._ctx
        T_nom = self.tool.T_ee_obj_nominal.to(torch.float64)
        allowed = reachable_contact_points(
            self.tool, T_nom, ctx.width["tool"], cfg.sim.finger_clearance
        )
        p = geo.transform_points(T_nom, ctx.tool_pts[allowed])
        nrm = geo.transform_vectors(T_nom, ctx.tool_nrm[allowed])
        face = nrm[:, 2] >= math.cos(math.radians(20.0))
        if not bool(face.any()):
            raise SimulationError("the nominal tool has no face looking along +z_E to poke")
        cand = torch.nonzero(face)[:, 0]
        # points near the face's centre line y_E = 0, nearest the grasp first
        line = cand[p[cand, 1].abs() <= p[cand, 1].abs().min() + 1.5e-3]
        line = line[p[line, 0].abs().argsort(stable=True)]
        # the tip (its radius at the apex region) with the keep-out margin clear of the fingers
        r_tip = float(shaft_radius(self._frame, torch.tensor([0.004], dtype=torch.float64))[0])
        line = line[p[line, 0].abs() >= FINGER_HALF_X + cfg.keepout_margin + r_tip]
        degs = [0.0] + [s * a for a in range(10, 70, 10) for s in (1.0, -1.0)]
        th = torch.tensor([math.radians(a) for a in degs], dtype=torch.float64)
        B = len(th)
        d = torch.stack((torch.sin(th), torch.zeros_like(th), -torch.cos(th)), -1)
        a_po = self._axis_po.expand(B, 3)
        y_po = _perp(self._axis_po, self._y_po).expand(B, 3)
        y_te = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64).expand(B, 3)
        R = _align(y_po, a_po, y_te, d)
        for j in line.tolist():
            prop = {
                "part": ["tip"] * B,
                "offset": torch.zeros(B, dtype=torch.float64),
                "target": p[j].expand(B, 3),
                "d": d,
                "axis": d,
                "R": R,
                "aim": self._apex.expand(B, 3),
                "travel": torch.full((B,), cfg.first_travel, dtype=torch.float64),
            }
            ok, paths, q, s_t = self._realise(prop)
            if bool(ok.any()):
                i = torch.nonzero(ok)[:1, 0]
                return self._pack(prop, i, paths, q, s_t)[0]
        raise SimulationError(
            f"the standard first poke is not realisable at this tool hand pose: {self.stats}"
        )

    # -- the hidden truth ----------------------------------------------------------------
    def _draw_truth(self, g) -> RigTruth:
        ctx, cfg = self._ctx, self.config.sim
        out = {}
        for k, spread, cal in (
            ("tool", cfg.tool_spread, cfg.tool_calibration),
            ("poker", cfg.poker_spread, cfg.poker_calibration),
        ):
            obj = self.tool if k == "tool" else self.poker
            out[k] = sample_in_hand_pose(
                obj,
                g,
                spread,
                ctx.width[k],
                ctx.pads[k],
                ctx.keepout[k] if ctx.fingers[k] else None,
                cal,
                cfg.grasp_tol,
                cfg.max_finger_penetration,
                cfg.pose_batch,
                cfg.max_pose_batches,
                k,
            )
        return RigTruth(
            {k: v.T_ee_obj for k, v in out.items()},
            {k: v.xzt for k, v in out.items()},
            {k: v.T_cal for k, v in out.items()},
        )

    # -- touching ------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.candidates)

    def restart(self) -> TouchRig:
        """Restart the touch stream: the next touches draw the same forces and noise as a fresh
        rig's (to compare policies on the same rig and first touch). Returns the rig."""
        self.n_touches = 0
        return self

    def touch(self, i: Any = None) -> ContactEvent:
        """Execute candidate ``i`` with the hidden grasps: an index into ``rig.candidates``,
        ``None`` (the standard first poke), or any single :class:`TouchCandidates` element (e.g.
        a planned one, :func:`scope_torch.plan_touches`; ``info["candidate"]`` is then None).

        Returns a ContactEvent: ``miss`` (measured: the contact-force test failed on an
        arm), both arms' calibrated wrenches, ``poker.path`` (the hand poses from the
        stroke's start to where it stopped) and ``poker.T_world_ee`` (the stop), and this
        touch's truth (see docs/sim.md). Each call draws fresh force and noise from the touch
        stream ``(truth_seed, n_touches)``.
        """
        if i is None:
            cand, index = self.first, None
        elif isinstance(i, TouchCandidates):
            if i.batched:
                raise TypeError(
                    "touch takes one candidate (an element of a TouchCandidates, e.g. cands[j]), "
                    f"got a batch of {len(i)}"
                )
            if not torch.allclose(
                i.T_world_ee_tool.to(self.T_world_ee_tool), self.T_world_ee_tool, atol=1e-9
            ):
                raise ValueError(
                    "touch: the candidate was planned for another holding-hand pose "
                    "(candidate.T_world_ee_tool differs from the rig's)"
                )
            cand, index = i, None
        else:
            cand = self.candidates[i]  # checks the index
            index = int(i)
        g = _stream(self.truth_seed, 2, self.n_touches)
        with single_thread():
            ev = self._execute(cand, g)
        ev.info.update({"candidate": index, "touch": self.n_touches, "part": cand.part})
        self.n_touches += 1
        return ev

    def _execute(self, cand: TouchCandidates, g: torch.Generator) -> ContactEvent:
        cfg, ctx = self.config, self._ctx
        sc_cfg = cfg.sim
        arms = ctx.arms
        T_pe_po = self.truth.T_ee_obj["poker"]
        T_te_to = self.truth.T_ee_obj["tool"]
        T_w_te = self.T_world_ee_tool
        path = cand.T_world_ee_path
        sc = stroke_contact(
            self.poker, self.tool, path[None], T_pe_po, T_w_te, T_te_to, substeps=cfg.substeps
        )
        hit = bool(sc.hit[0])
        s_stop = sc.s[0]
        # joints at the stop, from the commanded joints nearest to it
        P = path.shape[0]
        order = (torch.arange(P, dtype=torch.float64) - s_stop).abs().argsort()
        q, ok = solve_ik(arms["poker"], sc.T_world_ee_stop, cand.q_path[order][None])
        if not bool(ok[0]):
            raise SimulationError("inverse kinematics failed at the stroke's stop pose")
        q_p = q[0]
        T_w_pe = arms["poker"].T_world_base @ arms["poker"].robot.forward_kinematics(q_p)
        rec = interpolate_path(
            path, torch.linspace(0.0, 1.0, cfg.record_poses, dtype=torch.float64) * s_stop
        )
        rec[-1] = T_w_pe
        c_w, n_w = sc.contact_point[0], sc.normal[0]
        d_w = geo.transform_vectors(T_w_te, cand.direction_ee[None])[0]
        if hit:
            mag = uniform(g, (), *sc_cfg.force_range)
            f_w = mag * push_direction(d_w, n_w, sc_cfg.mu)
        else:
            f_w = torch.zeros(3, dtype=torch.float64)
        m_tool, m_poker, f_w, remeasured = measure_touch(
            ctx, (self.q_tool, T_w_te), (q_p, T_w_pe), c_w, f_w, g, bool(hit), "the touch"
        )
        detected = _detected(m_tool, sc_cfg.min_force_sigma) and _detected(
            m_poker, sc_cfg.min_force_sigma
        )
        m_poker.path = rec
        truth = GroundTruth(
            {"poker": T_pe_po.clone(), "tool": T_te_to.clone()}, c_w.clone(), f_w.clone()
        )
        # where on the poker the contact is, and whether the true poker met the holding hand's
        # hardware on its way (not modelled: recorded for evaluation)
        pk_pts = self.poker.surface_points.to(torch.float64)
        near = (pk_pts - sc.contact_poker[0]).norm(dim=-1).argmin()
        pk_w = geo.transform_points(rec @ T_pe_po, ctx.poker_pts)
        hw = ctx.keepout["tool"].inside(geo.transform_points(geo.invert(T_w_te), pk_w))
        info = {
            "sampler": "touch_rig",
            "seed": self.seed,
            "truth_seed": self.truth_seed,
            "miss": not hit,
            "min_distance_m": float(sc.distance[0]),
            "s_stop": float(s_stop),
            "s_target": float(cand.s_target),
            "contact_at_start": bool(hit and float(s_stop) == 0.0),
            "force_N": float(f_w.norm()),
            "remeasured": remeasured,
            "contact_normal": n_w.tolist(),
            "contact_point_tool": sc.contact_tool[0].tolist(),
            "contact_point_poker": sc.contact_poker[0].tolist(),
            "poker_contact_in_region": bool(self.poker.contact_region[near]),
            "gripper_overlap": bool(hw.any()),
        }
        return ContactEvent(m_poker, m_tool, truth, info, miss=not detected)


def build_touch_rigs(
    seeds: Any,
    tool: Any = "wrench",
    poker: Any = "poker",
    *,
    quiet: bool = False,
    desc: str = "building touch rigs",
    **kwargs: Any,
) -> list[TouchRig]:
    """``[TouchRig(tool, poker, seed=s, **kwargs) for s in seeds]``, reporting progress on
    stderr (:func:`scope_torch.progress.progress`: a bar on a terminal, plain lines elsewhere;
    nothing with ``quiet``). ``kwargs`` go to every rig (``truth_seed`` is refused: one value
    for every rig would give them all the same hidden grasps)."""
    from ..progress import progress

    if "truth_seed" in kwargs:
        raise TypeError(
            "build_touch_rigs: truth_seed would be shared by every rig; build them one by one"
        )
    seeds = [int(s) for s in seeds]
    return [
        TouchRig(tool=tool, poker=poker, seed=s, **kwargs)
        for s in progress(seeds, desc=desc, quiet=quiet)
    ]

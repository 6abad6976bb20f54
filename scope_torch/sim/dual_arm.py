"""The SCOPE dual-arm rig: a poking arm touches a tool held (with an unknown grasp) by the other.

Per event (see docs/sim.md for the full story):

1. true in-hand poses of both objects, rejection-sampled in the hand plane within the paper's
   uncertainty (tool: +-3 cm, +-45 deg; poker: +-1 cm, +-3 deg, plus a ~1 mm / 0.3 deg SE(3)
   calibration error out of the hand-plane model), subject to grasp validity, no finger
   penetration and no overlap with the gripper;
2. the tool hand's world pose near the rig's meeting point (a facing orientation, randomly
   rolled about the approach axis and tilted);
3. a batch of contact candidates: a point of the tool's surface outside the fingers' region, a
   point of the poker's tip whose normal is within ``max_tilt`` of the poker axis, turned so the
   two outward normals are opposite, with a random roll about the normal; the poker's hand pose
   follows, ``T_world_ee_poker = T_world_obj_poker @ inv(T_ee_obj_poker)``; candidates are kept
   when the objects do not overlap elsewhere, neither object enters the other's gripper, the
   poker hand approaches from its own side, both hands are reached by IK within the joint
   limits, and the arms collide neither with each other nor with the table;
4. a push inside the friction cone (mu_sim 0.3 < the estimator's 0.4), 2-8 N; equal and opposite
   forces at the contact carried to each hand frame, joint torques ``tau = J^T w``;
5. sensor time series (ATI on the poking arm, Franka joint torques -> wrench on the holding arm)
   and the paper's Sigma_m calibration on the steady window.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

from .. import geometry as geo
from ..events import ContactEvent, GroundTruth, stack_events
from . import noise as nz
from ._common import (
    SimulationError,
    event_generator,
    make_config,
    random_rotation_small,
    rot_z,
    single_thread,
    solve_ik,
    uniform,
)
from .approach import ContactPlan, check_batch, first_clear, run_plans, summarize_stats
from .collision import collision_report
from .measure import RigContext, jsonable, measure_touch
from .placement import (
    draw_stratified,
    friction_cone_force,
    normal_strata,
    overlap,
    place_poker,
    reachable_contact_points,
    sample_in_hand_pose,
)

__all__ = ["DualArmConfig", "sample_dual_arm_event", "sample_dual_arm_events"]


@dataclass(frozen=True)
class DualArmConfig:
    """Options of the dual-arm sampler (SI units, angles in radians).

    In-hand poses:
        tool_spread, poker_spread: half-widths [x, z, theta] of the uniform hand-plane box the
            true poses are drawn from (paper: tool 3 cm / 45 deg, poker 1 cm; a few degrees).
        poker_calibration, tool_calibration: (translation std m, rotation std rad) of an extra
            SE(3) error ``T_cal`` (per axis, Gaussian): ``T_ee_obj = T_cal se2(xzt) T_nominal``.
            It is outside the estimator's SE(2) model, like the paper's calibration error.
        grasp_tol: pad centre to surface distance of a valid grasp (paper: 1 mm).
        max_finger_penetration: deepest pad point inside the object (m).
        pose_batch, max_pose_batches: rejection sampling batch size and number of batches.
    Contact:
        mu: friction coefficient of the simulated push (below the estimator's 0.4).
        force_range: contact force magnitude range (N).
        max_tilt: largest angle between the poker's axis and its contact normal.
        max_penetration: deepest point of either object inside the other (m, SDF).
        finger_clearance: tool contacts stay this far outside the finger column (m).
        contact_sampling: how tool contact candidates are drawn: "normal" (default: one of
            the six groups of surface points by dominant normal direction in the object frame,
            then a point of it, so small features such as the wrench's jaw and the end faces
            are not drowned by the large faces) or "area" (uniform over the surface samples).
        contact_batch: contact candidates drawn per try.
    Hands and arms:
        hand_jitter: half-width of the uniform box around the meeting point for the tool hand (m).
        hand_roll: roll of the tool hand about its approach axis, uniform in +-hand_roll.
        hand_tilt: extra tilt of the tool hand, uniform axis, angle uniform in [0, hand_tilt].
        approach_cone: the poking hand's approach axis must be within this angle of the
            direction from its shoulder to the hand.
        ik_per_try: geometric survivors per try sent to IK; ik_starts: IK starts per target.
        arm_clearance: clearance between the two arms (m).
        max_tries: tries per event (each: one tool hand pose and contact_batch contacts).
    Signals:
        window: :class:`~scope_torch.sim.noise.WindowConfig` (its fields ``n_steady``,
            ``n_ramp``, ``n_contact``, ``rate_hz``, ``reduce`` are accepted as options too).
        cov: "diag" (the paper: per-axis variances in E) or "full" (the exact 6x6 covariance of
            the white noise in E: the sensor-frame variances carried through the wrench
            adjoint for the ATI, the full steady-window sample covariance for the Franka).
        rig: path of a rig JSON (None: robots/rig.json).
        min_force_sigma: a touch is recorded only when both arms detect it: the measured force's
            whitened norm ``|Sigma_m^-1/2 f|`` is at least this on each arm (the test behind
            CPFGrasp's NoContactError, same default). A touch that an arm's noise hides is
            repeated pushing 1.5x harder (same contact point and force direction, so still in
            the friction cone; fresh noise), up to ``max_remeasure`` times, as an operator
            repeats a touch the robot did not register; ``info["remeasured"]`` counts the
            repeats. Events detected at the first touch are unaffected.
    """

    tool_spread: tuple[float, float, float] = (0.03, 0.03, math.radians(45.0))
    poker_spread: tuple[float, float, float] = (0.01, 0.01, math.radians(3.0))
    poker_calibration: tuple[float, float] = (0.0006, math.radians(0.3))
    tool_calibration: tuple[float, float] = (0.0, 0.0)
    grasp_tol: float = 1e-3
    max_finger_penetration: float = 2e-4
    pose_batch: int = 256
    max_pose_batches: int = 40
    mu: float = 0.3
    force_range: tuple[float, float] = (2.0, 8.0)
    max_tilt: float = math.radians(60.0)
    max_penetration: float = 5e-4
    finger_clearance: float = 0.003
    contact_sampling: str = "normal"
    contact_batch: int = 64
    hand_jitter: float = 0.03
    hand_roll: float = math.radians(90.0)
    hand_tilt: float = math.radians(20.0)
    approach_cone: float = math.radians(80.0)
    ik_per_try: int = 4
    ik_starts: int = 4
    arm_clearance: float = 0.005
    max_tries: int = 20
    window: nz.WindowConfig = field(default_factory=nz.WindowConfig)
    cov: str = "diag"
    rig: str | None = None
    min_force_sigma: float = 3.0
    max_remeasure: int = 10

    def __post_init__(self) -> None:
        for name in ("tool_spread", "poker_spread"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 3 or any(x < 0 or not math.isfinite(x) for x in v):
                raise ValueError(f"{name} must be three non-negative numbers [x, z, theta]")
            object.__setattr__(self, name, v)
        lo, hi = (float(x) for x in self.force_range)
        if not 0 < lo <= hi:
            raise ValueError(f"force_range must satisfy 0 < low <= high, got {self.force_range}")
        if not 0 <= self.mu:
            raise ValueError("mu must be >= 0")
        if not 0 < self.max_tilt <= math.pi:
            raise ValueError("max_tilt must be in (0, pi]")
        if not 0 < self.approach_cone <= math.pi:
            raise ValueError("approach_cone must be in (0, pi]")
        if self.max_penetration < 0 or self.max_finger_penetration < 0:
            raise ValueError("penetration tolerances must be >= 0")
        for name in (
            "max_tries",
            "contact_batch",
            "ik_per_try",
            "ik_starts",
            "pose_batch",
            "max_pose_batches",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.cov not in ("diag", "full"):
            raise ValueError(f"cov must be 'diag' or 'full', got {self.cov!r}")
        if self.contact_sampling not in ("normal", "area"):
            raise ValueError("contact_sampling must be 'normal' or 'area'")
        if not self.min_force_sigma >= 0 or int(self.max_remeasure) < 0:
            raise ValueError("min_force_sigma and max_remeasure must be >= 0")


# ---------------------------------------------------------------------------------------------
# one event's plan
# ---------------------------------------------------------------------------------------------
class _Plan(ContactPlan):
    def __init__(self, ctx: RigContext, seed: int, index: int):
        super().__init__(ctx, seed, index)
        cfg = ctx.cfg
        self.tool_pose = sample_in_hand_pose(
            ctx.tool,
            self.gen,
            cfg.tool_spread,
            ctx.width["tool"],
            ctx.pads["tool"],
            ctx.keepout["tool"] if ctx.fingers["tool"] else None,
            cfg.tool_calibration,
            cfg.grasp_tol,
            cfg.max_finger_penetration,
            cfg.pose_batch,
            cfg.max_pose_batches,
            "tool",
        )
        self.poker_pose = sample_in_hand_pose(
            ctx.poker,
            self.gen,
            cfg.poker_spread,
            ctx.width["poker"],
            ctx.pads["poker"],
            ctx.keepout["poker"] if ctx.fingers["poker"] else None,
            cfg.poker_calibration,
            cfg.grasp_tol,
            cfg.max_finger_penetration,
            cfg.pose_batch,
            cfg.max_pose_batches,
            "poker",
        )
        self.allowed = reachable_contact_points(
            ctx.tool, self.tool_pose.T_ee_obj, ctx.width["tool"], cfg.finger_clearance
        )
        if len(self.allowed) == 0:
            raise SimulationError(
                f"no surface point of the tool {ctx.tool.name!r} lies outside the fingers' "
                "region at the sampled grasp"
            )
        self.strata = normal_strata(ctx.tool_nrm, self.allowed)

    def propose(self) -> dict[str, torch.Tensor] | None:
        """One try: a tool hand pose and a batch of contacts; the geometric survivors."""
        ctx, cfg, g = self.ctx, self.ctx.cfg, self.gen
        self.tries += 1
        K = cfg.contact_batch
        # tool hand pose near the meeting point
        p = ctx.p_tool_nominal + uniform(g, (3,), -cfg.hand_jitter, cfg.hand_jitter)
        roll = uniform(g, (), -cfg.hand_roll, cfg.hand_roll)
        R = ctx.R_tool_nominal @ rot_z(roll) @ random_rotation_small(g, (), cfg.hand_tilt)
        T_w_te = geo.make_transform(R, p)
        T_w_to = T_w_te @ self.tool_pose.T_ee_obj
        T_pe_po = self.poker_pose.T_ee_obj
        # contact candidates
        if cfg.contact_sampling == "area":
            it = self.allowed[torch.randint(len(self.allowed), (K,), generator=g)]
        else:
            it = draw_stratified(g, self.strata, K)
        ip = ctx.tip_idx[torch.randint(len(ctx.tip_idx), (K,), generator=g)]
        psi = uniform(g, (K,), 0.0, 2 * math.pi)
        c_w = geo.transform_points(T_w_to, ctx.tool_pts[it])
        n_w = geo.transform_vectors(T_w_to, ctx.tool_nrm[it])
        T_w_po = place_poker(c_w, n_w, ctx.poker_pts[ip], ctx.poker_nrm[ip], psi)
        T_w_pe = T_w_po @ geo.invert(T_pe_po)
        force = friction_cone_force(g, n_w, cfg.mu, cfg.force_range)
        idx = self.first_passing(K, lambda sel: self._check(sel, T_w_te, T_w_to, T_w_po, T_w_pe))
        if len(idx) == 0:
            return None
        return {
            "T_w_te": T_w_te,
            "T_w_pe": T_w_pe[idx],
            "it": it[idx],
            "ip": ip[idx],
            "force": force[idx],
            "c_w": c_w[idx],
            "n_w": n_w[idx],
        }

    def _check(self, sel, T_w_te, T_w_to, T_w_po, T_w_pe) -> torch.Tensor:
        """The candidates among ``sel`` that pass the geometric checks (in order)."""
        ctx, cfg = self.ctx, self.ctx.cfg
        # 1. the poking hand approaches from its own side
        z_p = T_w_pe[sel, :3, 2]
        u = T_w_pe[sel, :3, 3] - ctx.shoulder["poker"]
        u = u / u.norm(dim=-1, keepdim=True)
        ok = (z_p * u).sum(-1) >= math.cos(cfg.approach_cone)
        self.stats["rejected_approach"] += int((~ok).sum())
        sel = sel[ok]
        if not len(sel):
            return sel
        # 2. no overlap of the objects away from the contact (both ways, SDF)
        pk_w = geo.transform_points(T_w_po[sel], ctx.poker_pts)  # (S, Np, 3)
        tl_w = geo.transform_points(T_w_to, ctx.tool_pts).expand(len(sel), -1, -1)
        pen = torch.maximum(overlap(ctx.tool, T_w_to, pk_w), overlap(ctx.poker, T_w_po[sel], tl_w))
        bad = pen > cfg.max_penetration
        self.stats["rejected_penetration"] += int(bad.sum())
        keep = ~bad
        sel, pk_w, tl_w = sel[keep], pk_w[keep], tl_w[keep]
        if not len(sel):
            return sel
        # 3. neither object (nor hand) inside the other's hand hardware
        T_te_w = geo.invert(T_w_te)
        T_pe_w = geo.invert(T_w_pe[sel])
        ko_t, ko_p = ctx.keepout["tool"], ctx.keepout["poker"]
        hit = ko_t.inside(geo.transform_points(T_te_w, pk_w), shrink=-1e-3).any(-1)
        hit |= ko_p.inside(geo.transform_points(T_pe_w, tl_w), shrink=-1e-3).any(-1)
        ks_p = geo.transform_points(T_w_pe[sel], ctx.keepout_samples["poker"])
        hit |= ko_t.inside(geo.transform_points(T_te_w, ks_p), -0.003).any(-1)
        ks_t = geo.transform_points(T_w_te, ctx.keepout_samples["tool"])
        hit |= ko_p.inside(geo.transform_points(T_pe_w, ks_t), -0.003).any(-1)
        self.stats["rejected_gripper"] += int(hit.sum())
        return sel[~hit]


def _solve_round(ctx: RigContext, plans: list[_Plan], props: list[dict]) -> None:
    """Batched IK and arm collision checks for the proposals of one round."""
    cfg = ctx.cfg
    arms = ctx.arms
    # tool arm: one target per plan
    T_t = torch.stack([p["T_w_te"] for p in props])
    starts_t = torch.stack([pl.ik_starts(arms["tool"], 1)[0] for pl in plans])
    q_t, ok_t = solve_ik(arms["tool"], T_t, starts_t)
    # poking arm: the candidates of the plans whose tool IK succeeded
    rows, T_p, st_p = [], [], []
    for i, (pl, pr) in enumerate(zip(plans, props, strict=True)):
        pl.stats["ik_tool_attempts"] += 1
        if not bool(ok_t[i]):
            pl.stats["ik_tool_failed"] += 1
            continue
        m = len(pr["T_w_pe"])
        rows += [(i, j) for j in range(m)]
        T_p.append(pr["T_w_pe"])
        st_p.append(pl.ik_starts(arms["poker"], m))
    if not rows:
        return
    q_p, ok_p = solve_ik(arms["poker"], torch.cat(T_p), torch.cat(st_p))
    for (i, _), ok in zip(rows, ok_p.tolist(), strict=True):
        plans[i].stats["ik_poker_attempts"] += 1
        plans[i].stats["ik_poker_failed"] += int(not ok)

    # whole-arm collisions for the IK survivors: each event's first survivor first, then its
    # next one where that collides, ...
    def report(sel: list[int]) -> dict[str, torch.Tensor]:
        ii = torch.tensor([rows[r][0] for r in sel])
        tool_pts, poker_pts = [], []
        for r in sel:
            i, j = rows[r]
            pl, pr = plans[i], props[i]
            T_w_te = arms["tool"].T_world_base @ arms["tool"].robot.forward_kinematics(q_t[i])
            tool_pts.append(geo.transform_points(T_w_te @ pl.tool_pose.T_ee_obj, ctx.tool_pts))
            T_w_pe = pr["T_w_pe"][j]
            poker_pts.append(geo.transform_points(T_w_pe @ pl.poker_pose.T_ee_obj, ctx.poker_pts))
        return collision_report(
            ctx.geometry["tool"],
            q_t[ii],
            ctx.geometry["poker"],
            q_p[torch.tensor(sel)],
            torch.stack(tool_pts),
            torch.stack(poker_pts),
            ctx.table_top,
            cfg.arm_clearance,
        )

    def done(r: int) -> tuple:
        i, j = rows[r]
        return props[i], j, q_t[i], q_p[r]

    first_clear(plans, rows, ok_p.tolist(), report, done)


def _build_event(ctx: RigContext, pl: _Plan) -> ContactEvent:
    prop, j, q_t, q_p = pl.done
    g = pl.gen
    arms = ctx.arms
    T_w_te = arms["tool"].T_world_base @ arms["tool"].robot.forward_kinematics(q_t)
    T_w_pe = arms["poker"].T_world_base @ arms["poker"].robot.forward_kinematics(q_p)
    T_te_to = pl.tool_pose.T_ee_obj
    T_pe_po = pl.poker_pose.T_ee_obj
    it, ip = int(prop["it"][j]), int(prop["ip"][j])
    c_w = geo.transform_points(T_w_te @ T_te_to, ctx.tool_pts[it][None])[0]
    f_w = prop["force"][j]
    m_tool, m_poker, f_w, remeasured = measure_touch(
        ctx, (q_t, T_w_te), (q_p, T_w_pe), c_w, f_w, g, True, f"event {pl.index}"
    )
    truth = GroundTruth({"poker": T_pe_po.clone(), "tool": T_te_to.clone()}, c_w, f_w.clone())
    st = pl.stats
    n_tool = geo.transform_vectors(T_w_te @ T_te_to, ctx.tool_nrm[it])
    n_pk = geo.transform_vectors(T_w_pe @ T_pe_po, ctx.poker_nrm[ip])
    axis = (T_w_pe @ T_pe_po)[:3, :3] @ ctx.poker.T_ee_obj_nominal[2, :3].to(torch.float64)
    info = {
        "sampler": "dual_arm",
        "index": pl.index,
        "tool_xzt": pl.tool_pose.xzt.tolist(),
        "poker_xzt": pl.poker_pose.xzt.tolist(),
        "tool_point_index": it,
        "poker_point_index": ip,
        "contact_point_tool": ctx.tool_pts[it].tolist(),
        "contact_point_poker": ctx.poker_pts[ip].tolist(),
        "force_N": float(f_w.norm()),
        "cone_angle_deg": math.degrees(
            math.acos(max(-1.0, min(1.0, float(-(f_w / f_w.norm()) @ n_tool))))
        ),
        "normal_mismatch_deg": math.degrees(
            math.acos(max(-1.0, min(1.0, float(-(n_tool @ n_pk)))))
        ),
        "poker_tilt_deg": math.degrees(math.acos(max(-1.0, min(1.0, float(-(axis @ n_tool)))))),
        "tries": pl.tries,
        "remeasured": remeasured,
        "grasp_acceptance": {
            "tool": pl.tool_pose.acceptance,
            "poker": pl.poker_pose.acceptance,
        },
        "stats": {
            **dict(st),
            "grasp_drawn_tool": pl.tool_pose.drawn,
            "grasp_accepted_tool": pl.tool_pose.accepted,
            "grasp_drawn_poker": pl.poker_pose.drawn,
            "grasp_accepted_poker": pl.poker_pose.accepted,
        },
    }
    return ContactEvent(m_poker, m_tool, truth, info)


# ---------------------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------------------
def _run(
    n: int, tool, poker, seed: int, noise, config, options, first: int = 0
) -> list[ContactEvent]:
    noise = check_batch(n, first, noise)
    cfg = make_config(DualArmConfig, config, dict(options))
    event_generator(seed, 0)  # validates the seed
    with single_thread():
        return _run_events(n, tool, poker, seed, noise, cfg, first)


def _run_events(n, tool, poker, seed, noise, cfg, first=0) -> list[ContactEvent]:
    ctx = RigContext(tool, poker, noise, cfg)
    plans = [_Plan(ctx, seed, first + i) for i in range(n)]
    hint = (
        ". Relax the options (approach_cone, max_tilt, max_penetration, hand_jitter) or raise "
        "max_tries."
    )
    run_plans(ctx, plans, _solve_round, "a contact", seed, hint)
    events = [_build_event(ctx, pl) for pl in plans]
    meta = {
        "tool": ctx.tool.name,
        "poker": ctx.poker.name,
        "seed": seed,
        "config": jsonable(asdict(cfg)),
        "noise": jsonable(asdict(noise)),
    }
    for e in events:
        e.info.update({k: v for k, v in meta.items()})
    return events


def sample_dual_arm_event(
    tool: Any = "wrench",
    poker: Any = "poker",
    seed: int = 0,
    noise: nz.SensorNoise | None = None,
    config: DualArmConfig | None = None,
    **options: Any,
) -> ContactEvent:
    """Sample one contact event on the simulated SCOPE rig (see the module docstring).

    Args:
        tool, poker: an object name (``scope_torch.objects.known_objects()``), a path to a
            watertight mesh (grasped by load_object's defaults) or a metadata JSON, or an
            ObjectModel.
        seed: non-negative integer; the same seed gives the same event (on one machine), and
            equals event 0 of :func:`sample_dual_arm_events` with that seed.
        noise: the sensor model (default :class:`SensorNoise`; ``SensorNoise.noiseless()`` for
            exact wrenches).
        config: a :class:`DualArmConfig`; ``options`` override its fields (and the
            WindowConfig fields ``n_steady``, ``n_ramp``, ``n_contact``, ``rate_hz``,
            ``reduce``).
    Returns:
        A ContactEvent (float64) with ground truth; ``info`` holds the draws and the sampler's
        acceptance statistics.
    Raises:
        ValueError: unknown object, non-watertight mesh, object too thick for the gripper, bad
            option values. TypeError: unknown option names.
        SimulationError: no valid grasp / contact / IK solution within the bounded tries.
    """
    return _run(1, tool, poker, seed, noise, config, options)[0]


def sample_dual_arm_events(
    n: int,
    seed: int = 0,
    tool: Any = "wrench",
    poker: Any = "poker",
    noise: nz.SensorNoise | None = None,
    config: DualArmConfig | None = None,
    first: int = 0,
    **options: Any,
) -> ContactEvent:
    """``n`` events as one batched ContactEvent (leading dimension n).

    Event i uses the random stream of ``(seed, first + i)``; IK is batched over the events
    (``first``: the events ``first .. first + n - 1`` of the stream, e.g. one chunk of a run
    split over machines; they equal those of ``sample_dual_arm_events(first + n, seed)``). The raw
    series are stacked as ``series[k]`` with a leading n dimension (``t``, ``steady``,
    ``contact`` are shared). ``info["events"]`` holds each event's own info and
    ``info["stats"]`` the totals (grasp acceptance, contact acceptance, IK success).
    """
    t0 = time.perf_counter()
    events = _run(n, tool, poker, seed, noise, config, options, first)
    return batch_events(events, time.perf_counter() - t0)


def batch_events(events: list[ContactEvent], seconds: float | None = None) -> ContactEvent:
    """Stack sampled events, keeping their series (stacked) and a merged info."""
    batch = stack_events(events)
    for arm in ("poker", "tool"):
        ms = [getattr(e, arm) for e in events]
        if all(m.series is not None for m in ms):
            keys = set(ms[0].series)
            series = {}
            for k in sorted(keys):
                vals = [m.series[k] for m in ms if k in m.series]
                if len(vals) != len(ms):
                    continue
                if k in ("t", "steady", "contact"):
                    series[k] = vals[0]
                else:
                    series[k] = torch.stack(vals)
            getattr(batch, arm).series = series
    infos = [e.info for e in events]
    shared = {
        k: v for k, v in infos[0].items() if k in ("tool", "poker", "seed", "config", "noise")
    }
    per = [{k: v for k, v in inf.items() if k not in shared} for inf in infos]
    batch.info = {
        **shared,
        "sampler": infos[0].get("sampler"),
        "n": len(events),
        "stats": summarize_stats(infos),
        "events": per,
    }
    if seconds is not None:
        batch.info["seconds"] = seconds
    return batch

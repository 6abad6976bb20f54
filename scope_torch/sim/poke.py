"""The CPFGrasp setup: one arm holds an object in a KNOWN grasp and presses it onto a poker that
stands on a table-mounted force-torque sensor.

Per event: the grasp is the object's nominal one (``T_ee_obj = T_ee_obj_nominal``); a contact
point on the object's surface outside the fingers' region, a poker tip point (normal within
``max_tilt`` of the poker's axis) and a roll about the contact normal are drawn; the poker is
fixed (upright, its apex at the station point), so the object's and then the hand's world pose
follow from the contact; candidates are kept when the objects do not overlap elsewhere, the
poker stays out of the gripper, the hand approaches from the arm's side, IK reaches the hand
within the joint limits and the arm touches neither the table nor the sensor station. The push
lies inside the friction cone (mu_sim 0.3 < CPFGrasp's 0.8), 2-8 N.

The measurement is the fixed ATI's reading (noise, bias and gain error in its own frame S)
carried into the hand frame E: ``w_E = -Ad(T_E_S) w_S`` (the sensor reads the load on the
poker; the object feels the opposite). Sigma_m: by default the exact covariance of that white
noise in E, ``Ad diag(var_S) Ad^T`` with ``var_S`` the per-axis variances fitted on the steady
window of the raw sensor signal (the sensor is 0.1-0.3 m from E, so the moment noise in E is
strongly correlated with the force noise); ``cov="diag"`` gives the paper's per-axis fit on
the E-frame signal instead.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import torch

from .. import geometry as geo
from ..events import ArmMeasurement, PokeEvent, PokeTruth, stack_poke_events
from . import noise as nz
from ._common import (
    SimulationError,
    event_generator,
    load_rig_cached,
    make_config,
    resolve_object,
    rig_arms,
    single_thread,
    solve_ik,
    uniform,
)
from .approach import ContactPlan, check_batch, first_clear, run_plans, summarize_stats
from .collision import ArmGeometry, single_arm_report
from .gripper import _KINDS, keepout_from_robot, points_in_primitives
from .measure import Reading, franka_measurement, ft_covariance, jsonable, series_common
from .placement import (
    draw_stratified,
    friction_cone_force,
    normal_strata,
    overlap,
    place_poker,
    reachable_contact_points,
    tip_points,
)

__all__ = ["PokeConfig", "sample_poke_event", "sample_poke_events"]

# the table-mounted sensor: ATI Gamma body and the poker's mounting plate (as on the poking
# arm, robots/panda_poker.urdf), on a post down to the table
_ATI_RADIUS, _ATI_LENGTH = 0.0377, 0.0333
_PLATE_RADIUS, _PLATE_LENGTH = 0.03, 0.01
_POST_RADIUS = 0.02
_E_ABOVE_SENSOR = 0.025  # poker E (disk centre) above the sensor's tool face


@dataclass(frozen=True)
class PokeConfig:
    """Options of the poke sampler (SI units, angles in radians).

    poker: the fixed poker's object (name, path or ObjectModel).
    station: world position of the upright poker's apex (None: the rig's meeting point).
    mu, force_range, max_tilt, max_penetration, finger_clearance, contact_sampling,
        contact_batch: as in :class:`~scope_torch.sim.DualArmConfig`.
    approach_cone: the hand's approach axis must be within this angle of the direction from
        the arm's shoulder to the hand.
    ik_per_try, ik_starts, max_tries, arm_clearance: as in DualArmConfig.
    window: :class:`~scope_torch.sim.noise.WindowConfig` (its fields are accepted as options).
    cov: "full" (default; the exact covariance of the sensor noise carried into E) or "diag"
        (the paper's per-axis fit on the E-frame signal).
    rig: path of a rig JSON (None: robots/rig.json); the poke setup uses its "tool" arm.
    """

    poker: Any = "poker"
    station: tuple[float, float, float] | None = None
    mu: float = 0.3
    force_range: tuple[float, float] = (2.0, 8.0)
    max_tilt: float = math.radians(60.0)
    max_penetration: float = 5e-4
    finger_clearance: float = 0.003
    contact_sampling: str = "normal"
    contact_batch: int = 64
    approach_cone: float = math.radians(80.0)
    ik_per_try: int = 4
    ik_starts: int = 4
    arm_clearance: float = 0.005
    max_tries: int = 30
    window: nz.WindowConfig = field(default_factory=nz.WindowConfig)
    cov: str = "full"
    rig: str | None = None

    def __post_init__(self) -> None:
        lo, hi = (float(x) for x in self.force_range)
        if not 0 < lo <= hi:
            raise ValueError(f"force_range must satisfy 0 < low <= high, got {self.force_range}")
        if not 0 <= self.mu:
            raise ValueError("mu must be >= 0")
        if not 0 < self.max_tilt <= math.pi or not 0 < self.approach_cone <= math.pi:
            raise ValueError("max_tilt and approach_cone must be in (0, pi]")
        if self.max_penetration < 0:
            raise ValueError("max_penetration must be >= 0")
        for name in ("max_tries", "contact_batch", "ik_per_try", "ik_starts"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.cov not in ("diag", "full"):
            raise ValueError(f"cov must be 'diag' or 'full', got {self.cov!r}")
        if self.contact_sampling not in ("normal", "area"):
            raise ValueError("contact_sampling must be 'normal' or 'area'")


def _cyl(T_world_frame: torch.Tensor, z0: float, z1: float, r: float):
    """A z-cylinder between heights z0 < z1 of a frame -> (T_world_prim, size)."""
    T = T_world_frame @ geo.make_transform(
        torch.eye(3, dtype=torch.float64),
        torch.tensor([0.0, 0.0, (z0 + z1) / 2], dtype=torch.float64),
    )
    return T, [r, (z1 - z0) / 2, 0.0]


class _PokeContext:
    def __init__(self, obj, noise: nz.SensorNoise, cfg: PokeConfig):
        self.cfg, self.noise = cfg, noise
        self.obj = resolve_object(obj, "object")
        self.poker = resolve_object(cfg.poker, "poker", check_width=False)
        self.rig = load_rig_cached(cfg.rig)
        self.arm = rig_arms(self.rig)["tool"]
        self.width = self.obj.grasp_width
        robot = self.arm.robot
        self.pads = robot.finger_pad_points(self.width).reshape(-1, 3).to(torch.float64)
        self.keepout = keepout_from_robot(robot, self.width, self.arm.q_home)
        self.geometry = ArmGeometry(self.arm, self.width)
        self.T_ee_obj = self.obj.T_ee_obj_nominal.to(torch.float64)
        self.allowed = reachable_contact_points(
            self.obj, self.T_ee_obj, self.width, cfg.finger_clearance
        )
        if len(self.allowed) == 0:
            raise SimulationError(f"no surface point of {self.obj.name!r} is outside the fingers")
        self.strata = normal_strata(self.obj.surface_normals.to(torch.float64), self.allowed)
        self.tip_idx, _ = tip_points(self.poker, cfg.max_tilt)
        if len(self.tip_idx) == 0:
            raise ValueError("the poker has no contact-region point within max_tilt of its axis")
        table = getattr(self.rig, "table", None)
        self.table_top = None if table is None else float(table.top_height)
        # the fixed, upright poker: its axis (E z at the nominal grasp) along world +z
        station = (
            self.rig.meeting_point.to(torch.float64)
            if cfg.station is None
            else torch.as_tensor(cfg.station, dtype=torch.float64)
        )
        T_pe_po = self.poker.T_ee_obj_nominal.to(torch.float64)
        pts_e = geo.transform_points(T_pe_po, self.poker.surface_points.to(torch.float64))
        apex = float(pts_e[:, 2].max())
        self.T_w_pe = geo.make_transform(
            torch.eye(3, dtype=torch.float64),
            station - torch.tensor([0.0, 0.0, apex], dtype=torch.float64),
        )
        self.T_w_po = self.T_w_pe @ T_pe_po
        self.T_w_s = self.T_w_pe @ geo.make_transform(
            torch.eye(3, dtype=torch.float64),
            torch.tensor([0.0, 0.0, -_E_ABOVE_SENSOR], dtype=torch.float64),
        )
        prims = [
            _cyl(self.T_w_s, -_ATI_LENGTH, 0.0, _ATI_RADIUS),
            _cyl(self.T_w_s, 0.0, _PLATE_LENGTH, _PLATE_RADIUS),
        ]
        s_z = float(self.T_w_s[2, 3]) - _ATI_LENGTH
        floor = self.table_top if self.table_top is not None else s_z - 0.3
        if s_z > floor:
            prims.append(_cyl(self.T_w_s, floor - s_z - _ATI_LENGTH, -_ATI_LENGTH, _POST_RADIUS))
        self.station_T = torch.stack([p[0] for p in prims])
        self.station_kind = torch.full((len(prims),), _KINDS["cylinder"], dtype=torch.long)
        self.station_size = torch.tensor([p[1] for p in prims], dtype=torch.float64)
        self.shoulder = (
            self.arm.T_world_base @ torch.tensor([0.0, 0.0, 0.333, 1.0], dtype=torch.float64)
        )[:3]
        self.obj_pts = self.obj.surface_points.to(torch.float64)
        self.obj_nrm = self.obj.surface_normals.to(torch.float64)
        self.poker_pts = self.poker.surface_points.to(torch.float64)
        self.poker_nrm = self.poker.surface_normals.to(torch.float64)
        self.poker_pts_w = geo.transform_points(self.T_w_po, self.poker_pts)


class _PokePlan(ContactPlan):
    def propose(self):
        ctx, cfg, g = self.ctx, self.ctx.cfg, self.gen
        self.tries += 1
        K = cfg.contact_batch
        if cfg.contact_sampling == "area":
            it = ctx.allowed[torch.randint(len(ctx.allowed), (K,), generator=g)]
        else:
            it = draw_stratified(g, ctx.strata, K)
        ip = ctx.tip_idx[torch.randint(len(ctx.tip_idx), (K,), generator=g)]
        psi = uniform(g, (K,), 0.0, 2 * math.pi)
        c_o, n_o = ctx.obj_pts[it], ctx.obj_nrm[it]
        T_obj_po = place_poker(c_o, n_o, ctx.poker_pts[ip], ctx.poker_nrm[ip], psi)
        T_w_obj = ctx.T_w_po @ geo.invert(T_obj_po)
        T_w_ee = T_w_obj @ geo.invert(ctx.T_ee_obj)
        n_w = (T_w_obj[:, :3, :3] @ n_o[..., None])[..., 0]
        force = friction_cone_force(g, n_w, cfg.mu, cfg.force_range)
        idx = self.first_passing(K, lambda sel: self._check(sel, T_w_obj, T_w_ee))
        if len(idx) == 0:
            return None
        return {"T_w_ee": T_w_ee[idx], "it": it[idx], "force": force[idx]}

    def _check(self, sel, T_w_obj, T_w_ee):
        ctx, cfg = self.ctx, self.ctx.cfg
        z = T_w_ee[sel, :3, 2]
        u = T_w_ee[sel, :3, 3] - ctx.shoulder
        u = u / u.norm(dim=-1, keepdim=True)
        ok = (z * u).sum(-1) >= math.cos(cfg.approach_cone)
        self.stats["rejected_approach"] += int((~ok).sum())
        sel = sel[ok]
        if not len(sel):
            return sel
        m = len(sel)
        obj_w = geo.transform_points(T_w_obj[sel], ctx.obj_pts)  # (m, N, 3)
        pk_w = ctx.poker_pts_w.expand(m, -1, -1)
        pen = torch.maximum(
            overlap(ctx.obj, T_w_obj[sel], pk_w), overlap(ctx.poker, ctx.T_w_po, obj_w)
        )
        bad = pen > cfg.max_penetration
        self.stats["rejected_penetration"] += int(bad.sum())
        sel, obj_w, pk_w = sel[~bad], obj_w[~bad], pk_w[~bad]
        if not len(sel):
            return sel
        T_ee_w = geo.invert(T_w_ee[sel])
        hit = ctx.keepout.inside(geo.transform_points(T_ee_w, pk_w), shrink=-1e-3).any(-1)
        inv_st = geo.invert(ctx.station_T)
        hit |= points_in_primitives(obj_w, inv_st, ctx.station_kind, ctx.station_size).any(-1)
        self.stats["rejected_gripper"] += int(hit.sum())
        return sel[~hit]


def _solve_round(ctx: _PokeContext, plans, props) -> None:
    rows, Ts, starts = [], [], []
    for i, (pl, pr) in enumerate(zip(plans, props, strict=True)):
        m = len(pr["T_w_ee"])
        rows += [(i, j) for j in range(m)]
        Ts.append(pr["T_w_ee"])
        starts.append(pl.ik_starts(ctx.arm, m))
    q, ok = solve_ik(ctx.arm, torch.cat(Ts), torch.cat(starts))
    for (i, _), good in zip(rows, ok.tolist(), strict=True):
        plans[i].stats["ik_tool_attempts"] += 1
        plans[i].stats["ik_tool_failed"] += int(not good)
    obstacles = (ctx.station_T, ctx.station_kind, ctx.station_size)

    def report(sel: list[int]) -> dict[str, torch.Tensor]:
        pts = []
        for r in sel:
            T_w_ee = ctx.arm.T_world_base @ ctx.arm.robot.forward_kinematics(q[r])
            pts.append(geo.transform_points(T_w_ee @ ctx.T_ee_obj, ctx.obj_pts))
        return single_arm_report(
            ctx.geometry,
            q[torch.tensor(sel)],
            torch.stack(pts),
            ctx.table_top,
            obstacles,
            ctx.cfg.arm_clearance,
        )

    def done(r: int) -> tuple:
        i, j = rows[r]
        return props[i], j, q[r]

    first_clear(plans, rows, ok.tolist(), report, done)


def _build(ctx: _PokeContext, pl: _PokePlan) -> PokeEvent:
    cfg, noise, win = ctx.cfg, ctx.noise, ctx.cfg.window
    prop, j, q = pl.done
    g = pl.gen
    arm = ctx.arm
    T_w_ee = arm.T_world_base @ arm.robot.forward_kinematics(q)
    T_w_obj = T_w_ee @ ctx.T_ee_obj
    it = int(prop["it"][j])
    c_o = ctx.obj_pts[it]
    c_w = geo.transform_points(T_w_obj, c_o[None])[0]
    f_w = prop["force"][j]
    zero = torch.zeros(3, dtype=torch.float64)
    T_w_c = geo.make_transform(torch.eye(3, dtype=torch.float64), c_w)
    w_obj_e = geo.transform_wrench(geo.invert(T_w_ee) @ T_w_c, torch.cat((f_w, zero)))
    w_s = geo.transform_wrench(geo.invert(ctx.T_w_s) @ T_w_c, torch.cat((-f_w, zero)))
    T_e_s = geo.invert(T_w_ee) @ ctx.T_w_s
    rd = Reading.draw(win, noise, g, cfg.cov)
    s_series = nz.simulate_ft(w_s, win, noise, g)  # sensor frame, load on the poker
    w_series = -geo.transform_wrench(T_e_s, s_series)  # load on the object, in E
    bias, _, Sigma = nz.calibrate(w_series, win, noise.floor_var)
    if rd.cov == "full":
        Sigma = ft_covariance(s_series, T_e_s, win, noise)
    sample_index = rd.sample_index
    wrench = nz.reduce_window(w_series, bias, win, sample_index)
    # the arm's own joint torques (Franka model), reported as tau_ext (its wrench is not used)
    tau_true = arm.robot.joint_torques_from_ee_wrench(q, w_obj_e)
    franka = franka_measurement(
        arm, q, T_w_ee, tau_true, replace(rd, cov="diag"), ctx.obj, ctx.width
    )
    series = {
        **series_common(win),
        "wrench": w_series,
        "wrench_sensor": s_series,
        "T_ee_sensor": T_e_s,
        "bias": bias,
        "tau": franka.series["tau"],
    }
    if sample_index is not None:
        series["sample_index"] = torch.tensor(sample_index)
    meas = ArmMeasurement(
        T_world_ee=T_w_ee,
        wrench=wrench,
        wrench_cov=Sigma,
        object=ctx.obj,
        gripper_width=float(ctx.width),
        q=q.clone(),
        tau_ext=franka.tau_ext,
        series=series,
    )
    truth = PokeTruth(c_w, c_o.clone(), f_w.clone(), ctx.T_ee_obj.clone())
    n_w = geo.transform_vectors(T_w_obj, ctx.obj_nrm[it])
    info = {
        "sampler": "poke",
        "index": pl.index,
        "object": ctx.obj.name,
        "poker": ctx.poker.name,
        "point_index": it,
        "force_N": float(f_w.norm()),
        "cone_angle_deg": math.degrees(
            math.acos(max(-1.0, min(1.0, float(-(f_w / f_w.norm()) @ n_w))))
        ),
        "tries": pl.tries,
        "stats": dict(pl.stats),
    }
    return PokeEvent(meas, truth, ctx.T_w_s.clone(), info)


def _run(n, obj, seed, noise, config, options, first=0) -> list[PokeEvent]:
    noise = check_batch(n, first, noise)
    cfg = make_config(PokeConfig, config, dict(options))
    event_generator(seed, 0)
    with single_thread():
        ctx = _PokeContext(obj, noise, cfg)
        plans = [_PokePlan(ctx, seed, first + i) for i in range(n)]
        run_plans(ctx, plans, _solve_round, f"a poke on {ctx.obj.name!r}", seed)
        events = [_build(ctx, pl) for pl in plans]
    meta = {
        "seed": seed,
        "config": jsonable(asdict(cfg) | {"poker": ctx.poker.name}),
        "noise": jsonable(asdict(noise)),
    }
    for e in events:
        e.info.update(meta)
    return events


def sample_poke_event(
    obj: Any = "hex_key",
    seed: int = 0,
    noise: nz.SensorNoise | None = None,
    config: PokeConfig | None = None,
    **options: Any,
) -> PokeEvent:
    """Sample one CPFGrasp event (see the module docstring).

    Args:
        obj: the held object (name, mesh / metadata path, or ObjectModel).
        seed: non-negative integer (event 0 of :func:`sample_poke_events` with this seed).
        noise: the sensor model (default :class:`SensorNoise`).
        config, options: :class:`PokeConfig` and overrides of its fields (and WindowConfig's).
    Returns:
        A :class:`~scope_torch.events.PokeEvent` (float64) with ground truth.
    Raises:
        ValueError / TypeError for bad inputs, SimulationError when no event can be placed
        within the bounded tries.
    """
    return _run(1, obj, seed, noise, config, options)[0]


def sample_poke_events(
    n: int,
    seed: int = 0,
    obj: Any = "hex_key",
    noise: nz.SensorNoise | None = None,
    config: PokeConfig | None = None,
    first: int = 0,
    **options: Any,
) -> PokeEvent:
    """``n`` poke events as one batched PokeEvent (series stacked, info merged): events
    ``first .. first + n - 1`` of stream ``seed`` (event i uses the stream of ``(seed, i)``)."""
    t0 = time.perf_counter()
    events = _run(n, obj, seed, noise, config, options, first)
    batch = stack_poke_events(events)
    ms = [e.measurement for e in events]
    series = {}
    for k in ms[0].series:
        series[k] = (
            ms[0].series[k]
            if k in ("t", "steady", "contact")
            else torch.stack([m.series[k] for m in ms])
        )
    batch.measurement.series = series
    infos = [e.info for e in events]
    shared = {k: infos[0][k] for k in ("seed", "config", "noise", "object", "poker")}
    batch.info = {
        **shared,
        "sampler": "poke",
        "n": n,
        "stats": summarize_stats(infos),
        "events": [{k: v for k, v in i.items() if k not in shared} for i in infos],
        "seconds": time.perf_counter() - t0,
    }
    return batch

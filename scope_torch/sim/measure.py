"""The simulated rig's sensors: what each arm measures of a touch, and the shared context of a
sampler call.

* :func:`measure_touch`: both arms' calibrated measurements of one contact force (the holding
  arm's Franka wrench estimate from noisy joint torques, the poking arm's ATI sensor), repeated
  harder while an arm's noise hides the touch (:func:`force_detected`, CPFGrasp's contact test);
* :func:`franka_measurement`, :func:`ati_measurement`: one arm's series, Sigma_m calibration and
  event wrench (:mod:`scope_torch.sim.noise`) for one :class:`Reading` of a touch (window,
  noise, random stream, covariance kind, sample index); :func:`wrench_map`,
  :func:`sensor_frame`, :func:`ft_covariance`, :func:`series_common`;
* :class:`RigContext`: the rig, arms, objects and their geometry shared by one sampler call;
* :func:`jsonable`: tensors in nested dicts and lists to lists (for ``info``).

Used by the dual-arm sampler (:mod:`.dual_arm`), the poke sampler (:mod:`.poke`) and the touch
rig (:mod:`.touch_rig`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from .. import geometry as geo
from ..events import ArmMeasurement
from . import noise as nz
from ._common import Arm, SimulationError, load_rig_cached, resolve_object, rig_arms
from .collision import ArmGeometry
from .gripper import keepout_from_robot
from .placement import tip_points

__all__ = [
    "Reading",
    "RigContext",
    "ati_measurement",
    "force_detected",
    "franka_measurement",
    "ft_covariance",
    "jsonable",
    "measure_touch",
    "sensor_frame",
    "series_common",
    "wrench_map",
]


def jsonable(x: Any) -> Any:
    """``x`` with every tensor in its nested dicts, lists and tuples turned into lists."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, torch.Tensor):
        return x.tolist()
    return x


class RigContext:
    """What one sampler call shares across its events: the rig and its arms, both objects, the
    grasp widths, finger pads, gripper keep-outs and collision geometry, the poker's tip points,
    the nominal tool hand pose, the sensor model ``noise`` and the sampler's ``cfg`` (a
    :class:`~scope_torch.sim.DualArmConfig`: ``rig``, ``max_tilt``, ``window``, ``cov``,
    ``min_force_sigma``, ``max_remeasure`` are read here). Built once per call by the dual-arm
    sampler and once per rig by the touch rig."""

    def __init__(self, tool, poker, noise: nz.SensorNoise, cfg: Any):
        self.cfg = cfg
        self.noise = noise
        self.tool = resolve_object(tool, "tool")
        self.poker = resolve_object(poker, "poker")
        self.rig = load_rig_cached(cfg.rig)
        self.arms: dict[str, Arm] = rig_arms(self.rig)
        self.width = {"tool": self.tool.grasp_width, "poker": self.poker.grasp_width}
        self.pads = {}
        self.keepout = {}
        self.geometry = {}
        self.fingers = {}
        for k in ("tool", "poker"):
            robot = self.arms[k].robot
            # a parallel gripper's pads and hardware bound the grasp; the poker is rigidly
            # mounted (its disk is the paper's stand-in for a grasp), so only the paper's
            # validity test applies to it
            self.fingers[k] = getattr(getattr(robot, "gripper", None), "kind", "") == "parallel"
            pads = None
            if self.fingers[k]:
                pads = robot.finger_pad_points(self.width[k]).reshape(-1, 3).to(torch.float64)
            self.pads[k] = pads
            self.keepout[k] = keepout_from_robot(robot, self.width[k], self.arms[k].q_home)
            self.geometry[k] = ArmGeometry(self.arms[k], self.width[k])
        self.keepout_samples = {k: self.keepout[k].surface_samples() for k in self.keepout}
        self.tip_idx, self.tip_tilt = tip_points(self.poker, cfg.max_tilt)
        if len(self.tip_idx) == 0:
            raise ValueError(
                f"the poker {self.poker.name!r} has no contact-region point whose normal is "
                f"within max_tilt = {math.degrees(cfg.max_tilt):.1f} deg of its axis"
            )
        self.meeting = self.rig.meeting_point.to(torch.float64)
        table = getattr(self.rig, "table", None)
        self.table_top = None if table is None else float(table.top_height)
        # nominal tool hand pose: the rig's home pose of the tool arm (facing the poking arm,
        # next to the meeting point)
        T_home = self.arms["tool"].T_world_base @ self.arms["tool"].robot.forward_kinematics(
            self.arms["tool"].q_home
        )
        self.R_tool_nominal = T_home[:3, :3]
        self.p_tool_nominal = T_home[:3, 3]
        self.shoulder = {
            k: (a.T_world_base @ torch.tensor([0.0, 0.0, 0.333, 1.0], dtype=torch.float64))[:3]
            for k, a in self.arms.items()
        }
        self.tool_pts = self.tool.surface_points.to(torch.float64)
        self.tool_nrm = self.tool.surface_normals.to(torch.float64)
        self.poker_pts = self.poker.surface_points.to(torch.float64)
        self.poker_nrm = self.poker.surface_normals.to(torch.float64)


def force_detected(m: ArmMeasurement, min_sigma: float) -> bool:
    """Whether the measured force stands out of the noise (CPFGrasp's contact test)."""
    var = torch.diagonal(m.wrench_cov, dim1=-2, dim2=-1)[..., :3]
    return bool((m.wrench[..., :3].square() / var).sum(-1).sqrt() >= min_sigma)


def measure_touch(
    ctx: RigContext,
    tool_arm: tuple[torch.Tensor, torch.Tensor],
    poker_arm: tuple[torch.Tensor, torch.Tensor],
    c_w: torch.Tensor,
    f_w: torch.Tensor,
    g: torch.Generator,
    repeat: bool = True,
    what: str = "the touch",
) -> tuple[ArmMeasurement, ArmMeasurement, torch.Tensor, int]:
    """Both arms' calibrated measurements of the force ``f_w`` (world, on the tool) that the
    poker applies at ``c_w``: ``(m_tool, m_poker, f_w, repeats)``. ``tool_arm``/``poker_arm``:
    ``(q, T_world_ee)``. With ``repeat``, a touch that an arm's noise hides (the contact test
    behind NoContactError, ``min_force_sigma``) is repeated pushing 1.5x harder with fresh noise,
    up to ``max_remeasure`` times (then SimulationError naming ``what``); the force finally
    applied is returned. Shared by the dual-arm sampler and the touch rig."""
    cfg, noise, win, arms = ctx.cfg, ctx.noise, ctx.cfg.window, ctx.arms
    (q_t, T_w_te), (q_p, T_w_pe) = tool_arm, poker_arm
    zero = torch.zeros(3, dtype=torch.float64)
    T_w_c = geo.make_transform(torch.eye(3, dtype=torch.float64), c_w)
    for remeasured in range(cfg.max_remeasure + 1):
        if remeasured:  # not detected: the touch is repeated, pushing 1.5x harder
            f_w = f_w * 1.5
        w_tool = geo.transform_wrench(geo.invert(T_w_te) @ T_w_c, torch.cat((f_w, zero)))
        w_poker = geo.transform_wrench(geo.invert(T_w_pe) @ T_w_c, torch.cat((-f_w, zero)))
        tau_tool = arms["tool"].robot.joint_torques_from_ee_wrench(q_t, w_tool)
        tau_poker = arms["poker"].robot.joint_torques_from_ee_wrench(q_p, w_poker)
        rd = Reading.draw(win, noise, g, cfg.cov)
        m_tool = franka_measurement(
            arms["tool"], q_t, T_w_te, tau_tool, rd, ctx.tool, ctx.width["tool"]
        )
        m_poker = ati_measurement(
            arms["poker"], q_p, T_w_pe, w_poker, tau_poker, rd, ctx.poker, ctx.width["poker"]
        )
        ok = force_detected(m_tool, cfg.min_force_sigma) and force_detected(
            m_poker, cfg.min_force_sigma
        )
        if ok or not repeat:
            return m_tool, m_poker, f_w, remeasured
    raise SimulationError(
        f"{what}: the contact stays within {cfg.min_force_sigma} sigma of the sensor noise "
        f"after {cfg.max_remeasure} harder repeats (last {float(f_w.norm()):.2f} N); raise "
        "force_range or lower min_force_sigma"
    )


# ---------------------------------------------------------------------------------------------
# sensors
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Reading:
    """How one touch is read, the same for every sensor that reads it: the window ``win``, the
    sensor model ``noise``, the touch's random stream ``gen``, the covariance ``cov`` ("diag":
    the paper's per-axis fit in E; "full": the exact covariance of the white noise in E) and
    the window sample a ``reduce="sample"`` window reads (``sample_index``, else None)."""

    win: nz.WindowConfig
    noise: nz.SensorNoise
    gen: torch.Generator
    cov: str
    sample_index: int | None

    @classmethod
    def draw(cls, win: nz.WindowConfig, noise: nz.SensorNoise, gen, cov: str) -> Reading:
        """The reading of a touch, its sample index drawn from ``gen`` where the window reduces
        to one sample."""
        sample_index = None
        if win.reduce == "sample":
            a, b = win.contact
            sample_index = int(torch.randint(a, b, (), generator=gen))
        return cls(win, noise, gen, cov, sample_index)


def series_common(win: nz.WindowConfig) -> dict[str, torch.Tensor]:
    """The series every arm's record shares: time axis ``t`` and the window's phases."""
    return {
        "t": torch.arange(win.length, dtype=torch.float64) / win.rate_hz,
        "steady": torch.tensor(win.steady),
        "contact": torch.tensor(win.contact),
    }


def ft_covariance(s_series, T_e_s, win: nz.WindowConfig, noise: nz.SensorNoise) -> torch.Tensor:
    """``(6, 6)`` the exact covariance in E of an F/T sensor's white noise: the per-axis
    variances fitted on the steady window of its raw series ``s_series`` (sensor frame S)
    carried through the wrench adjoint of ``T_e_s``, plus the floor."""
    _, var_s, _ = nz.calibrate(s_series, win, noise.floor_var)
    A = geo.wrench_adjoint(T_e_s)
    Sigma = A @ torch.diag(var_s) @ A.T + torch.diag(noise.floor_var)
    return 0.5 * (Sigma + Sigma.T)


def _measurement(w_series, bias, Sigma, tau_series, series, rd: Reading, T_w_ee, q, obj, width):
    """The :class:`ArmMeasurement` of one arm's simulated window: the wrench (``w_series``
    less ``bias``) and the external joint torques (``tau_series`` less their steady mean) as
    :func:`~scope_torch.sim.noise.reduce_window` reads them, ``series`` (the arm's own) after
    the time axis and the window's phases."""
    win, sample_index = rd.win, rd.sample_index
    wrench = nz.reduce_window(w_series, bias, win, sample_index)
    tau_bias = tau_series[win.steady[0] : win.steady[1]].mean(0)
    tau_ext = nz.reduce_window(tau_series, tau_bias, win, sample_index)
    series = {**series_common(win), **series}
    if sample_index is not None:
        series["sample_index"] = torch.tensor(sample_index)
    return ArmMeasurement(
        T_world_ee=T_w_ee,
        wrench=wrench,
        wrench_cov=Sigma,
        object=obj,
        gripper_width=float(width),
        q=q.clone(),
        tau_ext=tau_ext,
        series=series,
    )


def franka_measurement(arm: Arm, q, T_w_ee, tau_true, rd: Reading, obj, width) -> ArmMeasurement:
    """The holding arm: noisy external joint torques -> wrench estimate in E, calibrated."""
    win, noise = rd.win, rd.noise
    tau_series = nz.simulate_joint_torques(tau_true, win, noise, rd.gen)  # (T, 7)
    w_series = tau_series @ wrench_map(arm, q).T  # (T, 6)
    bias, var, Sigma = nz.calibrate(w_series, win, noise.floor_var)
    if rd.cov == "full":
        a, b = win.steady
        d = w_series[a:b] - bias
        Sigma = d.T @ d / (b - a - 1) + torch.diag(noise.floor_var)
        Sigma = 0.5 * (Sigma + Sigma.T)
    series = {"wrench": w_series, "tau": tau_series, "bias": bias}
    return _measurement(w_series, bias, Sigma, tau_series, series, rd, T_w_ee, q, obj, width)


def wrench_map(arm: Arm, q: torch.Tensor) -> torch.Tensor:
    """``(6, 7)`` the Franka-style estimate ``w_E = P tau_ext`` at ``q`` (the robot's damped
    pseudo-inverse of ``J_E^T``, linear in tau for a fixed q), built column by column."""
    eye = torch.eye(len(q), dtype=torch.float64)
    return arm.robot.ee_wrench_from_joint_torques(q.expand(len(q), -1), eye).T


def sensor_frame(arm: Arm, q) -> torch.Tensor:
    """``T_ee_sensor``: the F/T sensor's measurement frame in E (identity if the robot has no
    ``ft_sensor`` link)."""
    poses = arm.robot.link_poses(q)
    if "ft_sensor" not in poses:
        return torch.eye(4, dtype=torch.float64)
    return geo.invert(arm.robot.forward_kinematics(q)) @ poses["ft_sensor"]


def ati_measurement(
    arm: Arm, q, T_w_ee, w_true_ee, tau_true, rd: Reading, obj, width
) -> ArmMeasurement:
    """The poking arm: ATI wrench in its sensor frame, mapped to E, calibrated there."""
    win, noise = rd.win, rd.noise
    T_e_s = sensor_frame(arm, q)
    w_s = geo.transform_wrench(geo.invert(T_e_s), w_true_ee)
    s_series = nz.simulate_ft(w_s, win, noise, rd.gen)  # (T, 6) in the sensor frame
    w_series = geo.transform_wrench(T_e_s, s_series)
    bias, var, Sigma = nz.calibrate(w_series, win, noise.floor_var)
    if rd.cov == "full":
        Sigma = ft_covariance(s_series, T_e_s, win, noise)
    # the Franka's own joint torques of the poking arm (not used for its wrench)
    tau_series = nz.simulate_joint_torques(tau_true, win, noise, rd.gen)
    series = {
        "wrench": w_series,
        "wrench_sensor": s_series,
        "T_ee_sensor": T_e_s,
        "bias": bias,
        "tau": tau_series,
    }
    return _measurement(w_series, bias, Sigma, tau_series, series, rd, T_w_ee, q, obj, width)

"""Residual (generalised-momentum) observer of De Luca et al. (2005) and the recipe from
recorded joint data to an :class:`~scope_torch.events.ArmMeasurement`.

The contact simulator that feeds it (a PD-controlled arm pushed at a link) is
:mod:`scope_torch.sim.proprioception`.

The observer (the paper's Eq. 2, with the gravity term written out): with
``H qdd + C qd + g = tau + tau_ext`` the momentum ``p = H qd`` obeys
``pdot = tau + tau_ext + C^T qd - g`` (because ``Hdot = C + C^T``), and

    gamma(t) = K_I ( p(t) - p(0) - int_0^t (tau + C^T qd - g + gamma) ds )

gives ``gammadot = K_I (tau_ext - gamma)``: each joint's residual follows the external torque
through a first-order low-pass with time constant ``1 / K_I`` (no joint accelerations needed).

Discrete time (samples ``t_k``, ``k = 0..T-1``; ``gamma_0 = 0``): the known part
``beta = tau + C^T qd - g`` and the feedback ``gamma`` are integrated sample to sample,

- ``method="trapezoid"`` (default): ``beta`` and ``gamma`` by the trapezoid rule; the
  ``gamma_k`` on both sides is solved in closed form (``K_I`` is diagonal), so the scheme is
  implicit, unconditionally stable and its step response matches ``1 - exp(-K_I t)`` to
  O((K_I dt)^2);
- ``method="euler"``: left rectangles (``sum_{j<k} (beta_j + gamma_j) dt_j``), the textbook
  discrete observer (stable for ``K_I dt < 2``).

With ``torque_hold=True`` (default) the motor torque is integrated as a zero-order hold
(``tau_k`` acts on ``[t_k, t_k+1)``, as a 1 kHz torque loop applies it) whatever the method; set
it False for a sampled continuous torque signal (e.g. a link-side torque sensor at a high rate).

Everything is batched over leading dimensions of the series: ``q (..., T, n)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .robot.dynamics import RigidBodyDynamics

__all__ = [
    "ResidualObserver",
    "ResidualWindow",
    "arm_measurement_from_joint_data",
    "first_order_response",
    "measurement_from_joint_data",
    "window_residual",
]


def _tensor(x: Any, name: str, dtype: torch.dtype | None = None, device: Any = None):
    if isinstance(x, torch.Tensor):
        t = x if x.is_floating_point() else x.to(torch.float64)
    else:
        try:
            t = torch.as_tensor(np.asarray(x, dtype=np.float64))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be an array of numbers: {exc}") from None
    if dtype is not None:
        t = t.to(dtype=dtype, device=device)
    return t


def _first_bad(x: torch.Tensor, time_dim: int) -> int:
    bad = ~torch.isfinite(x)
    dims = [d for d in range(x.ndim) if d != time_dim % x.ndim]
    per_t = bad.any(dim=dims[-1]) if dims else bad
    for d in sorted(dims[:-1], reverse=True):
        per_t = per_t.any(dim=d)
    return int(torch.nonzero(per_t.reshape(-1))[0, 0])


class ResidualObserver:
    """Discrete residual observer ``gamma`` for a robot (see the module docstring).

    Args:
        robot: a :class:`~scope_torch.robot.Robot` (or a :class:`RigidBodyDynamics`).
        gain: ``K_I`` in 1/s, a positive scalar or one per joint ``(n,)``.
        method: ``"trapezoid"`` or ``"euler"``.
        torque_hold: integrate ``tau_motor`` as a zero-order hold (see module docstring).
        gripper_width: finger opening (m) locked in the dynamics model (default 0.08).
    """

    def __init__(
        self,
        robot: Any,
        gain: Any = 50.0,
        *,
        method: str = "trapezoid",
        torque_hold: bool = True,
        gripper_width: float | None = None,
    ) -> None:
        self.dynamics = (
            robot if isinstance(robot, RigidBodyDynamics) else robot.dynamics(gripper_width)
        )
        n = self.dynamics.n_joints
        K = _tensor(gain, "gain").reshape(-1)
        if K.numel() == 1:
            K = K.expand(n).clone()
        if K.shape != (n,) or not bool(torch.isfinite(K).all()) or bool((K <= 0).any()):
            raise ValueError(
                f"gain must be a positive scalar or ({n},) positive values, got {gain}"
            )
        self.gain = K
        if method not in ("trapezoid", "euler"):
            raise ValueError(f"method must be 'trapezoid' or 'euler', got {method!r}")
        self.method = method
        self.torque_hold = bool(torque_hold)

    # ---- input checks -----------------------------------------------------------------

    def _check(self, t: Any, q: Any, qd: Any, tau: Any) -> tuple[torch.Tensor, ...]:
        n = self.dynamics.n_joints
        q = _tensor(q, "q")
        qd = _tensor(qd, "qd", q.dtype, q.device)
        tau = _tensor(tau, "tau_motor", q.dtype, q.device)
        t = _tensor(t, "t", q.dtype, q.device)
        for name, x in (("q", q), ("qd", qd), ("tau_motor", tau)):
            if x.ndim < 2 or x.shape[-1] != n:
                raise ValueError(f"{name} must have shape (..., T, {n}); got {tuple(x.shape)}")
        if not (q.shape == qd.shape == tau.shape):
            raise ValueError(
                "q, qd and tau_motor must have the same shape (..., T, n); got "
                f"{tuple(q.shape)}, {tuple(qd.shape)}, {tuple(tau.shape)}"
            )
        T = q.shape[-2]
        if t.ndim < 1 or t.shape[-1] != T:
            raise ValueError(
                f"t must have shape (T,) or (..., T) with T = {T} samples (as q); "
                f"got {tuple(t.shape)}"
            )
        try:
            torch.broadcast_shapes(t.shape[:-1], q.shape[:-2])
        except RuntimeError:
            raise ValueError(
                f"batch shape of t {tuple(t.shape[:-1])} does not broadcast with "
                f"{tuple(q.shape[:-2])}"
            ) from None
        for name, x, td in (("t", t, -1), ("q", q, -2), ("qd", qd, -2), ("tau_motor", tau, -2)):
            if not bool(torch.isfinite(x).all()):
                raise ValueError(
                    f"{name} contains NaN or inf (first at sample {_first_bad(x, td)})"
                )
        if T > 1:
            dt = t.diff(dim=-1)
            if bool((dt <= 0).any()):
                k = int(torch.nonzero((dt <= 0).reshape(-1, T - 1).any(0))[0, 0]) + 1
                raise ValueError(
                    f"time stamps must be strictly increasing: t[{k}] <= t[{k - 1}] "
                    "(duplicated or out-of-order samples)"
                )
        return t, q, qd, tau

    # ---- run ----------------------------------------------------------------------------

    def run(self, t: Any, q: Any, qd: Any, tau_motor: Any) -> torch.Tensor:
        """Residuals ``gamma (..., T, n)`` for a recorded series.

        Args:
            t: time stamps (T,) or (..., T), seconds, strictly increasing.
            q, qd: joint positions (rad) and velocities (rad/s), (..., T, n).
            tau_motor: the joint torques applied by the actuators (N m), (..., T, n): the
                ``B tau`` of the equation of motion (Franka: the measured ``tau_J``).
        Returns:
            gamma (..., T, n), ``gamma[..., 0, :] = 0``; it estimates ``tau_ext`` (the joint
            torques of the external forces, ``J_c^T f``) through a first-order lag ``1/K_I``.
        """
        t, q, qd, tau = self._check(t, q, qd, tau_motor)
        H, C, g = self.dynamics.terms(q, qd)
        p = (H @ qd[..., None])[..., 0]
        model = (C.transpose(-1, -2) @ qd[..., None])[..., 0] - g  # C^T qd - g
        return self._integrate(t, p, tau, model)

    def run_terms(
        self, t: Any, p: torch.Tensor, tau: torch.Tensor, model: torch.Tensor
    ) -> torch.Tensor:
        """The observer recursion from precomputed ``p = H qd`` and ``C^T qd - g`` (..., T, n)."""
        return self._integrate(_tensor(t, "t", p.dtype, p.device), p, tau, model)

    def _integrate(
        self, t: torch.Tensor, p: torch.Tensor, tau: torch.Tensor, model: torch.Tensor
    ) -> torch.Tensor:
        T = p.shape[-2]
        K = self.gain.to(dtype=p.dtype, device=p.device)
        gamma = torch.zeros_like(p)
        if T == 1:
            return gamma
        dt = t.diff(dim=-1)[..., None]  # (..., T-1, 1)
        trap = self.method == "trapezoid"
        mid = 0.5 * (model[..., 1:, :] + model[..., :-1, :]) if trap else model[..., :-1, :]
        if self.torque_hold or not trap:
            tq = tau[..., :-1, :]
        else:
            tq = 0.5 * (tau[..., 1:, :] + tau[..., :-1, :])
        incr = (mid + tq) * dt
        S = torch.cat([torch.zeros_like(incr[..., :1, :]), incr.cumsum(-2)], -2)
        e = p - p[..., :1, :] - S  # (..., T, n): gamma_k = K (e_k - G_k)
        dt = dt.expand(*e.shape[:-2], T - 1, 1)
        G = torch.zeros_like(e[..., 0, :])
        g_prev = torch.zeros_like(G)
        out = [g_prev]
        for k in range(1, T):
            h = dt[..., k - 1, :]
            if trap:
                G = (G + 0.5 * h * g_prev + 0.5 * h * K * e[..., k, :]) / (1.0 + 0.5 * h * K)
            else:
                G = G + h * g_prev
            g_prev = K * (e[..., k, :] - G)
            out.append(g_prev)
        return torch.stack(out, -2)


def first_order_response(t: Any, x: torch.Tensor, gain: Any, hold: bool = False) -> torch.Tensor:
    """``y`` with ``ydot = K (x - y)``, ``y_0 = 0``, for a sampled signal ``x (..., T, n)`` at
    times ``t (T,)``: the ideal (continuous) observer output. Exact for ``x`` linear between
    samples, or with ``hold=True`` for ``x`` held constant over ``[t_k, t_k+1)`` (as the
    simulator's contact switches on and off)."""
    t = _tensor(t, "t", x.dtype, x.device).reshape(-1)
    K = _tensor(gain, "gain", x.dtype, x.device).reshape(-1)
    y = torch.zeros_like(x[..., 0, :])
    out = [y]
    for k in range(1, x.shape[-2]):
        h = t[k] - t[k - 1]
        a = torch.exp(-K * h)
        x0, x1 = x[..., k - 1, :], x[..., k, :]
        y = a * y + (1 - a) * x0
        if not hold:
            y = y + (x1 - x0) / h * (h - (1 - a) / K)
        out.append(y)
    return torch.stack(out, -2)


# --------------------------------------------------------------------------------------------
# recorded data
# --------------------------------------------------------------------------------------------


def measurement_from_joint_data(
    robot: Any,
    t: Any,
    q: Any,
    qd: Any,
    tau_motor: Any,
    *,
    gain: Any = 50.0,
    method: str = "trapezoid",
    torque_hold: bool = True,
    gripper_width: float | None = None,
    tau_ext: Any = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Residual joint torques and the end-effector wrench series from recorded joint data.

    Args:
        robot: the :class:`~scope_torch.robot.Robot` that recorded the data.
        t (T,), q, qd, tau_motor (T, n) or (..., T, n): time (s), joint positions (rad),
            velocities (rad/s) and the actuators' joint torques (N m; Franka: ``tau_J``).
        gain, method, torque_hold, gripper_width: of the :class:`ResidualObserver`.
        tau_ext: an external-torque series to use *instead of* the observer (e.g. Franka's own
            ``tau_ext_hat_filtered``, sign as in the equation of motion: the torques of the
            external forces on the robot); then only the wrench map runs.
    Returns:
        ``(gamma (..., T, n), wrench (..., T, 6))``: the residual and the wrench
        ``[force; torque]`` applied by the environment at the ee origin, in the ee frame
        (least squares through ``J_E^T``, :meth:`Robot.ee_wrench_from_joint_torques`).
    """
    if tau_ext is None:
        obs = ResidualObserver(
            robot, gain, method=method, torque_hold=torque_hold, gripper_width=gripper_width
        )
        gamma = obs.run(t, q, qd, tau_motor)
    else:
        gamma = _tensor(tau_ext, "tau_ext")
        qt = _tensor(q, "q")
        if gamma.shape != qt.shape:
            raise ValueError(
                f"tau_ext must have the shape of q {tuple(qt.shape)}, got {tuple(gamma.shape)}"
            )
        if not bool(torch.isfinite(gamma).all()):
            raise ValueError("tau_ext contains NaN or inf")
        gamma = gamma.to(qt.dtype)
    qt = _tensor(q, "q", gamma.dtype, gamma.device)
    wrench = robot.ee_wrench_from_joint_torques(qt, gamma)
    return gamma, wrench


def _window(w: Any, T: int, name: str) -> tuple[int, int]:
    a, b = (int(x) for x in w)
    if not (0 <= a < b <= T):
        raise ValueError(f"{name} window {w} must satisfy 0 <= start < end <= {T} samples")
    return a, b


@dataclass
class ResidualWindow:
    """A residual series reduced over a steady-contact window (:func:`window_residual`).

    ``tau_ext (..., n)``: the contact window's mean minus the steady window's mean (the
    bias); ``bias (..., n)``; ``std (..., n)``: per-sample std on the bias-corrected steady
    window (the paper's ``Sigma_m`` diagonal, square-rooted); ``sem (..., n)``: the std of
    ``tau_ext`` that this noise produces (both means' noise, their correlation included);
    ``rho (..., n)``: the lag-1 autocorrelation of the noise model (0 for white);
    ``samples (..., n_contact, n)``: the bias-corrected contact-window samples (the input of
    :meth:`~scope_torch.cpf_robot.RobotCPF.run_series`); ``steady``, ``contact``: the windows.
    """

    tau_ext: torch.Tensor
    bias: torch.Tensor
    std: torch.Tensor
    sem: torch.Tensor
    rho: torch.Tensor
    samples: torch.Tensor
    steady: tuple[int, int]
    contact: tuple[int, int]


def _ar1_mean_var(rho: torch.Tensor, N: int) -> torch.Tensor:
    """``Var(mean of N samples) / sigma^2`` of a stationary AR(1) with lag-1 correlation rho:
    ``(N + 2 sum_{k=1}^{N-1} (N - k) rho^k) / N^2`` (``1/N`` for white noise)."""
    if N == 1:
        return torch.ones_like(rho)
    k = torch.arange(1, N, dtype=rho.dtype, device=rho.device)
    return (N + 2.0 * ((N - k) * rho[..., None] ** k).sum(-1)) / N**2


def _geo_sum(rho: torch.Tensor, N: int) -> torch.Tensor:
    k = torch.arange(N, dtype=rho.dtype, device=rho.device)
    return (rho[..., None] ** k).sum(-1)


def window_residual(
    gamma: Any,
    steady: tuple[int, int],
    contact: tuple[int, int],
    *,
    t: Any = None,
    correlation: str = "ar1",
    rate_tol: float = 0.05,
) -> ResidualWindow:
    """Reduce a residual series ``gamma (..., T, n)`` to one contact measurement, the paper's
    way: bias to zero on the ``steady`` window (samples before the contact), fit a Gaussian per
    joint there, take the bias-corrected mean of the ``contact`` window.

    The noise of that mean (``sem``) is predicted from the steady window: white noise gives
    ``std * sqrt(1/n_contact + 1/n_steady)``; ``correlation="ar1"`` (default) fits the lag-1
    autocorrelation ``rho`` per joint on the steady window (with the first-order small-sample
    bias correction ``+ (1 + 4 rho) / n_steady``) and uses the AR(1) variance of both
    means and their covariance (``rho^gap`` between the windows), which covers the observer's
    first-order lag (white joint-torque noise through ``1/K_I`` is an AR(1) with
    ``rho ~ exp(-K_I dt)``) and low-pass filtered estimates such as Franka's
    ``tau_ext_hat_filtered``; it reduces to the white formula when ``rho ~ 0``.
    ``correlation="white"`` forces ``rho = 0``.

    Windows are sample ranges ``(start, end)``, disjoint; the steady window needs >= 3
    samples. ``t`` (optional, ``(T,)`` or ``(..., T)``, s) is checked: finite, strictly
    increasing and, for ``"ar1"``, uniformly sampled within ``rate_tol`` (relative) over the
    two windows.
    """
    g = _tensor(gamma, "gamma")
    if g.ndim < 2:
        raise ValueError(f"gamma must have shape (..., T, n); got {tuple(g.shape)}")
    T = g.shape[-2]
    if not bool(torch.isfinite(g).all()):
        raise ValueError(f"gamma contains NaN or inf (first at sample {_first_bad(g, -2)})")
    a, b = _window(steady, T, "steady")
    c, d = _window(contact, T, "contact")
    if b - a < 3:
        raise ValueError("the steady window needs at least 3 samples (a variance and a lag)")
    if not (b <= c or d <= a):
        raise ValueError(f"steady {steady} and contact {contact} windows must not overlap")
    if correlation not in ("ar1", "white"):
        raise ValueError(f"correlation must be 'ar1' or 'white', got {correlation!r}")
    if t is not None:
        tt = _tensor(t, "t", g.dtype, g.device)
        if tt.ndim < 1 or tt.shape[-1] != T:
            raise ValueError(
                f"t must have shape (T,) or (..., T) with T = {T}; got {tuple(tt.shape)}"
            )
        if not bool(torch.isfinite(tt).all()):
            raise ValueError(f"t contains NaN or inf (first at sample {_first_bad(tt, -1)})")
        dt = tt.diff(dim=-1)
        if bool((dt <= 0).any()):
            k = int(torch.nonzero((dt <= 0).reshape(-1, T - 1).any(0))[0, 0]) + 1
            raise ValueError(
                f"time stamps must be strictly increasing: t[{k}] <= t[{k - 1}] "
                "(duplicated or out-of-order samples)"
            )
        if correlation == "ar1":
            lo, hi = min(a, c), max(b, d)
            w = dt[..., lo : hi - 1]
            h = w.median()
            if bool(((w - h).abs() > rate_tol * h).any()):
                raise ValueError(
                    "correlation='ar1' needs uniformly sampled windows: sample intervals vary "
                    f"by more than {rate_tol:.0%} (resample the series, or use 'white')"
                )
    st = g[..., a:b, :]
    bias = st.mean(-2)
    x = st - bias[..., None, :]
    ns, nc = b - a, d - c
    var = x.square().sum(-2) / (ns - 1)
    if correlation == "ar1":
        den = x.square().sum(-2)
        num = (x[..., 1:, :] * x[..., :-1, :]).sum(-2)
        rho = torch.where(den > 0, num / den.clamp(min=torch.finfo(g.dtype).tiny), 0.0)
        # the lag-1 estimate with the mean removed is biased low by ~(1 + 4 rho) / n (Kendall 1954)
        rho = (rho + (1.0 + 4.0 * rho) / ns).clamp(-0.99, 0.999)
    else:
        rho = torch.zeros_like(var)
    gap = c - b + 1 if b <= c else a - d + 1
    cov = rho**gap * _geo_sum(rho, nc) * _geo_sum(rho, ns) / (nc * ns)
    ratio = _ar1_mean_var(rho, nc) + _ar1_mean_var(rho, ns) - 2.0 * cov
    samples = g[..., c:d, :] - bias[..., None, :]
    return ResidualWindow(
        tau_ext=samples.mean(-2),
        bias=bias,
        std=var.sqrt(),
        sem=(var * ratio.clamp(min=0.0)).sqrt(),
        rho=rho,
        samples=samples,
        steady=(a, b),
        contact=(c, d),
    )


def arm_measurement_from_joint_data(
    robot: Any,
    t: Any,
    q: Any,
    qd: Any,
    tau_motor: Any,
    obj: Any,
    steady: tuple[int, int],
    contact: tuple[int, int],
    *,
    T_world_base: Any = None,
    gripper_width: float | None = None,
    floor_var: Any = (1e-8,) * 3 + (1e-10,) * 3,
    **observer_kw: Any,
) -> Any:
    """An :class:`~scope_torch.events.ArmMeasurement` from a recorded series (one event).

    The paper's calibration on the wrench series of :func:`measurement_from_joint_data`:
    the steady-window mean is the bias, ``Sigma_m = diag(var on the steady window) + floor``;
    the event wrench is the bias-corrected contact-window mean; ``q``, ``tau_ext`` (the
    bias-corrected residual, the input of :class:`~scope_torch.cpf_robot.RobotCPF`) and
    ``T_world_ee`` are taken at the contact window's mean joint vector. Windows are sample
    ranges ``(start, end)``; the steady window needs >= 2 samples. ``series`` keeps ``t``,
    ``wrench`` and ``gamma`` (raw), ``bias`` (wrench), ``tau_ext_std`` (per-joint residual std
    on the steady window: the paper's per-sample ``Sigma_m``), ``steady`` and ``contact``; with
    disjoint windows and >= 3 steady samples also ``tau_ext_sem`` (the predicted noise std of
    ``tau_ext``, the window mean: the ``sigma_tau`` for the CPF, see :func:`window_residual`)
    and ``tau_ext_rho`` (the fitted lag-1 noise autocorrelation).
    ``obj`` is the grasped object (any object, or None when nothing is held); an arm that holds
    one needs its measured ``gripper_width`` (m).
    """
    from .events import ArmMeasurement

    gamma, wrench = measurement_from_joint_data(robot, t, q, qd, tau_motor, **observer_kw)
    if gamma.ndim != 2:
        raise ValueError("arm_measurement_from_joint_data takes one series (T, n)")
    T = gamma.shape[0]
    a, b = _window(steady, T, "steady")
    c, d = _window(contact, T, "contact")
    if b - a < 2:
        raise ValueError("the steady window needs at least 2 samples for a variance")
    bias = wrench[a:b].mean(0)
    var = ((wrench[a:b] - bias) ** 2).sum(0) / (b - a - 1)
    cov = torch.diag_embed(var + _tensor(floor_var, "floor_var", var.dtype, var.device))
    w_evt = (wrench[c:d] - bias).mean(0)
    qt = _tensor(q, "q", gamma.dtype, gamma.device)
    q_evt = qt[c:d].mean(0)
    tau_bias = gamma[a:b].mean(0)
    tau_evt = (gamma[c:d] - tau_bias).mean(0)
    tau_std = ((gamma[a:b] - tau_bias) ** 2).sum(0).div(b - a - 1).sqrt()
    extra = {}
    if b - a >= 3 and (b <= c or d <= a):
        rw = window_residual(gamma, (a, b), (c, d))
        extra = {"tau_ext_sem": rw.sem, "tau_ext_rho": rw.rho}
    T_wb = (
        torch.eye(4, dtype=gamma.dtype)
        if T_world_base is None
        else _tensor(T_world_base, "T_world_base", gamma.dtype, gamma.device)
    )
    T_we = T_wb @ robot.forward_kinematics(q_evt)
    tt = _tensor(t, "t", gamma.dtype, gamma.device)
    return ArmMeasurement(
        T_world_ee=T_we,
        wrench=w_evt,
        wrench_cov=cov,
        object=obj,
        gripper_width=gripper_width,
        q=q_evt,
        tau_ext=tau_evt,
        series={
            "t": tt,
            "wrench": wrench,
            "gamma": gamma,
            "tau_ext_std": tau_std,
            "bias": bias,
            "steady": torch.tensor([a, b]),
            "contact": torch.tensor([c, d]),
            **extra,
        },
    )

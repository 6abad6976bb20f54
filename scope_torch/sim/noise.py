"""Sensor models and the paper's Sigma_m calibration.

Two wrench sources, as on the paper's rig:

* the poking arm's **ATI Gamma** force-torque sensor: white Gaussian noise per axis, a small
  gain error and a constant bias (unknown to the estimator, removed by the calibration);
* the holding arm's **Franka external-wrench estimate**: noisy external joint torques (white
  Gaussian per joint, a per-joint gain error, a per-joint bias) mapped to the hand frame through
  the Jacobian the way libfranka does (``robot.ee_wrench_from_joint_torques``, the pseudo-inverse
  of ``J^T``). Its wrench noise is therefore *correlated across axes and depends on the arm's
  configuration*; the calibrated Sigma_m keeps only the diagonal, as the paper does.

Every sampled signal is a time series ``[steady | ramp | contact]``: ``n_steady`` samples with no
contact, ``n_ramp`` samples while the contact force rises (smooth cosine ramp; in neither window),
``n_contact`` samples of steady contact. :func:`calibrate` is the paper's procedure: subtract the
steady-window mean from each axis ("bias to zero"), fit a Gaussian per axis on the steady window,
``Sigma_m = diag(variances) + floor``; the event wrench is the bias-corrected contact window reduced
to one sample or to its mean.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import torch

from ..calibration import FLOOR_FORCE_VAR, FLOOR_TORQUE_VAR, sigma_floor

__all__ = [
    "SensorNoise",
    "WindowConfig",
    "contact_profile",
    "calibrate",
    "reduce_window",
    "simulate_ft",
    "simulate_joint_torques",
]


@dataclass(frozen=True)
class SensorNoise:
    """Noise figures of the two wrench sources (SI units; standard deviations).

    ATI Gamma (poking arm, and the table-mounted sensor of the CPFGrasp setup), per axis:
        ft_force_std: white noise on each force axis (N). ATI Gamma SI-32-2.5 resolution is
            1/160 N; with electrical noise a few hundredths of a newton: 0.05 N.
        ft_torque_std: white noise on each torque axis (N m): 0.002.
        ft_force_bias_std, ft_torque_bias_std: std of the constant per-event bias (N, N m)
            drawn per axis; removed by the steady-window calibration.
        ft_gain_std: std of a per-axis relative gain error (1 + g) applied to the true wrench,
            drawn per event; NOT removed by the calibration (0.5 %, ATI's calibration accuracy
            is about 1 % of full scale).

    Franka joint torques (holding arm's wrench estimate; the poking arm's tau_ext), per joint:
        joint_torque_std: white noise on each external joint torque (N m), joints 1..7.
            At the rig's configurations the defaults give a holding-arm wrench noise (median
            over sampled events) of about 0.46, 0.46, 0.65 N on fx, fy, fz and 0.11, 0.11,
            0.035 N m on mx, my, mz (range roughly 0.2-0.8 N and 0.03-0.23 N m; see
            docs/sim.md): "of order 0.5 N and 0.05 N m". The ratio of torque to force noise is
            set by the arm's geometry (J^+), not by this choice: joint noise that would bring
            mx, my down to 0.05 N m brings the forces down to ~0.25 N.
        joint_torque_bias_std: std of the constant per-event bias per joint (N m); removed by
            the calibration.
        joint_gain_std: std of a per-joint relative gain error on the true external torque
            (2 %: the model error of the Franka's torque estimate); not removed by calibration.

    floor_force_var, floor_torque_var: variance added to every calibrated Sigma_m diagonal
        (N^2, (N m)^2) so that Sigma_m stays positive definite when a signal has no noise at
        all (:meth:`noiseless`); default :mod:`scope_torch.calibration`'s floor, the one the
        readers of recorded data use: 1e-8 N^2 (0.1 mN std) and 1e-10 (N m)^2 (0.01 mN m std).
    """

    ft_force_std: float = 0.05
    ft_torque_std: float = 0.002
    ft_force_bias_std: float = 0.3
    ft_torque_bias_std: float = 0.01
    ft_gain_std: float = 0.005
    joint_torque_std: tuple[float, ...] = (0.18, 0.15, 0.15, 0.12, 0.03, 0.03, 0.03)
    joint_torque_bias_std: tuple[float, ...] = (0.5, 0.5, 0.4, 0.4, 0.1, 0.1, 0.05)
    joint_gain_std: float = 0.02
    floor_force_var: float = FLOOR_FORCE_VAR
    floor_torque_var: float = FLOOR_TORQUE_VAR

    def __post_init__(self) -> None:
        for name in ("joint_torque_std", "joint_torque_bias_std"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 7:
                raise ValueError(f"SensorNoise.{name} needs 7 values (one per joint), got {len(v)}")
            object.__setattr__(self, name, v)
        for k, v in asdict(self).items():
            vals = v if isinstance(v, tuple) else (v,)
            if any(not math.isfinite(x) or x < 0 for x in vals):
                raise ValueError(f"SensorNoise.{k} must be finite and >= 0, got {v}")
        if self.floor_force_var <= 0 or self.floor_torque_var <= 0:
            raise ValueError("SensorNoise floor variances must be > 0 (Sigma_m must stay PD)")

    @classmethod
    def noiseless(cls) -> SensorNoise:
        """No noise, bias or gain error; Sigma_m is then the floor variance only."""
        return cls(
            ft_force_std=0.0,
            ft_torque_std=0.0,
            ft_force_bias_std=0.0,
            ft_torque_bias_std=0.0,
            ft_gain_std=0.0,
            joint_torque_std=(0.0,) * 7,
            joint_torque_bias_std=(0.0,) * 7,
            joint_gain_std=0.0,
        )

    def scaled(self, factor: float) -> SensorNoise:
        """Every noise, bias and gain figure multiplied by ``factor`` (floors kept)."""
        f = float(factor)
        return replace(
            self,
            ft_force_std=self.ft_force_std * f,
            ft_torque_std=self.ft_torque_std * f,
            ft_force_bias_std=self.ft_force_bias_std * f,
            ft_torque_bias_std=self.ft_torque_bias_std * f,
            ft_gain_std=self.ft_gain_std * f,
            joint_torque_std=tuple(x * f for x in self.joint_torque_std),
            joint_torque_bias_std=tuple(x * f for x in self.joint_torque_bias_std),
            joint_gain_std=self.joint_gain_std * f,
        )

    @property
    def ft_std(self) -> torch.Tensor:
        """(6,) per-axis white-noise std of the ATI sensor, float64."""
        return torch.tensor([self.ft_force_std] * 3 + [self.ft_torque_std] * 3, dtype=torch.float64)

    @property
    def floor_var(self) -> torch.Tensor:
        """(6,) the Sigma_m floor, float64."""
        return sigma_floor(self.floor_force_var, self.floor_torque_var)


@dataclass(frozen=True)
class WindowConfig:
    """Layout of each simulated time series and how the event wrench is read off it.

    n_steady: samples before contact (Sigma_m and the bias are fitted there).
    n_ramp: samples while the force rises (used by neither window).
    n_contact: samples in steady contact.
    rate_hz: sample rate (the Franka control loop and the ATI NetBox both stream at 1 kHz).
    reduce: "mean" (default: the contact window's mean) or "sample" (one sample of the window,
        drawn at random; its index is stored in ``series["sample_index"]``).
    """

    n_steady: int = 300
    n_ramp: int = 50
    n_contact: int = 100
    rate_hz: float = 1000.0
    reduce: str = "mean"

    def __post_init__(self) -> None:
        if self.n_steady < 2:
            raise ValueError("n_steady must be >= 2 (a variance needs two samples)")
        if self.n_contact < 1 or self.n_ramp < 0:
            raise ValueError("n_contact must be >= 1 and n_ramp >= 0")
        if not self.rate_hz > 0:
            raise ValueError("rate_hz must be > 0")
        if self.reduce not in ("mean", "sample"):
            raise ValueError(f"reduce must be 'mean' or 'sample', got {self.reduce!r}")

    @property
    def length(self) -> int:
        return self.n_steady + self.n_ramp + self.n_contact

    @property
    def steady(self) -> tuple[int, int]:
        return (0, self.n_steady)

    @property
    def contact(self) -> tuple[int, int]:
        return (self.n_steady + self.n_ramp, self.length)


def contact_profile(win: WindowConfig, dtype=torch.float64) -> torch.Tensor:
    """``(T,)`` contact force scale over the series: 0 before, a cosine ramp, then 1."""
    s = torch.zeros(win.length, dtype=dtype)
    if win.n_ramp:
        k = torch.arange(1, win.n_ramp + 1, dtype=dtype) / (win.n_ramp + 1)
        s[win.n_steady : win.n_steady + win.n_ramp] = 0.5 - 0.5 * torch.cos(math.pi * k)
    s[win.contact[0] :] = 1.0
    return s


def calibrate(
    series: torch.Tensor, win: WindowConfig, floor_var: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The paper's Sigma_m calibration on ``series (..., T, D)``.

    Returns ``(bias (..., D), variances (..., D), Sigma_m (..., D, D))``: the steady-window
    mean, the per-axis Gaussian variance fitted on the bias-corrected steady window (unbiased,
    ``n_steady - 1`` degrees of freedom) and ``diag(variances + floor_var)``.
    """
    a, b = win.steady
    steady = series[..., a:b, :]
    bias = steady.mean(-2)
    var = ((steady - bias[..., None, :]) ** 2).sum(-2) / (b - a - 1)
    cov = torch.diag_embed(var + floor_var.to(var))
    return bias, var, cov


def reduce_window(
    series: torch.Tensor, bias: torch.Tensor, win: WindowConfig, index: int | None = None
) -> torch.Tensor:
    """The event value from the bias-corrected contact window: its mean, or sample ``index``."""
    a, b = win.contact
    if win.reduce == "mean":
        return (series[..., a:b, :] - bias[..., None, :]).mean(-2)
    if index is None:
        raise ValueError("reduce='sample' needs a sample index")
    return series[..., index, :] - bias


def simulate_ft(
    wrench: torch.Tensor, win: WindowConfig, noise: SensorNoise, gen: torch.Generator
) -> torch.Tensor:
    """``(T, 6)`` ATI-like series for a true contact wrench ``(6,)`` (float64)."""
    w = wrench.to(torch.float64)
    std = noise.ft_std
    bias_std = torch.tensor(
        [noise.ft_force_bias_std] * 3 + [noise.ft_torque_bias_std] * 3, dtype=torch.float64
    )
    gain = 1.0 + noise.ft_gain_std * torch.randn(6, generator=gen, dtype=torch.float64)
    bias = bias_std * torch.randn(6, generator=gen, dtype=torch.float64)
    white = std * torch.randn(win.length, 6, generator=gen, dtype=torch.float64)
    prof = contact_profile(win)
    return bias + prof[:, None] * (gain * w) + white


def simulate_joint_torques(
    tau: torch.Tensor, win: WindowConfig, noise: SensorNoise, gen: torch.Generator
) -> torch.Tensor:
    """``(T, 7)`` Franka-like external joint torque series for true torques ``tau (7,)``."""
    t = tau.to(torch.float64)
    std = torch.tensor(noise.joint_torque_std, dtype=torch.float64)
    bias_std = torch.tensor(noise.joint_torque_bias_std, dtype=torch.float64)
    gain = 1.0 + noise.joint_gain_std * torch.randn(7, generator=gen, dtype=torch.float64)
    bias = bias_std * torch.randn(7, generator=gen, dtype=torch.float64)
    white = std * torch.randn(win.length, 7, generator=gen, dtype=torch.float64)
    prof = contact_profile(win)
    return bias + prof[:, None] * (gain * t) + white

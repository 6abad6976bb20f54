"""The floor of the paper's Sigma_m calibration, shared by the simulator's sensor model
(:class:`scope_torch.sim.SensorNoise`) and the readers of recorded data (:mod:`scope_torch.io`).

The calibration (the paper's "bias to zero, fit a Gaussian per axis" on a window without contact)
gives ``Sigma_m = diag(per-axis variance) + floor``. The floor keeps ``Sigma_m`` positive definite
when a signal carries no noise at all (a noiseless simulation, a quantised channel that never
moves): ``1e-8 N^2`` (0.1 mN std) on each force axis and ``1e-10 (N m)^2`` (0.01 mN m std) on each
torque axis, negligible against any real sensor.
"""

from __future__ import annotations

import math

import torch

__all__ = ["FLOOR_FORCE_VAR", "FLOOR_TORQUE_VAR", "sigma_floor"]

#: variance added to each force axis of a calibrated Sigma_m (N^2)
FLOOR_FORCE_VAR = 1e-8
#: variance added to each torque axis of a calibrated Sigma_m ((N m)^2)
FLOOR_TORQUE_VAR = 1e-10


def sigma_floor(
    force_var: float = FLOOR_FORCE_VAR, torque_var: float = FLOOR_TORQUE_VAR
) -> torch.Tensor:
    """``(6,)`` float64: the floor ``[force_var] * 3 + [torque_var] * 3`` of a wrench Sigma_m.

    Raises ValueError naming the argument unless it is a finite number > 0.
    """
    for name, v in (("force_var", force_var), ("torque_var", torque_var)):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{name} must be a number > 0, got {v!r}")
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be finite and > 0 (Sigma_m must stay PD), got {v!r}")
    return torch.tensor([float(force_var)] * 3 + [float(torque_var)] * 3, dtype=torch.float64)

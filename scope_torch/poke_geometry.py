"""What aiming a poke needs, below both of its users: the touch rig's candidates
(:class:`scope_torch.sim.TouchRig`) and the planner's proposals (:func:`scope_torch.plan_touches`).

* :class:`PokeMix`: the mix of tip and shaft pokes a set of pokes is drawn from (the share of
  shaft pokes, the approach tilts, the shaft point's range behind the apex); the options of
  :class:`~scope_torch.sim.TouchRigConfig` and :class:`~scope_torch.PlanConfig` extend it;
* :func:`poker_frame`: the poker's axis, apex, contact-region samples and a direction across
  the axis, in its object frame; :func:`shaft_radius`: the rod's radius behind the apex (the
  aimed point of a shaft poke lies on the rod's side);
* :func:`check_index`: a candidate index, checked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .point_index import derived_table

__all__ = ["PokeMix", "check_index", "poker_frame", "shaft_radius"]


@dataclass(frozen=True)
class PokeMix:
    """The mix of tip and shaft pokes (angles in radians, lengths in m).

    shaft_fraction: share of pokes that aim the poker's shaft, not its tip.
    tip_tilt: largest angle between a tip poke's approach and the target's inward normal.
    shaft_tilt: the same for shaft pokes (the poker's axis lies across the approach).
    shaft_offset: range of the shaft point's distance behind the poker's apex (inside the
        poker's contact region, the last 20 mm of the shipped rod).
    """

    shaft_fraction: float = 1.0 / 3.0
    tip_tilt: float = math.radians(30.0)
    shaft_tilt: float = math.radians(20.0)
    shaft_offset: tuple[float, float] = (0.006, 0.016)

    def __post_init__(self) -> None:
        name = type(self).__name__
        if not 0.0 <= self.shaft_fraction <= 1.0:
            raise ValueError(f"{name}.shaft_fraction must be in [0, 1], got {self.shaft_fraction}")
        for k in ("tip_tilt", "shaft_tilt"):
            v = getattr(self, k)
            if not 0.0 <= v < math.pi / 2:
                raise ValueError(f"{name}.{k} must be an angle in [0, pi/2) (rad), got {v!r}")
        lo, hi = (float(x) for x in self.shaft_offset)
        if not 0 <= lo <= hi:
            raise ValueError(
                f"{name}.shaft_offset must satisfy 0 <= low <= high (m), got {self.shaft_offset}"
            )


def check_index(i: Any, n: int, name: str) -> int:
    """``i`` as an index into ``n`` candidates (an integer, or an integer tensor of one
    element); TypeError or IndexError naming ``name`` otherwise."""
    if isinstance(i, torch.Tensor) and i.numel() == 1 and not i.is_floating_point():
        i = int(i)
    if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
        raise TypeError(f"{name} must be an integer candidate index in [0, {n - 1}], got {i!r}")
    if not 0 <= int(i) < n:
        raise IndexError(f"{name} = {int(i)} is out of range: candidates are 0 .. {n - 1}")
    return int(i)


def poker_frame(poker: Any) -> dict[str, torch.Tensor]:
    """The poker's geometry for aiming, float64 in its object frame: ``axis`` (its E z at the
    nominal grasp), ``apex`` (the contact-region sample furthest along the axis), ``region``
    (the contact-region samples) and ``u0`` (E's x made orthogonal to the axis, unit). Cached
    on the model (``derived_tables``)."""

    def build() -> dict[str, torch.Tensor]:
        T = poker.T_ee_obj_nominal.to(torch.float64)
        axis = T[2, :3]
        pts = poker.surface_points.to(torch.float64)
        reg = poker.contact_region.to(torch.bool)
        h = pts @ axis
        i = int(torch.nonzero(reg)[:, 0][h[reg].argmax()])
        x = T[0, :3] - (T[0, :3] @ axis) * axis
        return {"axis": axis, "apex": pts[i], "region": pts[reg], "u0": x / x.norm()}

    return derived_table(poker, ("poker_frame",), build)


def shaft_radius(frame: dict[str, torch.Tensor], offset: torch.Tensor) -> torch.Tensor:
    """The rod's radius ``offset`` (any shape, m) behind the apex of :func:`poker_frame`
    ``frame``: the largest distance from the axis of the contact-region samples within 1 mm of
    that offset (0 where there is none)."""
    rel = frame["region"] - frame["apex"]
    along = -(rel @ frame["axis"])  # (N,) distance behind the apex
    radial = (rel + along[:, None] * frame["axis"]).norm(dim=-1)
    near = (along[None] - offset.reshape(-1)[:, None]).abs() < 1e-3
    r = torch.where(near, radial[None], torch.zeros_like(radial)[None]).amax(-1)
    return r.reshape(offset.shape)

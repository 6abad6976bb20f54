"""The data every estimator consumes: per-arm measurements, contact events and ground truth.

Frames and units (SI throughout: metres, newtons, newton-metres, radians, seconds):

* ``world``: the rig's fixed frame (for a single robot, its base frame is fine).
* ``E`` (``ee``): an arm's end-effector frame: origin between the finger pads (for the poking
  arm, at the centre of the poker's mounting disk), z the approach direction, y the finger
  closing axis. The hand plane is E's x-z plane.
* ``obj``: a grasped object's mesh frame; ``T_ee_obj`` is its pose in E.

``ArmMeasurement.wrench`` is the wrench ``[f; m]`` that the *environment applies to the grasped
object*, expressed in E and taken about E's origin (what a wrist force-torque sensor would read
after gravity compensation, with the sign of an external load). ``wrench_cov`` is the calibrated
sensor noise covariance Sigma_m of that wrench, (6, 6), in the same units.

Every tensor field may carry leading batch dimensions (a batch of trials): ``T_world_ee``
``(..., 4, 4)``, ``wrench`` ``(..., 6)``, ``wrench_cov`` ``(..., 6, 6)``, ``gripper_width``
``(...)``. The object model is shared by the batch.

Events are saved to ``.npz`` by :mod:`scope_torch.io` (``save_events`` / ``load_events``, the
layout in docs/data_format.md); recorded robot data can be written in the same form.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np
import torch

__all__ = [
    "ArmMeasurement",
    "ContactEvent",
    "GroundTruth",
    "stack_events",
]

ARMS = ("poker", "tool")
# the per-arm tensors with the arm's batch shape in front (``object`` and ``series`` aside)
ARM_TENSORS = ("T_world_ee", "wrench", "wrench_cov", "gripper_width", "q", "tau_ext", "path")


def _as_tensor(x: Any, name: str, dtype: torch.dtype | None = None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x if dtype is None else x.to(dtype)
    try:
        return torch.as_tensor(np.asarray(x), dtype=dtype or torch.float64)
    except Exception as e:  # noqa: BLE001
        raise TypeError(f"{name} must be a tensor or array, got {type(x).__name__}") from e


def _check(x: torch.Tensor, tail: tuple[int, ...], name: str, batch: torch.Size | None) -> None:
    if x.dim() < len(tail) or tuple(x.shape[x.dim() - len(tail) :]) != tail:
        want = ", ".join(["..."] + [str(t) for t in tail])
        raise ValueError(f"{name} must have shape ({want}), got {tuple(x.shape)}")
    if batch is not None and x.shape[: x.dim() - len(tail)] != batch:
        raise ValueError(
            f"{name} has batch shape {tuple(x.shape[: x.dim() - len(tail)])}, expected "
            f"{tuple(batch)} (the batch shape of T_world_ee)"
        )
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or inf")


@dataclass
class ArmMeasurement:
    """What one arm knows at a contact event. See the module docstring for frames and units.

    Attributes:
        T_world_ee: ``(..., 4, 4)`` end-effector pose in the world frame.
        wrench: ``(..., 6)`` ``[f; m]`` applied by the environment to the grasped object, in E,
            about E's origin.
        wrench_cov: ``(..., 6, 6)`` calibrated noise covariance Sigma_m of ``wrench``; symmetric
            positive definite.
        object: the grasped :class:`~scope_torch.objects.ObjectModel`.
        gripper_width: ``(...)`` measured finger opening in metres (for the poking arm, the
            poker's disk thickness). Required for an arm that holds an object: the grasp
            validity test places the finger pads at ``+-gripper_width / 2`` along y_E, so a
            wrong width moves every pose hypothesis (there is no default: a forgotten width
            used to become 0 m, fingers closed). ``None`` only for an arm without an object
            (the robot-link CPF).
        q: optional ``(..., 7)`` joint positions at the event.
        tau_ext: optional ``(..., 7)`` external joint torques at the event.
        series: optional raw time series the event was taken from, e.g. ``{"t": (T,),
            "wrench": (T, 6), "steady": (2,) sample range, "contact": (2,) sample range}``.
        path: optional ``(..., P, 4, 4)`` hand poses in the world frame along the commanded
            approach, in order, up to where the arm stopped (at contact, or at the end of its
            stroke for a miss): the space the held object swept through, free of the other
            object. ``T_world_ee`` is the last of them for a poking arm.
    """

    T_world_ee: torch.Tensor
    wrench: torch.Tensor
    wrench_cov: torch.Tensor
    object: Any
    gripper_width: torch.Tensor | float | None = None
    q: torch.Tensor | None = None
    tau_ext: torch.Tensor | None = None
    series: dict[str, torch.Tensor] | None = None
    path: torch.Tensor | None = None

    def __post_init__(self) -> None:
        self.T_world_ee = _as_tensor(self.T_world_ee, "T_world_ee")
        dtype = self.T_world_ee.dtype
        obj_dtype = getattr(self.object, "dtype", None)
        if isinstance(obj_dtype, torch.dtype) and obj_dtype != dtype:
            raise ValueError(
                f"ArmMeasurement.object {getattr(self.object, 'name', '')!r} has dtype "
                f"{obj_dtype} but T_world_ee has dtype {dtype}: one dtype per measurement "
                f"(convert with object.to(dtype={dtype}) or pass the tensors as {obj_dtype}); "
                "the other tensors of the measurement are cast to T_world_ee's dtype"
            )
        _check(self.T_world_ee, (4, 4), "T_world_ee", None)
        from .geometry import check_transform

        check_transform(self.T_world_ee, "T_world_ee")
        batch = self.T_world_ee.shape[:-2]
        self.wrench = _as_tensor(self.wrench, "wrench", dtype)
        _check(self.wrench, (6,), "wrench", batch)
        self.wrench_cov = _as_tensor(self.wrench_cov, "wrench_cov", dtype)
        _check(self.wrench_cov, (6, 6), "wrench_cov", batch)
        check_covariance(self.wrench_cov, "wrench_cov")
        if self.gripper_width is None:
            if self.object is not None:
                grasp = getattr(self.object, "grasp_width", None)
                hint = "" if grasp is None else f" (this object's nominal grasp width: {grasp} m)"
                raise ValueError(
                    "ArmMeasurement.gripper_width is required for an arm that holds an object: "
                    f"the measured finger opening in metres{hint}"
                )
        else:
            gw = _as_tensor(self.gripper_width, "gripper_width", dtype)
            self.gripper_width = gw.expand(batch) if gw.dim() == 0 else gw
            _check(self.gripper_width, (), "gripper_width", batch)
            if bool((self.gripper_width < 0).any()):
                raise ValueError("gripper_width must be >= 0 (metres)")
        for name in ("q", "tau_ext"):
            v = getattr(self, name)
            if v is not None:
                v = _as_tensor(v, name, dtype)
                _check(v, (v.shape[-1],), name, batch)
                setattr(self, name, v)
        if self.path is not None:
            v = _as_tensor(self.path, "path", dtype)
            if v.dim() < 3:
                raise ValueError(f"path must have shape (..., P, 4, 4), got {tuple(v.shape)}")
            _check(v, (v.shape[-3], 4, 4), "path", batch)
            check_transform(v, "path")
            self.path = v

    @property
    def batch_shape(self) -> torch.Size:
        return self.T_world_ee.shape[:-2]

    @property
    def force_world(self) -> torch.Tensor:
        """``(..., 3)`` the measured force rotated into the world frame."""
        return (self.T_world_ee[..., :3, :3] @ self.wrench[..., :3, None])[..., 0]

    @property
    def dtype(self) -> torch.dtype:
        return self.T_world_ee.dtype

    @property
    def device(self) -> torch.device:
        return self.T_world_ee.device

    def to(self, dtype: torch.dtype | None = None, device: Any = None) -> ArmMeasurement:
        """A copy in ``dtype`` and/or on ``device`` (tensors and the object model alike)."""
        if device is not None:
            from .devices import resolve_device

            device = resolve_device(device)
        kw = {}
        for f in ARM_TENSORS:
            v = getattr(self, f)
            kw[f] = None if v is None else v.to(dtype=dtype or v.dtype, device=device)
        obj = self.object.to(dtype=dtype, device=device) if hasattr(self.object, "to") else None
        return replace(self, object=obj if obj is not None else self.object, **kw)

    def __getitem__(self, idx: Any) -> ArmMeasurement:
        if not self.batch_shape:
            raise IndexError("this ArmMeasurement has no batch dimension to index")
        kw = {}
        for f in ARM_TENSORS:
            v = getattr(self, f)
            kw[f] = None if v is None else v[idx]
        return replace(self, series=None, **kw)


def check_covariance(cov: torch.Tensor, name: str = "wrench_cov") -> None:
    """Raise ValueError unless ``cov (..., n, n)`` is symmetric positive definite."""
    if not torch.isfinite(cov).all():
        raise ValueError(f"{name} contains NaN or inf")
    asym = (cov - cov.transpose(-1, -2)).abs().amax() if cov.numel() else 0.0
    scale = cov.abs().amax() if cov.numel() else 1.0
    if float(asym) > 1e-9 * max(float(scale), 1e-300):
        raise ValueError(f"{name} is not symmetric (max |S - S^T| = {float(asym):.3e})")
    if cov.numel():
        eig = torch.linalg.eigvalsh(0.5 * (cov + cov.transpose(-1, -2)).double())
        if float(eig.amin()) <= 0.0:
            raise ValueError(
                f"{name} is singular or not positive definite (smallest eigenvalue "
                f"{float(eig.amin()):.3e}); a calibrated Sigma_m needs a positive variance on "
                "every axis"
            )


@dataclass
class GroundTruth:
    """Simulator ground truth of one event (or a batch of them).

    Attributes:
        T_ee_obj: ``{"poker": (..., 4, 4), "tool": (..., 4, 4)}`` true in-hand object poses.
        contact_point: ``(..., 3)`` world frame, metres.
        contact_force: ``(..., 3)`` world frame, newtons: the force the poker applies to the
            tool (the poker feels its opposite).
    """

    T_ee_obj: dict[str, torch.Tensor]
    contact_point: torch.Tensor
    contact_force: torch.Tensor

    def __post_init__(self) -> None:
        missing = set(ARMS) - set(self.T_ee_obj)
        if missing:
            raise ValueError(f"GroundTruth.T_ee_obj needs keys {ARMS}, missing {sorted(missing)}")
        for k in ARMS:
            _check(self.T_ee_obj[k], (4, 4), f"T_ee_obj[{k!r}]", None)
        _check(self.contact_point, (3,), "contact_point", None)
        _check(self.contact_force, (3,), "contact_force", None)

    def __getitem__(self, idx: Any) -> GroundTruth:
        return GroundTruth(
            {k: v[idx] for k, v in self.T_ee_obj.items()},
            self.contact_point[idx],
            self.contact_force[idx],
        )


@dataclass
class ContactEvent:
    """One touch of the poker (poking arm) on the tool (holding arm), or a batch of them.

    ``miss`` (a bool, or a bool tensor of the batch shape) is measured, not truth: the touch
    registered no contact force (the poke went through free space). A miss's wrenches are
    noise; its ``poker.path`` (the stroke) is what it tells the estimator. ``truth`` and
    ``info`` belong to the simulator and to evaluation code; estimators never read them.
    """

    poker: ArmMeasurement
    tool: ArmMeasurement
    truth: GroundTruth | None = None
    info: dict[str, Any] = field(default_factory=dict)
    miss: Any = False

    def __post_init__(self) -> None:
        for name in ARMS:
            if not isinstance(getattr(self, name), ArmMeasurement):
                raise TypeError(
                    f"ContactEvent.{name} must be an ArmMeasurement, got "
                    f"{type(getattr(self, name)).__name__}"
                )
        if self.poker.batch_shape != self.tool.batch_shape:
            raise ValueError(
                f"poker and tool measurements have different batch shapes "
                f"{tuple(self.poker.batch_shape)} and {tuple(self.tool.batch_shape)}"
            )
        if self.poker.dtype != self.tool.dtype:
            raise ValueError(
                f"ContactEvent: the poker arm's measurement has dtype {self.poker.dtype} and the "
                f"tool arm's {self.tool.dtype}; use one dtype for both (event.to(dtype=...) "
                "converts the whole event, objects included)"
            )
        if self.poker.device != self.tool.device:
            raise ValueError(
                f"ContactEvent: the poker arm's measurement is on {self.poker.device} and the "
                f"tool arm's on {self.tool.device}; use event.to(device=...)"
            )
        miss = torch.as_tensor(self.miss)
        if miss.dtype != torch.bool or (miss.dim() and miss.shape != self.batch_shape):
            raise ValueError(
                f"ContactEvent.miss must be a bool or a bool tensor of the batch shape "
                f"{tuple(self.batch_shape)}, got {self.miss!r}"
            )
        self.miss = miss.expand(self.batch_shape).clone() if self.batch_shape else bool(miss)

    @property
    def batch_shape(self) -> torch.Size:
        return self.poker.batch_shape

    def __len__(self) -> int:
        if not self.batch_shape:
            raise TypeError("a single ContactEvent has no len(); it is not a batch")
        return self.batch_shape[0]

    def __getitem__(self, idx: Any) -> ContactEvent:
        truth = None if self.truth is None else self.truth[idx]
        miss = self.miss[idx] if isinstance(self.miss, torch.Tensor) else self.miss
        return ContactEvent(self.poker[idx], self.tool[idx], truth, dict(self.info), miss)

    def to(self, dtype: torch.dtype | None = None, device: Any = None) -> ContactEvent:
        """A copy in ``dtype`` and/or on ``device``: both arms, their objects and the truth."""
        if device is not None:
            from .devices import resolve_device

            device = resolve_device(device)
        truth = self.truth
        if truth is not None:
            truth = GroundTruth(
                {k: v.to(dtype=dtype or v.dtype, device=device) for k, v in truth.T_ee_obj.items()},
                truth.contact_point.to(dtype=dtype or truth.contact_point.dtype, device=device),
                truth.contact_force.to(dtype=dtype or truth.contact_force.dtype, device=device),
            )
        return ContactEvent(
            self.poker.to(dtype, device),
            self.tool.to(dtype, device),
            truth,
            dict(self.info),
            self.miss.to(device) if isinstance(self.miss, torch.Tensor) else self.miss,
        )


def stack_events(events: list[ContactEvent], dim: int = 0) -> ContactEvent:
    """Stack events (same objects, same batch shape) into one batched event: a new batch
    dimension at ``dim`` (default 0, leading; ``dim=len(batch_shape)`` puts it after the
    events' own batch dimensions, e.g. trials x touches). Raw ``series`` are not carried, nor
    optional fields (``q``, ``tau_ext``, ``path``, ``gripper_width`` of an arm without object)
    that some event lacks, nor strokes (``path``) of different lengths. ``info``: the entries
    that every event shares, and, where the events' infos differ, ``"events"``: each event's
    remaining entries, in order (one event's metadata is not the batch's)."""
    if not events:
        raise ValueError("stack_events needs at least one event")
    shape = events[0].batch_shape
    for i, e in enumerate(events):
        if not isinstance(e, ContactEvent):
            raise TypeError(f"events[{i}] must be a ContactEvent, got {type(e).__name__}")
        if e.batch_shape != shape:
            raise ValueError(
                f"events[{i}] has batch shape {tuple(e.batch_shape)}, events[0] "
                f"{tuple(shape)}: stacked events need one batch shape"
            )
    if not 0 <= dim <= len(shape):
        raise ValueError(f"dim must be in [0, {len(shape)}], got {dim}")

    def stack_arm(arms: list[ArmMeasurement]) -> ArmMeasurement:
        a0 = arms[0]
        for a in arms[1:]:
            if a.object is not a0.object and getattr(a.object, "name", 1) != getattr(
                a0.object, "name", 2
            ):
                raise ValueError("stack_events: all events must use the same objects per arm")
        kw: dict[str, Any] = {}
        for f in ("T_world_ee", "wrench", "wrench_cov"):
            kw[f] = torch.stack([getattr(a, f) for a in arms], dim)
        for f in ("gripper_width", "q", "tau_ext", "path"):
            vals = [getattr(a, f) for a in arms]
            if any(v is None for v in vals):
                kw[f] = None  # optional fields: kept only where every event has them
            elif f == "path" and any(v.shape != vals[0].shape for v in vals):
                kw[f] = None  # strokes of different lengths are not stacked (see the docstring)
            else:
                kw[f] = torch.stack(vals, dim)
        return ArmMeasurement(object=a0.object, **kw)

    truths = [e.truth for e in events]
    truth = None
    if all(t is not None for t in truths):
        truth = GroundTruth(
            {k: torch.stack([t.T_ee_obj[k] for t in truths], dim) for k in ARMS},
            torch.stack([t.contact_point for t in truths], dim),
            torch.stack([t.contact_force for t in truths], dim),
        )
    return ContactEvent(
        stack_arm([e.poker for e in events]),
        stack_arm([e.tool for e in events]),
        truth,
        _merge_infos([e.info for e in events]),
        torch.stack([torch.as_tensor(e.miss).expand(shape) for e in events], dim),
    )


def _same(a: Any, b: Any) -> bool:
    try:
        return bool(a == b)
    except Exception:  # noqa: BLE001 - tensors, arrays: compare as JSON text instead
        return json.dumps(a, default=str) == json.dumps(b, default=str)


def _merge_infos(infos: list[dict]) -> dict:
    """The entries every info shares; the rest per event under ``"events"`` (none if equal)."""
    first = infos[0]
    shared = {k: v for k, v in first.items() if all(k in i and _same(i[k], v) for i in infos[1:])}
    if all(set(i) == set(shared) for i in infos):
        return dict(shared)
    return {**shared, "events": [{k: v for k, v in i.items() if k not in shared} for i in infos]}


# ---------------------------------------------------------------------------------------------
# the CPFGrasp setup: one arm holds an object in a known grasp, a fixed poker touches it
# ---------------------------------------------------------------------------------------------
@dataclass
class PokeTruth:
    """Ground truth of a poke event (or a batch).

    Attributes:
        contact_point: ``(..., 3)`` world frame, metres.
        contact_point_obj: ``(..., 3)`` the same point in the object's mesh frame.
        contact_force: ``(..., 3)`` world frame, newtons: the force the poker applies to the
            object.
        T_ee_obj: ``(..., 4, 4)`` the (known) grasp.
    """

    contact_point: torch.Tensor
    contact_point_obj: torch.Tensor
    contact_force: torch.Tensor
    T_ee_obj: torch.Tensor

    def __post_init__(self) -> None:
        _check(self.contact_point, (3,), "contact_point", None)
        _check(self.contact_point_obj, (3,), "contact_point_obj", None)
        _check(self.contact_force, (3,), "contact_force", None)
        _check(self.T_ee_obj, (4, 4), "T_ee_obj", None)

    def __getitem__(self, idx: Any) -> PokeTruth:
        return PokeTruth(
            self.contact_point[idx],
            self.contact_point_obj[idx],
            self.contact_force[idx],
            self.T_ee_obj[idx],
        )


@dataclass
class PokeEvent:
    """The CPFGrasp experiment: the holding arm's measurement (its ``wrench`` is the fixed
    force-torque sensor's reading carried into E, with its Sigma_m) and the ground truth.

    Attributes:
        measurement: :class:`ArmMeasurement` of the holding arm.
        truth: :class:`PokeTruth` or None.
        T_world_sensor: optional ``(..., 4, 4)`` pose of the fixed sensor's measurement frame.
        info: free-form JSON-serialisable metadata.
    """

    measurement: ArmMeasurement
    truth: PokeTruth | None = None
    T_world_sensor: torch.Tensor | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.measurement, ArmMeasurement):
            raise TypeError(
                f"PokeEvent.measurement must be an ArmMeasurement, got "
                f"{type(self.measurement).__name__}"
            )

    @property
    def batch_shape(self) -> torch.Size:
        return self.measurement.batch_shape

    def __len__(self) -> int:
        if not self.batch_shape:
            raise TypeError("a single PokeEvent has no len(); it is not a batch")
        return self.batch_shape[0]

    def __getitem__(self, idx: Any) -> PokeEvent:
        return PokeEvent(
            self.measurement[idx],
            None if self.truth is None else self.truth[idx],
            None if self.T_world_sensor is None else self.T_world_sensor[idx],
            dict(self.info),
        )


def stack_poke_events(events: list[PokeEvent]) -> PokeEvent:
    """Stack single poke events (same object) into one batched event."""
    if not events:
        raise ValueError("stack_poke_events needs at least one event")
    dummy = [ContactEvent(e.measurement, e.measurement) for e in events]
    meas = stack_events(dummy).tool
    truths = [e.truth for e in events]
    truth = None
    if all(t is not None for t in truths):
        truth = PokeTruth(
            *(torch.stack([getattr(t, f.name) for t in truths]) for f in fields(PokeTruth))
        )
    sensors = [e.T_world_sensor for e in events]
    T_s = None if any(s is None for s in sensors) else torch.stack(sensors)
    return PokeEvent(meas, truth, T_s, dict(events[0].info))


__all__ += [
    "PokeTruth",
    "PokeEvent",
    "stack_poke_events",
]

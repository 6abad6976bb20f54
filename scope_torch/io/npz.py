"""The library's own event files: contact events and poke events as ``.npz`` (layout and keys in
docs/data_format.md).

* :func:`save_events` / :func:`load_events`: a (batched) :class:`~scope_torch.events.ContactEvent`
  with its measurements, optional raw series, ground truth, miss flags and ``info`` (JSON);
* :func:`save_poke_events` / :func:`load_poke_events`: the CPFGrasp setup's
  :class:`~scope_torch.events.PokeEvent` (``kind = "poke"``);
* :func:`object_ref`: how an object is named in a file (a built-in name, else its mesh path).

Every file carries ``format_version`` (:data:`FORMAT_VERSION`); a reader refuses another.
"""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..events import ARMS, ArmMeasurement, ContactEvent, GroundTruth, PokeEvent, PokeTruth

__all__ = [
    "FORMAT_VERSION",
    "POKE_FORMAT",
    "load_events",
    "load_poke_events",
    "object_ref",
    "save_events",
    "save_poke_events",
]

FORMAT_VERSION = 1
POKE_FORMAT = "poke"


def object_ref(obj: Any) -> str:
    """How an object is named in a saved event: a built-in name, else its mesh file path."""
    name = getattr(obj, "name", None)
    mesh = (getattr(obj, "metadata", None) or {}).get("mesh")
    try:
        from ..objects import known_objects

        builtin = name in known_objects()
    except Exception:  # noqa: BLE001 - objects folder missing: fall back to the path
        builtin = False
    if builtin and (mesh is None or not Path(str(mesh)).is_absolute()):
        return str(name)
    if mesh:
        return str(Path(str(mesh)).resolve())
    if name:
        return str(name)
    raise ValueError("cannot save an event whose object has neither a name nor a mesh path")


def save_events(path: str | Path, event: ContactEvent) -> None:
    """Write a (possibly batched) event to ``.npz``; the layout is in docs/data_format.md.

    Keys: ``format_version``; per arm ``A`` in {poker, tool}: ``A/T_world_ee``, ``A/wrench``,
    ``A/wrench_cov``, ``A/gripper_width``, ``A/object`` (a built-in name or a mesh path),
    optionally ``A/q``, ``A/tau_ext`` and ``A/series/<name>``; optionally ``truth/T_ee_obj/poker``,
    ``truth/T_ee_obj/tool``, ``truth/contact_point``, ``truth/contact_force``; ``info`` (JSON).
    """
    arrays: dict[str, np.ndarray] = {"format_version": np.array(FORMAT_VERSION)}
    for arm in ARMS:
        arrays.update(_arm_arrays(arm, getattr(event, arm)))
    if event.truth is not None:
        for k in ARMS:
            arrays[f"truth/T_ee_obj/{k}"] = event.truth.T_ee_obj[k].detach().cpu().numpy()
        arrays["truth/contact_point"] = event.truth.contact_point.detach().cpu().numpy()
        arrays["truth/contact_force"] = event.truth.contact_force.detach().cpu().numpy()
    arrays["miss"] = np.asarray(torch.as_tensor(event.miss).cpu().numpy(), dtype=bool)
    arrays["info"] = np.array(json.dumps(event.info, default=str))
    np.savez_compressed(Path(path), **arrays)


def _required_width(data: dict, key: str, dtype: torch.dtype, path: Path) -> torch.Tensor:
    if key not in data:
        raise ValueError(
            f"{path}: missing key {key!r}: the measured finger opening (m) is required for an "
            "arm that holds an object (see docs/data_format.md)"
        )
    return torch.as_tensor(data[key], dtype=dtype)


def _read(path: Path) -> dict[str, np.ndarray]:
    """The arrays of the event file ``path``, checked for this library's format version."""
    if not path.exists():
        raise FileNotFoundError(f"event file not found: {path}")
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    version = int(data.get("format_version", -1))
    if version != FORMAT_VERSION:
        raise ValueError(f"{path}: format_version {version}, this library reads {FORMAT_VERSION}")
    return data


def _need_arm(data: dict, prefix: str, path: Path) -> None:
    need = [f"{prefix}/{k}" for k in ("T_world_ee", "wrench", "wrench_cov", "object")]
    missing = [k for k in need if k not in data]
    if missing:
        raise ValueError(f"{path}: missing keys {missing}")


def _arm_from(data: dict, prefix: str, obj: Any, dtype: torch.dtype, path: Path) -> ArmMeasurement:
    """The :class:`ArmMeasurement` stored under ``prefix/`` (``obj``: an already loaded model,
    else the stored reference is loaded)."""
    if obj is None:
        from ..objects import load_object

        obj = load_object(str(data[f"{prefix}/object"]))
    series = {
        k.split("/", 2)[2]: torch.as_tensor(v)
        for k, v in data.items()
        if k.startswith(f"{prefix}/series/")
    }
    t = lambda k: None if k not in data else torch.as_tensor(data[k], dtype=dtype)  # noqa: E731
    return ArmMeasurement(
        T_world_ee=t(f"{prefix}/T_world_ee"),
        wrench=t(f"{prefix}/wrench"),
        wrench_cov=t(f"{prefix}/wrench_cov"),
        object=obj,
        gripper_width=_required_width(data, f"{prefix}/gripper_width", dtype, path),
        q=t(f"{prefix}/q"),
        tau_ext=t(f"{prefix}/tau_ext"),
        series=series or None,
        path=t(f"{prefix}/path"),
    )


def load_events(
    path: str | Path, objects: dict[str, Any] | None = None, dtype: torch.dtype = torch.float64
) -> ContactEvent:
    """Read an event file written by :func:`save_events` (or by hand in the same layout).

    ``objects`` may map "poker"/"tool" to already loaded ObjectModels; otherwise the stored
    object reference is passed to :func:`scope_torch.objects.load_object`.
    """
    path = Path(path)
    data = _read(path)
    for arm in ARMS:
        _need_arm(data, arm, path)
    arms = {arm: _arm_from(data, arm, (objects or {}).get(arm), dtype, path) for arm in ARMS}
    truth = None
    if "truth/contact_point" in data:
        truth = GroundTruth(
            {k: torch.as_tensor(data[f"truth/T_ee_obj/{k}"], dtype=dtype) for k in ARMS},
            torch.as_tensor(data["truth/contact_point"], dtype=dtype),
            torch.as_tensor(data["truth/contact_force"], dtype=dtype),
        )
    info = json.loads(str(data["info"])) if "info" in data else {}
    miss = torch.as_tensor(data["miss"]) if "miss" in data else False
    return ContactEvent(arms["poker"], arms["tool"], truth, info, miss)


def _arm_arrays(prefix: str, m: ArmMeasurement) -> dict[str, np.ndarray]:
    arrays: dict[str, np.ndarray] = {}
    for f in fields(m):
        v = getattr(m, f.name)
        if f.name == "object":
            arrays[f"{prefix}/object"] = np.array(object_ref(v))
        elif f.name == "series":
            for k, s in (v or {}).items():
                arrays[f"{prefix}/series/{k}"] = torch.as_tensor(s).detach().cpu().numpy()
        elif v is not None:
            arrays[f"{prefix}/{f.name}"] = v.detach().cpu().numpy()
    return arrays


def save_poke_events(path: str | Path, event: PokeEvent) -> None:
    """Write a (possibly batched) poke event to ``.npz`` (layout in docs/data_format.md).

    Keys: ``format_version``, ``kind`` = "poke"; ``arm/T_world_ee``, ``arm/wrench``,
    ``arm/wrench_cov``, ``arm/gripper_width``, ``arm/object``, optionally ``arm/q``,
    ``arm/tau_ext``, ``arm/series/<name>``; optionally ``T_world_sensor``; optionally
    ``truth/contact_point``, ``truth/contact_point_obj``, ``truth/contact_force``,
    ``truth/T_ee_obj``; ``info`` (JSON).
    """
    arrays: dict[str, np.ndarray] = {
        "format_version": np.array(FORMAT_VERSION),
        "kind": np.array(POKE_FORMAT),
    }
    arrays.update(_arm_arrays("arm", event.measurement))
    if event.T_world_sensor is not None:
        arrays["T_world_sensor"] = event.T_world_sensor.detach().cpu().numpy()
    if event.truth is not None:
        for f in fields(PokeTruth):
            arrays[f"truth/{f.name}"] = getattr(event.truth, f.name).detach().cpu().numpy()
    arrays["info"] = np.array(json.dumps(event.info, default=str))
    np.savez_compressed(Path(path), **arrays)


def load_poke_events(
    path: str | Path, obj: Any = None, dtype: torch.dtype = torch.float64
) -> PokeEvent:
    """Read a file written by :func:`save_poke_events` (``obj``: an already loaded model)."""
    path = Path(path)
    data = _read(path)
    if str(data.get("kind", "")) != POKE_FORMAT:
        raise ValueError(f"{path} is not a poke-event file (kind {str(data.get('kind'))!r})")
    _need_arm(data, "arm", path)
    meas = _arm_from(data, "arm", obj, dtype, path)
    t = lambda k: None if k not in data else torch.as_tensor(data[k], dtype=dtype)  # noqa: E731
    truth = None
    if "truth/contact_point" in data:
        truth = PokeTruth(*(t(f"truth/{f.name}") for f in fields(PokeTruth)))
    info = json.loads(str(data["info"])) if "info" in data else {}
    return PokeEvent(meas, truth, t("T_world_sensor"), info)

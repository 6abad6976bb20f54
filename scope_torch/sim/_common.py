"""Shared plumbing of the samplers: objects, seeds, the rig's arms, inverse kinematics, options."""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import geometry as geo
from . import noise as nz

__all__ = [
    "SimulationError",
    "GRIPPER_MAX_OPENING",
    "resolve_object",
    "event_generator",
    "Arm",
    "rig_arms",
    "solve_ik",
    "ik_starts",
    "make_config",
    "load_rig_cached",
    "single_thread",
    "uniform",
    "random_rotation_small",
    "rot_z",
]

GRIPPER_MAX_OPENING = 0.08  # m, Franka Hand maximum finger opening


class SimulationError(RuntimeError):
    """The sampler could not build an event within its bounded number of tries."""


_OBJECTS: dict[Any, Any] = {}
_RIGS: dict[Any, Any] = {}


def load_rig_cached(path: str | os.PathLike | None = None):
    """:func:`scope_torch.robot.load_rig`, cached per file (path, size, mtime)."""
    from .._paths import robots_dir
    from ..robot import load_rig

    p = Path(path) if path is not None else robots_dir() / "rig.json"
    if not p.is_file():
        raise FileNotFoundError(
            f"rig file not found: {p} (the simulator needs the dual-arm rig description)"
        )
    st = p.stat()
    key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    rig = _RIGS.get(key)
    if rig is None:
        rig = _RIGS[key] = load_rig(p)
    return rig


@contextlib.contextmanager
def single_thread():
    """Run torch single-threaded inside the block, then restore the thread count.

    The sampler works on many tiny tensors (6x6 solves, 7-joint chains), which torch's intra-op
    thread pool slows down on small CPU boxes, so the sampler runs on one thread (the
    measurement: docs/results.md, "Measurements behind the code's choices").
    """
    n = torch.get_num_threads()
    if n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def resolve_object(obj: Any, role: str, check_width: bool = True):
    """An ObjectModel (float64) from a name, a mesh / metadata path, or an ObjectModel.

    Loaded objects are cached per name (or per path, size and mtime). Raises ValueError for an
    unknown name, a mesh that is not watertight (from load_object) and, when ``check_width``, an
    object whose grasp width exceeds the Franka Hand's 0.08 m opening.
    """
    from ..objects import ObjectModel, load_object

    if isinstance(obj, ObjectModel):
        model = obj if obj.dtype == torch.float64 else obj.to(dtype=torch.float64)
    else:
        if not isinstance(obj, (str, os.PathLike)):
            raise TypeError(
                f"{role} must be an object name, a mesh path or an ObjectModel, got "
                f"{type(obj).__name__}"
            )
        p = Path(obj).expanduser()
        key: Any = str(obj)
        if p.exists():
            st = p.stat()
            key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
        model = _OBJECTS.get(key)
        if model is None:
            if check_width and p.is_file():
                _precheck_width(p, role)
            model = load_object(obj, dtype=torch.float64)
            _OBJECTS[key] = model
    if check_width and model.grasp_width > GRIPPER_MAX_OPENING:
        raise ValueError(
            f"{role} object {model.name!r} is too thick to grasp: grasp width "
            f"{model.grasp_width * 1e3:.1f} mm exceeds the Franka Hand's maximum opening of "
            f"{GRIPPER_MAX_OPENING * 1e3:.0f} mm"
        )
    if role == "poker" and not bool(model.contact_region.any()):
        raise ValueError(f"poker object {model.name!r} has no contact-region surface points")
    return model


def _precheck_width(path: Path, role: str) -> None:
    """Refuse a bare mesh that is too thick for the gripper before its SDF grid is built (which
    takes long for a large mesh: docs/results.md, "Measurements behind the code's choices").
    Uses load_object's default grasp: fingers
    across the thinnest principal axis. Meshes load_object would refuse are left to it."""
    if path.suffix.lower() == ".json":
        return
    try:
        import trimesh

        from ..objects import principal_grasp_frame

        mesh = trimesh.load(str(path), force="mesh", process=True)
        if not isinstance(mesh, trimesh.Trimesh) or not mesh.is_watertight:
            return
        T = principal_grasp_frame(mesh)
        y = (np.asarray(mesh.vertices) @ T[:3, :3].T + T[:3, 3])[:, 1]
        width = float(y.max() - y.min())
    except Exception:  # noqa: BLE001 - load_object will report it properly
        return
    if width > GRIPPER_MAX_OPENING:
        raise ValueError(
            f"{role} object {path.name!r} is too thick to grasp: its thinnest extent (the "
            f"default grasp width) is {width * 1e3:.1f} mm, more than the Franka Hand's maximum "
            f"opening of {GRIPPER_MAX_OPENING * 1e3:.0f} mm"
        )


def event_generator(seed: int, index: int) -> torch.Generator:
    """The torch.Generator of event ``index`` of a batch drawn with ``seed``.

    Seeds go through numpy's SeedSequence (well-mixed, platform independent), so event i of
    ``sample_*_events(n, seed)`` is the event that ``sample_*_event(seed)`` returns for i = 0,
    and neighbouring seeds give unrelated streams.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    state = np.random.SeedSequence([int(seed), int(index)]).generate_state(1, np.uint64)[0]
    g = torch.Generator()
    g.manual_seed(int(state) & ((1 << 63) - 1))
    return g


def uniform(gen: torch.Generator, shape, lo, hi) -> torch.Tensor:
    """float64 uniform draws in [lo, hi) (broadcast)."""
    u = torch.rand(shape, generator=gen, dtype=torch.float64)
    lo = torch.as_tensor(lo, dtype=torch.float64)
    hi = torch.as_tensor(hi, dtype=torch.float64)
    return lo + (hi - lo) * u


def rot_z(a: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(a), torch.sin(a)
    o, i = torch.zeros_like(a), torch.ones_like(a)
    return torch.stack(
        (torch.stack((c, -s, o), -1), torch.stack((s, c, o), -1), torch.stack((o, o, i), -1)), -2
    )


def axis_angle(v: torch.Tensor) -> torch.Tensor:
    """Rodrigues: rotation vectors ``(..., 3)`` -> ``(..., 3, 3)``."""
    th = v.norm(dim=-1, keepdim=True)[..., None]
    K = geo.skew(v)
    eye = torch.eye(3, dtype=v.dtype).expand(K.shape)
    small = th < 1e-12
    ths = torch.where(small, torch.ones_like(th), th)
    a = torch.where(small, torch.ones_like(th), torch.sin(ths) / ths)
    b = torch.where(small, 0.5 * torch.ones_like(th), (1 - torch.cos(ths)) / ths**2)
    return eye + a * K + b * (K @ K)


def random_rotation_small(gen: torch.Generator, shape, max_angle: float) -> torch.Tensor:
    """Rotations about uniformly random axes by angles uniform in [0, max_angle]."""
    axis = torch.randn((*shape, 3), generator=gen, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    ang = uniform(gen, shape, 0.0, max_angle)
    return axis_angle(axis * ang[..., None])


@dataclass
class Arm:
    """One arm of the rig: its robot model, base pose in the world and home configuration."""

    name: str
    robot: Any
    T_world_base: torch.Tensor
    q_home: torch.Tensor
    kind: str

    @property
    def base_position(self) -> torch.Tensor:
        return self.T_world_base[:3, 3]


def _arm_entry(entry: Any) -> tuple[Any, torch.Tensor, torch.Tensor]:
    if isinstance(entry, (tuple, list)):
        robot, T, q = entry[:3]
    else:
        robot = entry.robot
        T = getattr(entry, "T_world_base", None)
        q = getattr(entry, "q_home", None)
    T = torch.as_tensor(T, dtype=torch.float64)
    q = torch.as_tensor(q, dtype=torch.float64)
    return robot, T, q


def rig_arms(rig: Any) -> dict[str, Arm]:
    """``{"tool": Arm, "poker": Arm}`` from a :func:`scope_torch.robot.load_rig` rig."""
    out = {}
    for name in ("tool", "poker"):
        if name not in rig.arms:
            raise ValueError(f"the rig has no {name!r} arm (it has {sorted(rig.arms)})")
        robot, T, q = _arm_entry(rig.arms[name])
        kind = str(getattr(robot, "name", "panda_poker" if name == "poker" else "panda"))
        kind = "panda_poker" if "poker" in kind else "panda"
        out[name] = Arm(name, robot, T, q, kind)
    return out


def solve_ik(
    arm: Arm,
    T_world_ee: torch.Tensor,
    starts: torch.Tensor,
    tol: float = 1e-9,
    limit_margin: float = 1e-3,
    max_iter: int = 100,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched multi-start IK for hand poses ``T_world_ee (B, 4, 4)``.

    ``starts (B, S, 7)`` are the initial guesses of each target (the caller draws them from the
    event's own generator, so that a solution never depends on the other targets of the batch).
    Every start is iterated by ``robot.inverse_kinematics`` (no random restarts of its own);
    among the starts that reach ``tol`` (m and rad) with every joint at least ``limit_margin``
    inside its limits, the one closest to the first start is kept. Returns ``(q (B, 7),
    ok (B,))``.
    """
    robot = arm.robot
    B, S, n = starts.shape
    T_target = geo.invert(arm.T_world_base.to(T_world_ee)) @ T_world_ee
    lo = robot.lower.to(torch.float64)
    hi = robot.upper.to(torch.float64)

    def run(rows: torch.Tensor, cols: slice) -> tuple[torch.Tensor, torch.Tensor]:
        st = starts[rows, cols]
        m, s_ = st.shape[:2]
        Tf = T_target[rows, None].expand(m, s_, 4, 4).reshape(m * s_, 4, 4)
        q, conv = robot.inverse_kinematics(
            Tf, q0=st.reshape(m * s_, n), n_restarts=0, tol=tol, max_iter=max_iter
        )
        q = q.reshape(m, s_, n).to(torch.float64)
        T = robot.forward_kinematics(q.reshape(m * s_, n)).reshape(m, s_, 4, 4)
        err = (T - T_target[rows, None]).abs().amax((-1, -2))
        ok = conv.reshape(m, s_) & (err < 10 * tol)
        ok &= ((q > lo + limit_margin) & (q < hi - limit_margin)).all(-1)
        dist = (q - starts[rows, :1]).norm(dim=-1)
        score = torch.where(ok, dist, torch.full_like(dist, float("inf")))
        best = score.argmin(-1)
        return q[torch.arange(m), best], ok.any(-1)

    # phase 1: the first start (home) alone converges for most targets, and quickly; phase 2:
    # the remaining starts for the targets it missed (rows are independent in both phases)
    rows = torch.arange(B)
    q, ok = run(rows, slice(0, 1))
    if S > 1 and not bool(ok.all()):
        miss = torch.nonzero(~ok)[:, 0]
        q2, ok2 = run(miss, slice(1, S))
        q[miss] = torch.where(ok2[:, None], q2, q[miss])
        ok[miss] = ok2
    return q, ok


def ik_starts(arm: Arm, S: int, m: int, gen: torch.Generator) -> torch.Tensor:
    """``(m, S, 7)`` IK starts for :func:`solve_ik`: the arm's home, then ``S - 1`` joint
    vectors uniform within its limits, drawn from ``gen``."""
    lo, hi = arm.robot.lower.double(), arm.robot.upper.double()
    home = arm.q_home.to(torch.float64).expand(m, 1, -1)
    if S == 1:
        return home.clone()
    rnd = lo + torch.rand(m, S - 1, len(lo), generator=gen, dtype=torch.float64) * (hi - lo)
    return torch.cat((home, rnd), 1)


_WINDOW_FIELDS = {f.name for f in fields(nz.WindowConfig)}


def make_config(cls, config, options: dict[str, Any]):
    """``config`` (or the defaults) with ``options`` applied; WindowConfig fields go to window."""
    cfg = config if config is not None else cls()
    if not isinstance(cfg, cls):
        raise TypeError(f"config must be a {cls.__name__}, got {type(cfg).__name__}")
    known = {f.name for f in fields(cls)}
    win_opts = {k: options.pop(k) for k in list(options) if k in _WINDOW_FIELDS}
    unknown = sorted(set(options) - known)
    if unknown:
        raise TypeError(
            f"unknown option(s) {unknown} for {cls.__name__}; known: "
            f"{sorted(known | _WINDOW_FIELDS)}"
        )
    cfg = replace(cfg, **options)
    if win_opts:
        cfg = replace(cfg, window=replace(cfg.window, **win_opts))
    return cfg

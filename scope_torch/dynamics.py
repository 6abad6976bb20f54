"""Batched rigid-body dynamics of a fixed-base serial arm, from its URDF inertials.

The equation of motion (the paper's Eq. 1, ``B = I``)::

    H(q) qdd + C(q, qd) qd + g(q) = tau + tau_ext

is evaluated for any leading batch of joint states, in torch, in the dtype/device of ``q``:

- ``H`` (mass matrix): composite-rigid-body algorithm (CRBA),
  ``H_jk = S_j^T I^c_max(j,k) S_k``, one batched matmul after the composite inertias.
- ``C`` (Coriolis matrix): the Christoffel-consistent factorisation of Echeandia & Wensing
  (2021), ``C = sum_i J_i^T (I_i Jdot_i + B(I_i, v_i) J_i)`` with
  ``B(I, v) = 1/2 (v x* I - I v x + (I v) x-bar*)``. It equals the Christoffel-symbol matrix
  ``C_ij = sum_k Gamma_ijk qd_k``, ``Gamma_ijk = 1/2 (dH_ij/dq_k + dH_ik/dq_j - dH_jk/dq_i)``,
  so ``Hdot - 2 C`` is skew-symmetric and ``C^T qd`` is the term the momentum observer needs
  (``pdot = tau + tau_ext + C^T qd - g``). Same matrix as pinocchio's ``computeCoriolisMatrix``.
- ``g`` (gravity torques), ``inverse_dynamics`` (recursive Newton-Euler, RNEA) and
  ``forward_dynamics`` (``qdd = H^-1 (tau - C qd - g)`` by a batched Cholesky solve).

Everything is computed in the base frame with Featherstone's spatial vectors ``[w; v]``
(angular first, about the base origin): joint ``j``'s motion subspace is
``S_j = [z_j; o_j x z_j]`` (revolute) or ``[0; z_j]`` (prismatic), body velocities are
cumulative sums of ``S_j qd_j`` and ``Sdot_j = v_j x S_j``, so every recursion is a
``cumsum`` over the joint axis and nothing loops over the batch. The only Python loop is the
forward kinematics over the n joints.

Model (fixed base, the joints of the robot's serial chain only):

- One moving body per chain joint (its child link). Every link that hangs off a body through
  fixed joints, or through joints that are not in the chain, is lumped into that body's
  inertia at a fixed pose: for the Panda, ``panda_link8`` (massless), ``panda_hand``, the two
  fingers and ``panda_ee`` (massless) are lumped into ``panda_link7``. Non-chain joints are
  locked at ``locked`` positions: the prismatic finger joints at ``gripper_width / 2`` each
  (default 0.04 m each, the fully open hand); any other non-chain joint at 0.
- Links before the first joint (``panda_link0``) do not move and are ignored.
- Joint ``<dynamics damping/friction>`` tags are ignored (as in pinocchio's RNEA): this is the
  rigid-body model only. Gravity is ``-9.81 z`` of the base frame unless ``gravity`` says
  otherwise.

Why our own RNEA/CRBA rather than ``adam-robotics`` (PyTorch backend): adam builds a
floating-base model (a 13 x 13 mass matrix for the 7-joint Panda, from which the fixed-base
block would have to be cut), fails on the prismatic finger joints of our URDF, and pulls jax
and casadi into the dependencies; pinocchio (the test oracle) has no torch backend. A
fixed-base serial chain needs about 200 lines of batched torch; it matches pinocchio to
~1e-15 relative in float64 (tests/test_dynamics.py) and costs a few milliseconds per 1000
states on one CPU core. The inertials are read straight from the URDF text in float64 (the
chain kinematics use the same float64 joint origins as :class:`~scope_torch.robot.Robot`).
"""

from __future__ import annotations

import math
import weakref
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

__all__ = [
    "DynamicsTerms",
    "RigidBodyDynamics",
    "dynamics_model",
    "GRAVITY",
]

GRAVITY = (0.0, 0.0, -9.81)


# --------------------------------------------------------------------------------------------
# URDF reading (float64)
# --------------------------------------------------------------------------------------------


def _floats(text: str | None, n: int) -> np.ndarray:
    if text is None:
        return np.zeros(n)
    v = np.array([float(t) for t in text.split()], dtype=np.float64)
    if v.shape != (n,):
        raise ValueError(f"expected {n} numbers in URDF attribute, got {text!r}")
    return v


def _rpy(rpy: np.ndarray) -> np.ndarray:
    r, p, y = rpy
    Rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    Ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    Rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _origin(elem: ET.Element | None) -> np.ndarray:
    T = np.eye(4)
    o = None if elem is None else elem.find("origin")
    if o is not None:
        T[:3, :3] = _rpy(_floats(o.get("rpy"), 3))
        T[:3, 3] = _floats(o.get("xyz"), 3)
    return T


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


@dataclass
class _Joint:
    name: str
    type: str
    parent: str
    child: str
    T: np.ndarray  # parent link -> joint frame at q = 0
    axis: np.ndarray  # unit, joint frame


@dataclass
class _Inertial:
    mass: float
    com: np.ndarray  # (3,) link frame
    I: np.ndarray  # (3, 3) about the com, link-frame axes


def _parse(text: str) -> tuple[dict[str, _Joint], dict[str, _Inertial], list[str]]:
    root = ET.fromstring(text)
    links = [ln.get("name") for ln in root.findall("link")]
    joints: dict[str, _Joint] = {}
    for j in root.findall("joint"):
        ax = j.find("axis")
        axis = np.array([1.0, 0.0, 0.0]) if ax is None else _floats(ax.get("xyz"), 3)
        n = np.linalg.norm(axis)
        child = j.find("child").get("link")
        joints[child] = _Joint(
            j.get("name"),
            j.get("type"),
            j.find("parent").get("link"),
            child,
            _origin(j),
            axis / n if n > 0 else axis,
        )
    inertials: dict[str, _Inertial] = {}
    for ln in root.findall("link"):
        el = ln.find("inertial")
        if el is None:
            continue
        m_el, i_el = el.find("mass"), el.find("inertia")
        mass = float(m_el.get("value")) if m_el is not None else 0.0
        T = _origin(el)
        I = np.zeros((3, 3))
        if i_el is not None:
            g = {k: float(i_el.get(k, 0.0)) for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
            I = np.array(
                [
                    [g["ixx"], g["ixy"], g["ixz"]],
                    [g["ixy"], g["iyy"], g["iyz"]],
                    [g["ixz"], g["iyz"], g["izz"]],
                ]
            )
        R = T[:3, :3]
        inertials[ln.get("name")] = _Inertial(mass, T[:3, 3].copy(), R @ I @ R.T)
    return joints, inertials, links


# --------------------------------------------------------------------------------------------
# spatial algebra helpers, batched; spatial vectors [w; v]
# --------------------------------------------------------------------------------------------


def _skew(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(v[..., 0])
    x, y, w = v.unbind(-1)
    return torch.stack(
        [torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)],
        -2,
    )


def _crm(v: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Motion cross product ``v x s`` for spatial motion vectors ``(..., 6)``."""
    w, u = v[..., :3], v[..., 3:]
    sw, su = s[..., :3], s[..., 3:]
    return torch.cat(
        [torch.linalg.cross(w, sw), torch.linalg.cross(w, su) + torch.linalg.cross(u, sw)], -1
    )


def _crf(v: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Force cross product ``v x* f``."""
    w, u = v[..., :3], v[..., 3:]
    n, fl = f[..., :3], f[..., 3:]
    return torch.cat(
        [torch.linalg.cross(w, n) + torch.linalg.cross(u, fl), torch.linalg.cross(w, fl)], -1
    )


def _crm_mat(v: torch.Tensor) -> torch.Tensor:
    """Matrix ``(..., 6, 6)`` of ``s -> v x s``."""
    W, U = _skew(v[..., :3]), _skew(v[..., 3:])
    Z = torch.zeros_like(W)
    return torch.cat([torch.cat([W, Z], -1), torch.cat([U, W], -1)], -2)


def _bar_mat(f: torch.Tensor) -> torch.Tensor:
    """Matrix ``(..., 6, 6)`` of ``u -> u x* f`` (the 'x-bar*' operator of f)."""
    N, F = _skew(f[..., :3]), _skew(f[..., 3:])
    Z = torch.zeros_like(N)
    return -torch.cat([torch.cat([N, F], -1), torch.cat([F, Z], -1)], -2)


def _mv(A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return (A @ x[..., None])[..., 0]


def _suffix_sum(x: torch.Tensor, dim: int) -> torch.Tensor:
    return x.flip(dim).cumsum(dim).flip(dim)


class DynamicsTerms(NamedTuple):
    """``H (..., n, n)``, ``C (..., n, n)``, ``g (..., n)`` at one batch of states."""

    H: torch.Tensor
    C: torch.Tensor
    g: torch.Tensor


class _Kin(NamedTuple):
    R: torch.Tensor  # (..., n, 3, 3) body rotations in the base frame
    p: torch.Tensor  # (..., n, 3) body origins
    S: torch.Tensor  # (..., n, 6) motion subspaces (base frame, about the base origin)
    I: torch.Tensor  # (..., n, 6, 6) spatial inertias (base frame, about the base origin)


# --------------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------------


class RigidBodyDynamics:
    """Fixed-base rigid-body dynamics of a serial chain (see the module docstring).

    Args:
        urdf: the URDF file (path) or its text.
        joint_names: the chain's actuated joints, base to tip, in the order of ``q``.
        base_link: the fixed root link of the chain.
        locked: positions of the joints that are not in the chain (rad or m), by joint name;
            prismatic finger joints default to ``gripper_width / 2``, other joints to 0.
        gripper_width: gripper opening (m) for the finger joints (default 0.08: 0.04 each).
        gravity: gravity acceleration (3,) in the base frame (m/s^2).

    All methods take ``q`` (and ``qd``, ``qdd``, ``tau``) of shape ``(..., n)`` with any
    leading batch (broadcast against each other) and return results in q's dtype/device.
    Python sequences and numpy arrays are read as float64.
    """

    def __init__(
        self,
        urdf: str | Path,
        joint_names: list[str],
        base_link: str,
        *,
        locked: dict[str, float] | None = None,
        gripper_width: float | None = None,
        gravity: Any = GRAVITY,
    ) -> None:
        text = Path(urdf).read_text() if _is_path(urdf) else str(urdf)
        joints, inertials, links = _parse(text)
        by_name = {j.name: j for j in joints.values()}
        for nm in joint_names:
            if nm not in by_name:
                raise ValueError(f"joint {nm!r} is not in the URDF")
            if by_name[nm].type not in ("revolute", "continuous", "prismatic"):
                raise ValueError(f"chain joint {nm!r} has type {by_name[nm].type!r}")
        self.joint_names = list(joint_names)
        self.n_joints = n = len(joint_names)
        self.base_link = base_link
        width = 0.08 if gripper_width is None else float(gripper_width)
        if not (math.isfinite(width) and width >= 0):
            raise ValueError(f"gripper_width must be finite and >= 0, got {gripper_width!r}")
        self.gripper_width = width
        locked = dict(locked or {})
        self.gravity = tuple(float(x) for x in np.asarray(gravity, dtype=np.float64).reshape(3))

        chain = [by_name[nm] for nm in joint_names]
        self.body_links = [j.child for j in chain]
        body_of = {j.child: k for k, j in enumerate(chain)}
        # fixed transform from each body's frame (or the base) to each link frame
        cache: dict[str, tuple[int, np.ndarray]] = {base_link: (-1, np.eye(4))}

        def locate(link: str) -> tuple[int, np.ndarray] | None:
            if link in cache:
                return cache[link]
            if link in body_of:
                cache[link] = (body_of[link], np.eye(4))
                return cache[link]
            j = joints.get(link)
            if j is None:
                return None  # a root other than base_link
            up = locate(j.parent)
            if up is None:
                return None
            T = j.T.copy()
            if j.type != "fixed":
                qv = locked.get(j.name)
                if qv is None:
                    qv = width / 2 if j.type == "prismatic" else 0.0
                if j.type == "prismatic":
                    T[:3, 3] = T[:3, 3] + T[:3, :3] @ (j.axis * qv)
                else:
                    T[:3, :3] = T[:3, :3] @ _axis_rotation(j.axis, qv)
            cache[link] = (up[0], up[1] @ T)
            return cache[link]

        # each chain joint: fixed transform from the previous body's frame to its joint frame
        T_pre = np.zeros((n, 4, 4))
        for k, j in enumerate(chain):
            up = locate(j.parent)
            if up is None or up[0] != k - 1:
                raise ValueError(
                    f"joint {j.name!r} does not follow {joint_names[k - 1] if k else base_link!r}"
                    " in the URDF tree: the joints must form a serial chain from base_link"
                )
            T_pre[k] = up[1] @ j.T
        # every link reachable from the base: its body (-1: the base) and fixed pose in it
        self.link_body: dict[str, int] = {}
        self.link_T: dict[str, np.ndarray] = {}
        for link in links:
            loc = locate(link)
            if loc is not None:
                self.link_body[link], self.link_T[link] = loc[0], loc[1].copy()
        # lumped inertials per body (about the body origin): mass, first moment, inertia
        mass = np.zeros(n)
        mcom = np.zeros((n, 3))
        I_o = np.zeros((n, 3, 3))
        self.lumped: dict[str, list[str]] = {b: [] for b in self.body_links}
        for link, inert in inertials.items():
            loc = locate(link)
            if loc is None or loc[0] < 0 or inert.mass == 0.0 and not inert.I.any():
                continue
            k, T = loc
            R, p = T[:3, :3], T[:3, 3]
            c = R @ inert.com + p
            Ic = R @ inert.I @ R.T
            mass[k] += inert.mass
            mcom[k] += inert.mass * c
            I_o[k] += Ic + inert.mass * (c @ c * np.eye(3) - np.outer(c, c))
            self.lumped[self.body_links[k]].append(link)
        com = np.where(mass[:, None] > 0, mcom / np.maximum(mass, 1e-300)[:, None], 0.0)
        I_com = I_o - mass[:, None, None] * (
            np.einsum("ki,ki->k", com, com)[:, None, None] * np.eye(3)
            - np.einsum("ki,kj->kij", com, com)
        )
        self._np = {
            "T_pre": T_pre,
            "axis": np.stack([j.axis for j in chain]),
            "prismatic": np.array([j.type == "prismatic" for j in chain]),
            "mass": mass,
            "com": com,
            "I_com": I_com,
        }
        self._consts: dict[tuple[torch.dtype, str], dict[str, torch.Tensor]] = {}

    def moving_links(self) -> list[str]:
        """Links that move with some joint of the chain (body index >= 0)."""
        return [ln for ln, b in self.link_body.items() if b >= 0]

    # ---- constants --------------------------------------------------------------------

    @property
    def masses(self) -> torch.Tensor:
        """(n,) lumped body masses (kg), float64."""
        return torch.tensor(self._np["mass"])

    def _c(self, dtype: torch.dtype, device: torch.device) -> dict[str, torch.Tensor]:
        key = (dtype, str(device))
        if key not in self._consts:
            c = {
                k: torch.as_tensor(v).to(
                    device=device, dtype=torch.bool if v.dtype == bool else dtype
                )
                for k, v in self._np.items()
            }
            c["a0"] = -torch.tensor(self.gravity, dtype=dtype, device=device)
            self._consts[key] = c
        return self._consts[key]

    # ---- inputs -----------------------------------------------------------------------

    def _as(self, x: Any, name: str, ref: torch.Tensor | None = None) -> torch.Tensor:
        if isinstance(x, torch.Tensor):
            t = x if x.is_floating_point() else x.to(torch.float64)
            if ref is not None and (t.dtype != ref.dtype or t.device != ref.device):
                raise ValueError(
                    f"{name} has dtype {t.dtype} on {t.device} but q has {ref.dtype} on "
                    f"{ref.device}; convert one of them"
                )
        else:
            t = torch.as_tensor(np.asarray(x, dtype=np.float64))
            if ref is not None:
                t = t.to(dtype=ref.dtype, device=ref.device)
        if t.ndim == 0 or t.shape[-1] != self.n_joints:
            raise ValueError(
                f"{name} must have shape (..., {self.n_joints}); got shape {tuple(t.shape)}"
            )
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} contains NaN or inf")
        return t

    def _inputs(self, q: Any, **others: Any) -> list[torch.Tensor]:
        qt = self._as(q, "q")
        ts = [qt] + [self._as(v, k, qt) for k, v in others.items()]
        try:
            batch = torch.broadcast_shapes(*(t.shape[:-1] for t in ts))
        except RuntimeError as exc:
            names = ", ".join(["q", *others])
            raise ValueError(f"batch shapes of {names} do not broadcast: {exc}") from None
        return [t.expand(*batch, self.n_joints) for t in ts]

    # ---- kinematics -------------------------------------------------------------------

    def _kinematics(self, q: torch.Tensor) -> _Kin:
        c = self._c(q.dtype, q.device)
        batch = q.shape[:-1]
        Rs, ps = [], []
        R = torch.eye(3, dtype=q.dtype, device=q.device).expand(*batch, 3, 3)
        p = torch.zeros(*batch, 3, dtype=q.dtype, device=q.device)
        K = _skew(c["axis"])  # (n, 3, 3)
        K2 = K @ K
        eye = torch.eye(3, dtype=q.dtype, device=q.device)
        for k in range(self.n_joints):
            Tp = c["T_pre"][k]
            p = p + _mv(R, Tp[:3, 3])
            R = R @ Tp[:3, :3]
            qk = q[..., k, None, None]
            if bool(c["prismatic"][k]):
                p = p + _mv(R, c["axis"][k] * q[..., k, None])
            else:
                R = R @ (eye + torch.sin(qk) * K[k] + (1 - torch.cos(qk)) * K2[k])
            Rs.append(R)
            ps.append(p)
        R = torch.stack(Rs, -3)
        p = torch.stack(ps, -2)
        z = _mv(R, c["axis"])  # (..., n, 3) joint axes in the base frame
        rev = torch.linalg.cross(p, z)
        pri = c["prismatic"][:, None]
        S = torch.where(
            pri,
            torch.cat([torch.zeros_like(z), z], -1),
            torch.cat([z, rev], -1),
        )
        # spatial inertias about the base origin, base-frame axes
        m = c["mass"][:, None, None]
        cw = _mv(R, c["com"]) + p  # (..., n, 3)
        Icw = R @ c["I_com"] @ R.transpose(-1, -2)
        cx = _skew(cw)
        top = torch.cat([Icw + m * (cx @ cx.transpose(-1, -2)), m * cx], -1)
        eye3 = eye.expand_as(cx)
        bot = torch.cat([m * cx.transpose(-1, -2), m * eye3], -1)
        I = torch.cat([top, bot], -2)
        return _Kin(R, p, S, I)

    @staticmethod
    def _velocities(kin: _Kin, qd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        v = (kin.S * qd[..., None]).cumsum(-2)  # (..., n, 6) body spatial velocities
        Sd = _crm(v, kin.S)  # Sdot_j = v_j x S_j
        return v, Sd

    # ---- dynamics terms ---------------------------------------------------------------

    @staticmethod
    def _H(kin: _Kin, Ic: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        M = _mv(Ic.transpose(-1, -2), kin.S)  # (..., n, 6) rows S_j^T Ic_j
        P = M @ kin.S.transpose(-1, -2)  # P_jk = S_j^T Ic_j S_k
        low = torch.tril(P)
        return low + torch.tril(P, -1).transpose(-1, -2), M

    def _C(self, kin: _Kin, Ic: torch.Tensor, M: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        v, Sd = self._velocities(kin, qd)
        Iv = _mv(kin.I, v)
        B = 0.5 * (-_crm_mat(v).transpose(-1, -2) @ kin.I - kin.I @ _crm_mat(v) + _bar_mat(Iv))
        Bc = _suffix_sum(B, -3)
        N = _mv(Bc.transpose(-1, -2), kin.S)  # rows S_j^T Bc_j
        low = M @ Sd.transpose(-1, -2) + N @ kin.S.transpose(-1, -2)  # (j >= k)
        Q = _mv(Ic, Sd) + _mv(Bc, kin.S)  # Q_k = Ic_k Sdot_k + Bc_k S_k
        up = kin.S @ Q.transpose(-1, -2)  # (j < k): S_j^T Q_k
        return torch.tril(low) + torch.triu(up, 1)

    def _g(self, kin: _Kin, M: torch.Tensor) -> torch.Tensor:
        a0 = self._c(M.dtype, M.device)["a0"]
        return M[..., 3:] @ a0  # S_j^T Ic_j [0; -gravity]

    def terms(self, q: Any, qd: Any) -> DynamicsTerms:
        """``H``, ``C`` and ``g`` from one kinematics pass (what the observer needs)."""
        q, qd = self._inputs(q, qd=qd)
        kin = self._kinematics(q)
        Ic = _suffix_sum(kin.I, -3)
        H, M = self._H(kin, Ic)
        return DynamicsTerms(H, self._C(kin, Ic, M, qd), self._g(kin, M))

    def mass_matrix(self, q: Any) -> torch.Tensor:
        """Joint-space inertia matrix ``H(q)`` (..., n, n), symmetric positive definite."""
        (q,) = self._inputs(q)
        kin = self._kinematics(q)
        return self._H(kin, _suffix_sum(kin.I, -3))[0]

    def coriolis_matrix(self, q: Any, qd: Any) -> torch.Tensor:
        """Christoffel Coriolis matrix ``C(q, qd)`` (..., n, n): ``C qd`` is the Coriolis and
        centrifugal torque and ``Hdot - 2C`` is skew-symmetric."""
        q, qd = self._inputs(q, qd=qd)
        kin = self._kinematics(q)
        Ic = _suffix_sum(kin.I, -3)
        _, M = self._H(kin, Ic)
        return self._C(kin, Ic, M, qd)

    def gravity_torques(self, q: Any) -> torch.Tensor:
        """``g(q)`` (..., n): the joint torques that hold the arm still against gravity."""
        (q,) = self._inputs(q)
        kin = self._kinematics(q)
        M = _mv(_suffix_sum(kin.I, -3).transpose(-1, -2), kin.S)
        return self._g(kin, M)

    def _rnea(
        self, kin: _Kin, qd: torch.Tensor, qdd: torch.Tensor, gravity: bool = True
    ) -> torch.Tensor:
        v, Sd = self._velocities(kin, qd)
        a = (kin.S * qdd[..., None] + Sd * qd[..., None]).cumsum(-2)
        if gravity:
            a0 = self._c(qd.dtype, qd.device)["a0"]
            a = a + torch.cat([torch.zeros_like(a0), a0])
        f = _mv(kin.I, a) + _crf(v, _mv(kin.I, v))
        return (kin.S * _suffix_sum(f, -2)).sum(-1)

    def inverse_dynamics(self, q: Any, qd: Any, qdd: Any) -> torch.Tensor:
        """RNEA: ``tau = H qdd + C qd + g`` (..., n), no external load."""
        q, qd, qdd = self._inputs(q, qd=qd, qdd=qdd)
        return self._rnea(self._kinematics(q), qd, qdd)

    def nonlinear_effects(self, q: Any, qd: Any) -> torch.Tensor:
        """``C qd + g`` (..., n) (RNEA with zero acceleration)."""
        q, qd = self._inputs(q, qd=qd)
        return self._rnea(self._kinematics(q), qd, torch.zeros_like(qd))

    def forward_dynamics(self, q: Any, qd: Any, tau: Any) -> torch.Tensor:
        """``qdd = H^-1 (tau - C qd - g)`` (..., n) (Cholesky solve)."""
        q, qd, tau = self._inputs(q, qd=qd, tau=tau)
        kin = self._kinematics(q)
        H = self._H(kin, _suffix_sum(kin.I, -3))[0]
        rhs = tau - self._rnea(kin, qd, torch.zeros_like(qd))
        L = torch.linalg.cholesky(H)
        return torch.cholesky_solve(rhs[..., None], L)[..., 0]

    def momentum(self, q: Any, qd: Any) -> torch.Tensor:
        """Generalised momentum ``p = H qd`` (..., n)."""
        return _mv(self.mass_matrix(q), self._inputs(q, qd=qd)[1])

    def kinetic_energy(self, q: Any, qd: Any) -> torch.Tensor:
        """``1/2 qd^T H qd`` (...)."""
        q, qd = self._inputs(q, qd=qd)
        return 0.5 * (qd * _mv(self.mass_matrix(q), qd)).sum(-1)

    def potential_energy(self, q: Any) -> torch.Tensor:
        """``-sum_i m_i gravity . c_i`` (...) with c_i the body centres of mass (base frame)."""
        (q,) = self._inputs(q)
        c = self._c(q.dtype, q.device)
        kin = self._kinematics(q)
        cw = _mv(kin.R, c["com"]) + kin.p
        return (c["mass"] * (cw @ c["a0"])).sum(-1)

    def _link(self, link: str) -> tuple[int, np.ndarray]:
        if link not in self.link_body:
            raise ValueError(f"unknown link {link!r}; links: {', '.join(self.link_body)}")
        return self.link_body[link], self.link_T[link]

    def link_pose(self, q: Any, link: str) -> torch.Tensor:
        """Pose ``(..., 4, 4)`` of a link in the base frame (non-chain joints locked)."""
        (q,) = self._inputs(q)
        body, T = self._link(link)
        Tl = torch.as_tensor(T).to(dtype=q.dtype, device=q.device)
        if body < 0:
            return Tl.expand(*q.shape[:-1], 4, 4)
        kin = self._kinematics(q)
        Tb = torch.zeros(*q.shape[:-1], 4, 4, dtype=q.dtype, device=q.device)
        Tb[..., :3, :3] = kin.R[..., body, :, :]
        Tb[..., :3, 3] = kin.p[..., body, :]
        Tb[..., 3, 3] = 1.0
        return Tb @ Tl

    def point_jacobian(self, q: Any, link: str, point: Any) -> torch.Tensor:
        """Position Jacobian ``(..., 3, n)`` (base frame) of a point fixed to ``link``, given in
        that link's frame (m): ``v_point = J qd``. Contact torques are ``J^T f``."""
        (q,) = self._inputs(q)
        body, T = self._link(link)
        pt = (
            torch.as_tensor(np.asarray(point, dtype=np.float64))
            if not isinstance(point, torch.Tensor)
            else point
        )
        pt = pt.to(dtype=q.dtype, device=q.device)
        if pt.shape[-1:] != (3,):
            raise ValueError(f"point must have shape (..., 3), got {tuple(pt.shape)}")
        kin = self._kinematics(q)
        c = self._c(q.dtype, q.device)
        Tl = torch.as_tensor(T).to(dtype=q.dtype, device=q.device)
        pl = _mv(Tl[:3, :3], pt) + Tl[:3, 3]
        if body < 0:
            x = pl
        else:
            x = _mv(kin.R[..., body, :, :], pl) + kin.p[..., body, :]
        z = _mv(kin.R, c["axis"])  # (..., n, 3)
        x, z = torch.broadcast_tensors(x[..., None, :], z)
        cols = torch.where(c["prismatic"][:, None], z, torch.linalg.cross(z, x - kin.p))
        mask = (torch.arange(self.n_joints, device=q.device) <= body).to(q.dtype)
        return (cols * mask[:, None]).transpose(-1, -2)

    def joint_frames(self, q: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """Joint axes ``z (..., n, 3)`` and origins ``o (..., n, 3)`` in the base frame."""
        (q,) = self._inputs(q)
        kin = self._kinematics(q)
        c = self._c(q.dtype, q.device)
        return _mv(kin.R, c["axis"]), kin.p


def _is_path(x: Any) -> bool:
    if isinstance(x, Path):
        return True
    s = str(x)
    return "<robot" not in s and len(s) < 4096


_MODELS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def dynamics_model(
    robot: Any, gripper_width: float | None = None, gravity: Any = GRAVITY
) -> RigidBodyDynamics:
    """The :class:`RigidBodyDynamics` of a :class:`~scope_torch.robot.Robot` (cached per robot,
    gripper width and gravity). ``gripper_width`` (m) locks the two finger joints at half of it
    each (default 0.08: fully open)."""
    key = (
        None if gripper_width is None else float(gripper_width),
        tuple(float(x) for x in np.asarray(gravity, dtype=np.float64).reshape(3)),
    )
    per = _MODELS.setdefault(robot, {})
    if key not in per:
        per[key] = RigidBodyDynamics(
            robot.urdf_path,
            list(robot.joint_names),
            robot.base_link,
            gripper_width=gripper_width,
            gravity=gravity,
        )
    return per[key]

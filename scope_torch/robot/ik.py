"""Batched damped-least-squares inverse kinematics and the pose error it drives to zero.

:meth:`Robot.inverse_kinematics <scope_torch.robot.Robot.inverse_kinematics>` calls
:func:`inverse_kinematics` here; the functions take the robot as their first argument and use
only its kinematics (the package-internal ``Robot._fk_jac_flat``: pose and Jacobian of a flat
batch, without the per-call input checks), its joint limits and its dtype.

Where :mod:`scope_torch.fast` is enabled, the iterations of every row run in one fused C++ call
(``dls_ik``: the same step, stop rule and clamping on the serial chain's offsets and axes, as
pytorch-kinematics composes them) instead of ~20 small tensor ops per iteration; the eager
loop below stays the reference and the fallback (CUDA, gradients, no compiler), and the two
agree to rounding (tests/test_robot.py).
"""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np
import torch

from .. import fast

__all__ = ["inverse_kinematics", "pose_error", "rotation_log"]


def rotation_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation vector (..., 3) of rotation matrices (..., 3, 3), angle in [0, pi]
    (through pytorch-kinematics' quaternion conversions)."""
    from pytorch_kinematics.transforms import rotation_conversions as rc

    quat = rc.matrix_to_quaternion(R)
    quat = torch.where(quat[..., :1] < 0, -quat, quat)
    return rc.quaternion_to_axis_angle(quat)


def pose_error(T_target: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """Pose error (..., 6) ``[p_target - p; log(R_target R^T)]``, both parts in the frame the
    poses are expressed in (metres, radians): the twist that moves ``T`` onto ``T_target``."""
    dp = T_target[..., :3, 3] - T[..., :3, 3]
    dr = rotation_log(T_target[..., :3, :3] @ T[..., :3, :3].transpose(-1, -2))
    return torch.cat([dp, dr], dim=-1)


def inverse_kinematics(
    robot: Any,
    T_target: Any,
    q0: Any = None,
    max_iter: int = 100,
    tol: float | None = None,
    n_restarts: int = 15,
    generator: torch.Generator | None = None,
    damping: float = 1e-6,
    max_step: float = 0.5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched damped-least-squares IK for ee poses in the base frame, within joint limits.

    Every target is first iterated from ``q0`` (or the middle of the joint ranges when
    ``q0`` is None), so that solutions stay continuous with the seed. Targets that do not
    converge are then retried in parallel from ``n_restarts`` joint vectors drawn uniformly
    within the limits from ``generator``. Each step is
    ``dq = J^T (J J^T + lambda^2 I)^-1 e`` with ``e`` the pose error
    ``[dp; log(R_t R^T)]`` (base frame), ``lambda^2 = damping + 0.01 |e|^2``,
    scaled so that no joint moves more than ``max_step`` rad, followed by clamping to the
    joint limits. A start has converged when the position error < tol (m) and the
    rotation error < tol (rad). Among converged restarts the one closest to the seed is
    returned; a target that nothing solves gets the smallest-error joint vector found.
    All batch elements are iterated together (converged ones drop out); there is no
    Python loop over the batch.

    Args:
        T_target: (..., 4, 4) target poses T_base_ee.
        q0: (n,) or (..., n) initial guess (rad), clamped to the limits.
        max_iter: iterations per phase (converged rows stop early).
        tol: default 1e-9 for float64, 1e-4 for float32 (m and rad).
        n_restarts: extra random starts per target.
        generator: torch.Generator for the random starts (reproducible).
        damping: base lambda^2 of the DLS step.
        max_step: largest joint step per iteration (rad).
    Returns:
        q (..., n) within the limits, converged (...,) bool.
    """
    if isinstance(T_target, torch.Tensor):
        Tt = T_target if T_target.is_floating_point() else T_target.to(robot.dtype)
    else:
        Tt = torch.as_tensor(np.asarray(T_target, dtype=np.float64)).to(robot.dtype)
    if Tt.ndim < 2 or Tt.shape[-2:] != (4, 4):
        raise ValueError(f"T_target must have shape (..., 4, 4); got shape {tuple(Tt.shape)}")
    if not bool(torch.isfinite(Tt).all()):
        raise ValueError("T_target contains NaN or inf")
    dtype, device = Tt.dtype, Tt.device
    batch = Tt.shape[:-2]
    N = int(np.prod(batch)) if len(batch) else 1
    n = robot.n_joints
    if tol is None:
        tol = 1e-9 if dtype == torch.float64 else 1e-4
    lo = robot.lower.to(dtype=dtype, device=device)
    hi = robot.upper.to(dtype=dtype, device=device)
    if q0 is None:
        start0 = ((lo + hi) / 2).expand(N, n)
    else:
        # q0 is only a starting guess: it is read in the targets' dtype/device
        q0t = robot.joint_tensor(q0, "q0", check_limits=False).to(dtype=dtype, device=device)
        start0 = torch.broadcast_to(q0t, (*batch, n)).reshape(N, n)
        start0 = torch.minimum(torch.maximum(start0, lo), hi)
    R_ = max(int(n_restarts), 0)
    # all random starts are drawn up front, so results do not depend on which targets
    # needed them (reproducible for a given generator state)
    if R_ > 0:
        gdev = generator.device if generator is not None else device
        u = torch.rand(N, R_, n, generator=generator, dtype=dtype, device=gdev).to(device)
        restarts = lo + u * (hi - lo)
    Tf = Tt.reshape(N, 4, 4)
    with torch.no_grad():
        # phase 1: from q0 for every target (keeps solutions continuous with q0)
        q, ok, err = _dls(robot, start0, Tf, lo, hi, tol, max_iter, damping, max_step)
        failed = torch.nonzero(~ok).flatten()
        if R_ > 0 and failed.numel() > 0:
            # phase 2: random restarts, only for the targets phase 1 did not solve
            F = failed.numel()
            qr = restarts[failed].reshape(F * R_, n)
            Tr = Tf[failed][:, None].expand(F, R_, 4, 4).reshape(F * R_, 4, 4)
            qr, okr, errr = _dls(robot, qr, Tr, lo, hi, tol, max_iter, damping, max_step)
            qr, okr, errr = qr.reshape(F, R_, n), okr.reshape(F, R_), errr.reshape(F, R_)
            dist = (qr - start0[failed][:, None, :]).norm(dim=-1)
            score = torch.where(okr, dist, errr + 1e6)  # converged first, nearest to q0
            best = score.argmin(dim=1)
            rows = torch.arange(F, device=device)
            q_r, ok_r, err_r = qr[rows, best], okr[rows, best], errr[rows, best]
            better = ok_r | (err_r < err[failed])
            q[failed] = torch.where(better[:, None], q_r, q[failed])
            ok[failed] = ok_r
    return q.reshape(*batch, n), ok.reshape(batch)


_CHAIN_ARRAYS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _chain_arrays(robot: Any, dtype: torch.dtype) -> tuple[torch.Tensor, ...] | None:
    """The serial chain as the kernel reads it: ``(offsets (F, 4, 4), axes (F, 3), types (F,),
    joint index (F,))`` of the frames from the base to the ee, in ``dtype`` on the CPU
    (cached per chain); None where the chain is not one the kernel handles."""
    chain = robot._chain(dtype, "cpu")
    got = _CHAIN_ARRAYS.get(chain)
    if got is None:
        kinds = {"fixed": 0, "revolute": 1, "prismatic": 2}
        frames = chain._serial_frames
        offs, axes, types, qi = [], [], [], []
        names = []
        for f in frames:
            jt = kinds.get(f.joint.joint_type)
            if jt is None:
                _CHAIN_ARRAYS[chain] = ()
                return None
            offs.append(chain._static_offsets[chain.frame_to_idx[f.name]])
            ax = f.joint.axis if f.joint.axis is not None else torch.zeros(3)
            axes.append(torch.as_tensor(ax, dtype=dtype).reshape(3))
            types.append(jt)
            qi.append(len(names) if jt else -1)
            if jt:
                names.append(f.joint.name)
        if names != list(robot.joint_names) or len(names) > 16:
            got = ()
        else:
            got = (
                torch.stack(offs).to(dtype).contiguous(),
                torch.stack(axes).contiguous(),
                torch.tensor(types, dtype=torch.long),
                torch.tensor(qi, dtype=torch.long),
            )
        _CHAIN_ARRAYS[chain] = got
    return got or None


def _use_kernel(q: torch.Tensor, Tf: torch.Tensor) -> bool:
    return (
        q.device.type == "cpu"
        and q.dtype in (torch.float32, torch.float64)
        and Tf.dtype == q.dtype
        and not (q.requires_grad or Tf.requires_grad)
        and fast.enabled()
    )


def _dls(
    robot: Any,
    q: torch.Tensor,
    Tf: torch.Tensor,
    lo: torch.Tensor,
    hi: torch.Tensor,
    tol: float,
    max_iter: int,
    damping: float,
    max_step: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Clamped damped-least-squares iterations on rows q (M, n) towards Tf (M, 4, 4): the
    fused kernel where it can run, else eagerly, converged rows frozen and dropped from later
    iterations. Returns q, converged (M,) and the final error norm (M,)."""
    if _use_kernel(q, Tf):
        arrays = _chain_arrays(robot, q.dtype)
        if arrays is not None:
            q_, ok, err = fast.call(
                "dls_ik",
                q.contiguous(),
                Tf.contiguous(),
                lo.to(q).contiguous(),
                hi.to(q).contiguous(),
                *arrays,
                float(tol),
                int(max_iter),
                float(damping),
                float(max_step),
            )
            return q_, ok, err
    q = q.clone()
    done = torch.zeros(q.shape[0], dtype=torch.bool, device=q.device)
    eye6 = torch.eye(6, dtype=q.dtype, device=q.device)
    for _ in range(max_iter):
        idx = torch.nonzero(~done).flatten()
        if idx.numel() == 0:
            break
        qa = q[idx]
        T, J = robot._fk_jac_flat(qa)
        e = pose_error(Tf[idx], T)
        d = (e[:, :3].norm(dim=-1) < tol) & (e[:, 3:].norm(dim=-1) < tol)
        done[idx] = d
        lam2 = damping + 0.01 * (e * e).sum(-1)
        A = J @ J.transpose(-1, -2) + lam2[:, None, None] * eye6
        dq = (J.transpose(-1, -2) @ torch.linalg.solve(A, e[..., None]))[..., 0]
        scale = (max_step / dq.abs().amax(-1).clamp_min(1e-30)).clamp(max=1.0)
        q_new = torch.minimum(torch.maximum(qa + scale[:, None] * dq, lo), hi)
        q[idx] = torch.where(d[:, None], qa, q_new)
    T, _ = robot._fk_jac_flat(q)
    e = pose_error(Tf, T)
    ep, er = e[:, :3].norm(dim=-1), e[:, 3:].norm(dim=-1)
    return q, (ep < tol) & (er < tol), ep + er

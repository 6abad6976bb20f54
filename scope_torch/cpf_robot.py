"""The original contact particle filter (Manuelli & Tedrake 2016): a contact on the robot's own
links, located from the residual joint torques ``gamma`` of the momentum observer.

Measurement model (the paper's CPF QP): a point contact at surface point ``r`` (outward normal
``n``, on the link moved by joints ``1..k``) pushes with a force ``f = R_c E alpha`` from the
polyhedral friction cone (``E``: :func:`~scope_torch.cone.friction_cone_edges`, contact frame z
= ``n``, so the force points into the link), and produces ``tau = J_v(r)^T f`` with ``J_v(r)``
the point's position Jacobian (columns ``z_j x (r - o_j)`` for ``j <= k``, zero after). The
particle's cost is

    QP(gamma | r) = min_{alpha >= 0} (gamma - G E alpha)^T Sigma^-1 (gamma - G E alpha),
    G = J_v^T R_c

with ``Sigma = diag(sigma_tau^2)`` the joint-torque noise. ``G`` is ``(n, 3)``, so
this is again a projection onto a 3-D cone in the metric ``G^T Sigma^-1 G``: solved exactly and
in batch by :func:`~scope_torch.cone.cone_nnls`. ``log p = spread * QP / qp_scale`` (the
authors' -0.5 and 10), normalised with logsumexp.

Measurements: :meth:`RobotCPF.run` takes one residual vector per trial (one sample, or the
bias-corrected mean of a steady-contact window, :func:`~scope_torch.observer.window_residual`,
with its predicted std as ``sigma_tau``) and makes ``n_steps`` updates with it (the paper's
Alg. 1); :meth:`RobotCPF.run_series` takes the window's samples ``(..., T, n)`` and makes one
update per sample (the CPF of Manuelli & Tedrake as a filter over time). ``gain_std`` adds a
relative (gain / model) error that no steady-window calibration sees. docs/proprioception.md
compares the three measurement models of the evaluation
(:func:`scope_torch.experiments.robot_cpf.run`; its trials come from
:mod:`scope_torch.sim.link_contacts`).

Surface: deterministic samples (~3 mm apart) with outward normals on every collision
primitive of the moving links (capsules, cylinders, boxes, spheres;
:meth:`Robot.surface <scope_torch.robot.Robot.surface>`, :mod:`scope_torch.robot.surfaces`),
stored in the frame of the body that moves them (the hand and the fingers, at a fixed gripper
width, belong to link 7's body). Samples buried inside another primitive of the same body are
dropped once; at run time, samples buried inside another body's primitive at the trial's
``q`` (the overlapping capsules at the joints, the base box) are masked out, so particles live on
the outer surface of the arm.

Motion model: a uniform step in a +-``step_size`` box (default 1 cm) in the base frame, then a
snap to the nearest valid surface sample of *any* link, so particles cross between links. The
nearest-sample lookup is a hash grid built per trial (cell >= sqrt(3) * step_size, the largest
distance to the nearest sample, so the 27 neighbouring cells hold the exact answer), batched over
trials and particles with ragged candidate lists (no Python loop over either).

Initialisation: ``n_init`` samples drawn uniformly over the valid surface are scored once and
low-variance resampled down to ``n_particles`` (a cheap first sweep over the whole arm); then
``n_steps - 1`` rounds of resample, move, score. The loop is the shared
:class:`~scope_torch.particle_filter.ContactParticleFilter` (CPFGrasp's too) with this module's
joint-torque model (``_JointTorqueModel``), scoring before its first move.

Observability (report per link): a contact on the link moved by joints ``1..k`` is seen by
``k`` torques only. A pure force has 5 degrees of freedom (its line of action and magnitude), so
with ``k >= 5`` (``panda_link5`` ... ``panda_link7``, the hand, the fingers) the line of action
is determined and the cone picks its entry point; on ``panda_link4`` a one-parameter family of
lines explains the torques, on ``panda_link3`` a two-parameter family, and ``panda_link1`` /
``panda_link2`` contacts are hopeless with a single contact model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .cone import cone_nnls, friction_cone_edges
from .cpf import NoContactError
from .particle_filter import ContactParticleFilter
from .robot.surfaces import contact_jacobians

__all__ = [
    "RobotCPF",
    "RobotCPFConfig",
    "RobotCPFDraws",
    "RobotContactBelief",
    "TrialGrid",
]

# --------------------------------------------------------------------------------------------
# nearest-sample lookup: a hash grid per trial
# --------------------------------------------------------------------------------------------


_OFFSETS = torch.tensor(
    [[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], dtype=torch.long
)


class TrialGrid:
    """Exact nearest valid sample within ``cell`` of a query, for a batch of trials.

    Args:
        X: ``(B, S, 3)`` sample points per trial; valid: ``(B, S)`` which ones may be returned;
        cell: grid cell size; any query with a valid sample within ``cell`` gets the exact
            nearest valid sample (ties: the lowest index).
    """

    def __init__(self, X: torch.Tensor, valid: torch.Tensor, cell: float) -> None:
        B, S, _ = X.shape
        self.X, self.cell, self.B, self.S = X, float(cell), B, S
        big = torch.tensor(torch.finfo(X.dtype).max, dtype=X.dtype, device=X.device)
        lo = torch.where(valid[..., None], X, big).amin(1) - self.cell  # (B, 3)
        self.lo = torch.where(torch.isfinite(lo) & (lo < big / 2), lo, torch.zeros_like(lo))
        ijk = torch.floor((X - self.lo[:, None]) / self.cell).long().clamp(min=0)
        vijk = ijk[valid]
        self.dims = (vijk.amax(0) + 2) if vijk.numel() else torch.ones(3, dtype=torch.long)
        d0, d1, d2 = (int(v) for v in self.dims)
        if B * d0 * d1 * d2 > 2**62:
            raise ValueError("hash grid too large: check the sample coordinates")
        b = torch.arange(B, device=X.device)[:, None]
        key = ((b * d0 + ijk[..., 0]) * d1 + ijk[..., 1]) * d2 + ijk[..., 2]
        key = torch.where(valid, key, torch.full_like(key, B * d0 * d1 * d2))
        self.skey, self.order = torch.sort(key.reshape(-1))

    def query(self, x: torch.Tensor, chunk: int = 4096) -> tuple[torch.Tensor, torch.Tensor]:
        """``x (B, N, 3)`` -> (sample index (B, N), found (B, N) bool)."""
        B, N, _ = x.shape
        tb = torch.arange(B, device=x.device).repeat_interleave(N)
        idx, found = self.query_points(tb, x.reshape(B * N, 3), chunk)
        return idx.reshape(B, N), found.reshape(B, N)

    def query_points(
        self, trial: torch.Tensor, x: torch.Tensor, chunk: int = 4096
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Points ``x (M, 3)`` of trials ``trial (M,)`` -> (sample index (M,), found (M,))."""
        M = x.shape[0]
        d0, d1, d2 = (int(v) for v in self.dims)
        cell = torch.floor((x - self.lo[trial]) / self.cell).long()
        nb = cell[:, None, :] + _OFFSETS.to(x.device)  # (M, 27, 3)
        inside = ((nb >= 0) & (nb < self.dims.to(x.device))).all(-1)
        b = trial[:, None]
        key = ((b * d0 + nb[..., 0]) * d1 + nb[..., 1]) * d2 + nb[..., 2]
        key = torch.where(inside, key, torch.full_like(key, -1))
        xq = x
        Xf = self.X.reshape(-1, 3)
        B = self.B
        best = torch.full((M,), -1, dtype=torch.long, device=x.device)
        for s in range(0, M, chunk):
            kq = key[s : s + chunk].reshape(-1)
            start = torch.searchsorted(self.skey, kq)
            end = torch.searchsorted(self.skey, kq, right=True)
            cnt = torch.where(kq >= 0, end - start, torch.zeros_like(start))
            tot = int(cnt.sum())
            if tot == 0:
                continue
            rep = torch.repeat_interleave(torch.arange(kq.numel(), device=x.device), cnt)
            first = torch.cumsum(cnt, 0) - cnt
            pos = start[rep] + (torch.arange(tot, device=x.device) - first[rep])
            cand = self.order[pos]
            qid = rep // 27
            nq = min(chunk, M - s)
            d = (Xf[cand] - xq[s + qid]).square().sum(-1)
            dmin = torch.full((nq,), math.inf, dtype=d.dtype, device=x.device)
            dmin = dmin.scatter_reduce(0, qid, d, "amin")
            hit = d <= dmin[qid]
            top = torch.full((nq,), B * self.S, dtype=torch.long, device=x.device)
            top = top.scatter_reduce(0, qid[hit], cand[hit], "amin")
            best[s : s + nq] = torch.where(top < B * self.S, top, torch.full_like(top, -1))
        found = best >= 0
        return best.clamp(min=0) % self.S, found


# --------------------------------------------------------------------------------------------
# the filter
# --------------------------------------------------------------------------------------------


@dataclass
class RobotCPFConfig:
    """Parameters of the robot-link CPF.

    Attributes:
        n_particles: contact particles per trial after the first sweep.
        n_init: surface samples scored in the first sweep (>= n_particles).
        n_steps: measurement updates (the first sweep included).
        n_edges, mu: polyhedral friction cone.
        step_size: half-width (m) of the uniform motion box (default 1 cm).
        spread, qp_scale: log p = spread * QP / qp_scale (authors: -0.5, 10).
        spacing: surface sample spacing (m).
        links: link names whose surface carries particles (None: every moving link with
            collision primitives).
        bury_tol: samples deeper than this (m) inside another body's primitive are masked.
        min_torque_sigma: whitened |gamma| below this raises NoContactError.
        gain_std: relative per-joint error of the residual (the gain / model error of the
            torque estimate, ``sim.SensorNoise.joint_gain_std``), which a steady-window
            calibration cannot see: the filter's variance is
            ``sigma_tau_j^2 + (gain_std * gamma_j)^2`` (default 0: ``sigma_tau`` only).
        record_history: keep per-step particles and weights.
    """

    n_particles: int = 100
    n_init: int = 2000
    n_steps: int = 30
    n_edges: int = 8
    mu: float = 0.8
    step_size: float = 0.01
    spread: float = -0.5
    qp_scale: float = 10.0
    spacing: float = 0.003
    links: tuple[str, ...] | None = None
    bury_tol: float = 0.001
    min_torque_sigma: float = 3.0
    gain_std: float = 0.0
    record_history: bool = False

    def __post_init__(self) -> None:
        for name in ("n_particles", "n_init", "n_steps", "n_edges"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"RobotCPFConfig.{name} must be a positive integer, got {v!r}")
        if self.n_init < self.n_particles:
            raise ValueError("RobotCPFConfig.n_init must be >= n_particles")
        if self.n_edges < 3:
            raise ValueError("RobotCPFConfig.n_edges must be >= 3")
        if not (self.mu > 0 and math.isfinite(self.mu)):
            raise ValueError(f"RobotCPFConfig.mu must be positive, got {self.mu}")
        if not (self.step_size >= 0 and math.isfinite(self.step_size)):
            raise ValueError(f"RobotCPFConfig.step_size must be >= 0, got {self.step_size}")
        if not self.qp_scale > 0:
            raise ValueError(f"RobotCPFConfig.qp_scale must be > 0, got {self.qp_scale}")
        if not self.spacing > 0:
            raise ValueError(f"RobotCPFConfig.spacing must be > 0, got {self.spacing}")
        if not (self.gain_std >= 0 and math.isfinite(self.gain_std)):
            raise ValueError(f"RobotCPFConfig.gain_std must be >= 0, got {self.gain_std}")
        if self.links is not None:
            self.links = tuple(self.links)


@dataclass
class RobotCPFDraws:
    """Every random number of one run: ``init (..., n_init)``, ``motion (n_steps-1, ..., N, 3)``,
    ``resample (n_steps, ...)`` (uniform in [0, 1)). Sub-batches of a draw replay exactly."""

    init: torch.Tensor
    motion: torch.Tensor
    resample: torch.Tensor

    def select(self, idx: Any) -> RobotCPFDraws:
        if not isinstance(idx, tuple):
            idx = (idx,)
        s = (slice(None),) + idx
        return RobotCPFDraws(self.init[idx], self.motion[s], self.resample[s])


@dataclass
class RobotContactBelief:
    """Contact particles on the robot (batch ``...`` of trials first; base frame, SI).

    ``forces`` is the force that the environment applies to the robot at each particle (the
    NNLS optimum), ``forces_contact`` the same in the contact frame; ``link`` indexes
    ``link_names``; ``indices`` index the :class:`~scope_torch.robot.surfaces.RobotSurface` samples.
    """

    indices: torch.Tensor  # (..., N)
    link: torch.Tensor  # (..., N)
    link_names: list[str]
    points: torch.Tensor  # (..., N, 3)
    normals: torch.Tensor  # (..., N, 3)
    forces: torch.Tensor  # (..., N, 3)
    forces_contact: torch.Tensor  # (..., N, 3)
    costs: torch.Tensor  # (..., N)
    log_weights: torch.Tensor  # (..., N)
    history: list[dict[str, torch.Tensor]] | None = field(default=None, repr=False)

    @property
    def weights(self) -> torch.Tensor:
        return self.log_weights.exp()

    def mean_point(self) -> torch.Tensor:
        """Weighted mean contact point ``(..., 3)`` (base frame)."""
        return (self.weights[..., None] * self.points).sum(-2)

    def best_point(self) -> torch.Tensor:
        """The highest-weight particle's point ``(..., 3)``."""
        i = self.log_weights.argmax(-1)
        return torch.gather(self.points, -2, i[..., None, None].expand(*i.shape, 1, 3))[..., 0, :]

    def mean_force(self) -> torch.Tensor:
        return (self.weights[..., None] * self.forces).sum(-2)

    def spread(self) -> torch.Tensor:
        """Weighted RMS distance ``(...)`` of the particles from their mean (m)."""
        d = self.points - self.mean_point()[..., None, :]
        return (self.weights * d.square().sum(-1)).sum(-1).sqrt()

    def link_probabilities(self) -> torch.Tensor:
        """``(..., L)`` posterior mass on each link of ``link_names``."""
        L = len(self.link_names)
        w = self.weights
        out = torch.zeros(*w.shape[:-1], L, dtype=w.dtype, device=w.device)
        return out.scatter_add(-1, self.link, w)

    def map_link(self) -> torch.Tensor:
        """``(...)`` index of the most probable link."""
        return self.link_probabilities().argmax(-1)


def _as_float(x: Any, name: str, dtype=None, device=None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x if x.is_floating_point() else x.to(torch.float64)
    else:
        t = torch.as_tensor(np.asarray(x, dtype=np.float64))
    if dtype is not None:
        t = t.to(dtype=dtype, device=device)
    return t


class _JointTorqueModel:
    """RobotCPF's measurement and surface model for :class:`~scope_torch.particle_filter.
    ContactParticleFilter` (see :class:`~scope_torch.particle_filter.SurfaceModel`).

    Particles ``(B, N)`` index each trial's surface samples ``X (B, S, 3)``; update ``k``'s
    measurement is the residual ``gs[:, k] (B, n)`` with weight ``wf (B, n)`` (``Sigma^-1``), the
    cost the CPF QP of the force through the contact Jacobian ``J_c^T``. The motion is the raw
    uniform draw ``(B, N, 3)`` of a move (a box step of ``step_size``), then the snap to the
    nearest valid sample of the two grids (``fine`` first, ``coarse`` for the rest); a point
    with no valid sample near stays where it was.
    """

    def __init__(
        self,
        X: torch.Tensor,
        st: dict[str, torch.Tensor],
        R: torch.Tensor,
        p: torch.Tensor,
        z: torch.Tensor,
        prism: torch.Tensor,
        edges: torch.Tensor,
        gs: torch.Tensor,
        wf: torch.Tensor,
        fine: TrialGrid,
        coarse: TrialGrid,
        config: RobotCPFConfig,
    ) -> None:
        self.X, self.st, self.R, self.p, self.z, self.prism = X, st, R, p, z, prism
        self.edges, self.gs, self.wt = edges, gs, wf[:, None, :]
        self.fine, self.coarse = fine, coarse
        self.step_size, self.spread, self.qp_scale = (
            config.step_size,
            config.spread,
            config.qp_scale,
        )
        self.rows = torch.arange(X.shape[0], device=X.device)[:, None]

    def score(self, idx: torch.Tensor, k: int) -> tuple[torch.Tensor, tuple[Any, ...]]:
        rows, st = self.rows, self.st
        gam = self.gs[:, k, None, :]
        x = self.X[rows, idx]  # (B, N, 3)
        body = st["body"][idx]
        JT = contact_jacobians(self.z[:, None], self.p[:, None], x, body, self.prism)
        Rc = self.R[rows, body] @ st["frames"][idx]  # (B, N, 3, 3)
        res = cone_nnls(JT @ Rc, self.edges, gam, self.wt, check=False)
        bad = ~torch.isfinite(res.cost)
        if bool(bad.any()):  # a degenerate fit never wins, and never poisons the means
            res = type(res)(
                torch.where(bad[..., None], 0.0, res.alpha),
                torch.where(bad[..., None], 0.0, res.force),
                torch.where(bad, torch.inf, res.cost),
            )
        return res.cost, (x, Rc, res)

    def log_likelihood(self, cost: torch.Tensor) -> torch.Tensor:
        return self.spread * cost / self.qp_scale

    def move(self, idx: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        X, rows, fine = self.X, self.rows, self.fine
        with torch.no_grad():
            xm = X[rows, idx] + (2.0 * u - 1.0) * self.step_size
            new, found = fine.query(xm)
            d2 = (X[rows, new] - xm).square().sum(-1)
            redo = ~found | (d2 > fine.cell**2)
            if bool(redo.any()):
                tb, pb = torch.nonzero(redo, as_tuple=True)
                n2, f2 = self.coarse.query_points(tb, xm[tb, pb])
                new[tb, pb] = n2
                found[tb, pb] = f2
            return torch.where(found, new, idx)

    def record(
        self, idx: torch.Tensor, cost: torch.Tensor, log_w: torch.Tensor, extras: Any
    ) -> dict[str, torch.Tensor]:
        return {"indices": idx, "points": extras[0], "log_weights": log_w}


class RobotCPF:
    """The CPF on the robot's links; ``run`` filters any batch of trials in one call."""

    def __init__(self, config: RobotCPFConfig | None = None) -> None:
        self.config = config or RobotCPFConfig()
        if not isinstance(self.config, RobotCPFConfig):
            raise TypeError(f"config must be a RobotCPFConfig, got {type(self.config).__name__}")

    def draw(
        self,
        batch_shape: tuple[int, ...] | torch.Size,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float64,
        device: Any = None,
        n_updates: int | None = None,
    ) -> RobotCPFDraws:
        """The random numbers of one run; ``n_updates`` measurement updates (default
        ``config.n_steps``; :meth:`run_series` makes one per sample)."""
        c = self.config
        b = tuple(batch_shape)
        m = c.n_steps if n_updates is None else int(n_updates)
        kw = dict(dtype=dtype, device=device, generator=generator)
        return RobotCPFDraws(
            init=torch.rand(*b, c.n_init, **kw),
            motion=torch.rand(m - 1, *b, c.n_particles, 3, **kw),
            resample=torch.rand(m, *b, **kw),
        )

    def _check(self, robot, q, gamma, sigma_tau):
        n = robot.n_joints
        q = robot.joint_tensor(q, "q")
        gamma = _as_float(gamma, "gamma", q.dtype, q.device)
        sig = _as_float(sigma_tau, "sigma_tau", q.dtype, q.device)
        if gamma.shape != q.shape:
            raise ValueError(
                f"gamma must have the shape of q {tuple(q.shape)} (..., {n}); "
                f"got {tuple(gamma.shape)}"
            )
        if not bool(torch.isfinite(gamma).all()):
            raise ValueError("gamma contains NaN or inf")
        if sig.ndim == 0:
            sig = sig.expand(n)
        if sig.shape[-1] != n:
            raise ValueError(
                f"sigma_tau must be a scalar, ({n},) or (..., {n}); got {tuple(sig.shape)}"
            )
        try:
            sig = sig.expand_as(q)
        except RuntimeError:
            raise ValueError(
                f"sigma_tau {tuple(sig.shape)} does not broadcast to q {tuple(q.shape)}"
            ) from None
        if not bool(torch.isfinite(sig).all()) or bool((sig <= 0).any()):
            raise ValueError("sigma_tau must be finite and > 0 (joint torque noise std, N m)")
        if self.config.gain_std > 0:
            sig = (sig.square() + (self.config.gain_std * gamma).square()).sqrt()
        z = (gamma / sig).norm(dim=-1)
        low = z < self.config.min_torque_sigma
        if bool(low.any()):
            raise NoContactError(
                f"no contact: the residual torques are within {self.config.min_torque_sigma} "
                f"sigma of zero (whitened norm {float(z.min()):.3g}) in "
                f"{int(low.sum())} of {low.numel()} trials"
            )
        return q, gamma, sig

    def run(
        self,
        robot: Any,
        q: Any,
        gamma: Any,
        sigma_tau: Any,
        generator: torch.Generator | None = None,
        *,
        draws: RobotCPFDraws | None = None,
        gripper_width: float | None = None,
    ) -> RobotContactBelief:
        """Locate one contact per trial from one residual measurement (``config.n_steps``
        updates, all with the same ``gamma``: the paper's Alg. 1).

        Args:
            robot: the :class:`~scope_torch.robot.Robot`.
            q: joint positions ``(..., n)`` at the event (rad).
            gamma: residual (external) joint torques ``(..., n)`` (N m), ``tau_ext = J_c^T f``:
                one sample, or a window's bias-corrected mean
                (:func:`~scope_torch.observer.window_residual`).
            sigma_tau: the noise std of ``gamma`` (N m): scalar, ``(n,)`` or ``(..., n)``; for
                a window mean, its ``sem`` (not the per-sample std).
            generator: torch.Generator for the draws (ignored with ``draws``).
            draws: replay a :class:`RobotCPFDraws`.
            gripper_width: finger opening (m) for the finger surfaces (default 0.08).
        Returns:
            :class:`RobotContactBelief` with the batch shape of ``q``.
        """
        c = self.config
        q, gamma, sig = self._check(robot, q, gamma, sigma_tau)
        n = robot.n_joints
        gam = gamma[..., None, :].expand(*gamma.shape[:-1], c.n_steps, n)
        return self._filter(robot, q, gam, sig, generator, draws, gripper_width)

    def run_series(
        self,
        robot: Any,
        q: Any,
        gamma: Any,
        sigma_tau: Any,
        generator: torch.Generator | None = None,
        *,
        t: Any = None,
        draws: RobotCPFDraws | None = None,
        gripper_width: float | None = None,
    ) -> RobotContactBelief:
        """The CPF over a residual time series (Manuelli & Tedrake 2016): one measurement
        update per sample while the contact persists, the particles carried from sample to
        sample by the motion model.

        Args:
            robot: the :class:`~scope_torch.robot.Robot`.
            q: joint positions ``(..., n)``: the (held) configuration over the window.
            gamma: residual samples ``(..., T, n)`` (N m), bias-corrected (e.g.
                :attr:`~scope_torch.observer.ResidualWindow.samples`).
            sigma_tau: the per-sample noise std (N m): scalar, ``(n,)`` or ``(..., n)``
                (e.g. :attr:`~scope_torch.observer.ResidualWindow.std`).
            t: optional time stamps ``(T,)`` or ``(..., T)`` (s): checked (finite, strictly
                increasing, one per sample); the filter itself is sampled.
            generator, draws, gripper_width: as :meth:`run` (``draws`` with ``T`` updates:
                ``self.draw(batch, n_updates=T)``).

        Each update weighs the particles by the current sample only (``log w = spread *
        QP(gamma_k | r) / qp_scale``), then resamples and moves them: information accumulates
        through the particle set, not through the weights. ``config.n_steps`` is not used.
        The contact check (``min_torque_sigma``) is on the series mean, whitened by
        ``sigma_tau / sqrt(T)``. ``config.gain_std`` is an error shared by all samples: its
        variance ``(gain_std * mean gamma)^2`` is counted once over the series (``T`` times
        per sample).
        """
        n = robot.n_joints
        qt = robot.joint_tensor(q, "q")
        g = _as_float(gamma, "gamma", qt.dtype, qt.device)
        if g.ndim < 2 or g.shape[-1] != n:
            raise ValueError(f"gamma must have shape (..., T, {n}); got {tuple(g.shape)}")
        if tuple(g.shape[:-2]) != tuple(qt.shape[:-1]):
            raise ValueError(
                f"gamma (..., T, n) must have the batch shape of q {tuple(qt.shape[:-1])}; "
                f"got {tuple(g.shape)}"
            )
        T = g.shape[-2]
        bad = ~torch.isfinite(g)
        if bool(bad.any()):
            k = int(torch.nonzero(bad.reshape(-1, T, n).any(-1).any(0))[0, 0])
            raise ValueError(f"gamma contains NaN or inf (first at sample {k})")
        if t is not None:
            tt = _as_float(t, "t", qt.dtype, qt.device)
            if tt.ndim < 1 or tt.shape[-1] != T:
                raise ValueError(
                    f"t must have one time stamp per sample: shape (T,) or (..., T) with "
                    f"T = {T}; got {tuple(tt.shape)}"
                )
            if not bool(torch.isfinite(tt).all()):
                raise ValueError("t contains NaN or inf")
            if T > 1 and bool((tt.diff(dim=-1) <= 0).any()):
                k = int(torch.nonzero((tt.diff(dim=-1) <= 0).reshape(-1, T - 1).any(0))[0, 0])
                raise ValueError(
                    f"time stamps must be strictly increasing: t[{k + 1}] <= t[{k}] "
                    "(duplicated or out-of-order samples)"
                )
        # the shape and contact checks on the series mean (noise std / sqrt(T))
        sig_t = _as_float(sigma_tau, "sigma_tau", qt.dtype, qt.device)
        qt, _, sig = self._check(robot, qt, g.mean(-2), sig_t / math.sqrt(T))
        sig = sig * math.sqrt(T)
        return self._filter(robot, qt, g, sig, generator, draws, gripper_width)

    def _filter(
        self,
        robot: Any,
        q: torch.Tensor,
        gam_series: torch.Tensor,
        sig: torch.Tensor,
        generator: torch.Generator | None,
        draws: RobotCPFDraws | None,
        gripper_width: float | None,
    ) -> RobotContactBelief:
        """The filter: ``gam_series (..., M, n)`` is the measurement of each of the ``M``
        updates (the first sweep uses the first), ``sig (..., n)`` its noise std."""
        c = self.config
        batch = tuple(q.shape[:-1])
        dtype, device = q.dtype, q.device
        n = robot.n_joints
        B = math.prod(batch)
        M = gam_series.shape[-2]
        qf, wf = q.reshape(B, n), (1.0 / sig.reshape(B, n)) ** 2
        gs = gam_series.reshape(B, M, n)
        surf = robot.surface(c.spacing, gripper_width)
        st = surf.as_(dtype, device)
        dyn = robot.dynamics(surf.gripper_width)
        prism = dyn.prismatic.to(device)
        if draws is None:
            draws = self.draw(batch, generator, dtype, device, n_updates=M)
        elif tuple(draws.init.shape) != (*batch, c.n_init) or tuple(draws.motion.shape) != (
            M - 1,
            *batch,
            c.n_particles,
            3,
        ):
            raise ValueError(
                f"draws do not match the run (batch {batch}, n_init {c.n_init}, "
                f"n_particles {c.n_particles}, {M} updates)"
            )
        d_init = draws.init.reshape(B, c.n_init).to(dtype=dtype, device=device)
        d_mot = draws.motion.reshape(M - 1, B, c.n_particles, 3).to(dtype=dtype, device=device)
        d_res = draws.resample.reshape(M, B).to(dtype=dtype, device=device)
        with torch.no_grad():
            R, p, z = dyn.body_frames(qf)
            X, Nw = surf.world_samples(R, p)
            valid = ~surf.buried(X, R, p, c.bury_tol)
            if c.links is not None:
                allowed = torch.tensor(
                    [surf.link_index(ln) for ln in c.links], dtype=torch.long, device=device
                )
                valid &= torch.isin(st["link"], allowed)[None, :]
            counts = valid.sum(1)
            if bool((counts == 0).any()):
                raise ValueError("no valid surface samples for some trial (check config.links)")
            # two grids: most moved points have a sample within step_size (fine grid, few
            # candidates); the rest are answered exactly by the sqrt(3) step_size grid
            fine = TrialGrid(X, valid, max(c.step_size, 2 * c.spacing))
            coarse = TrialGrid(X, valid, max(math.sqrt(3.0) * c.step_size, 2 * c.spacing))
            # the first sweep: uniform over each trial's valid samples
            rank = (d_init * counts[:, None]).long().clamp(max=counts[:, None] - 1)
            cum = valid.long().cumsum(1)
            idx = torch.searchsorted(cum, rank + 1)
        edges = friction_cone_edges(c.mu, c.n_edges, dtype=dtype, device=device)
        model = _JointTorqueModel(X, st, R, p, z, prism, edges, gs, wf, fine, coarse, c)
        pf = ContactParticleFilter(
            c.n_particles, M, move_first=False, settle=True, record_history=c.record_history
        )  # score the n_init first sweep, then (resample, move, score) x (M - 1)
        out = pf.run(model, idx, d_res, d_mot if c.step_size > 0 else None)
        idx, log_w, history = out.indices, out.log_weights, out.history
        x, Rc, res = out.extras
        rows = model.rows
        N = c.n_particles
        f_w = (Rc @ res.force[..., None])[..., 0]
        shape = (*batch, N)
        return RobotContactBelief(
            indices=idx.reshape(shape),
            link=st["link"][idx].reshape(shape),
            link_names=list(surf.link_names),
            points=x.reshape(*shape, 3),
            normals=Nw[rows, idx].reshape(*shape, 3),
            forces=f_w.reshape(*shape, 3),
            forces_contact=res.force.reshape(*shape, 3),
            costs=res.cost.reshape(shape),
            log_weights=log_w.reshape(shape),
            history=history,
        )

"""Contact particle filters: CPFGrasp (contact on a grasped object from the hand wrench).

The measurement model (the paper's CPFGrasp QP): a contact at surface point ``r`` with outward
normal ``n`` exerts a pure force ``f`` (no moment) from the friction cone
``{sum_i alpha_i f_i, alpha >= 0}``, ``f_i = (mu sin(2 pi i/N_f), mu cos(2 pi i/N_f), -1)`` in a
contact frame whose z is ``n``. In the end-effector frame E this is the wrench
``[R_c f; r x R_c f]``; the particle's cost is the weighted NNLS residual

    QP(r) = min_{alpha >= 0} (w - G E alpha)^T Sigma_m^-1 (w - G E alpha),   G = [R_c; [r]x R_c]

solved exactly and in batch by :func:`scope_torch.cone.cone_nnls_from_frame`, and its
log-likelihood is ``spread * QP / qp_scale`` (the authors' defaults: -0.5 and 10).

Particles live on the object's surface samples (indices into ``obj.surface_points``), so the
motion model does not depend on the pose hypothesis: a uniform step in a +-5 mm box, then a snap to
the nearest surface sample. Pose hypotheses only enter through the measurement model, which is
what lets SCOPE filter every pose particle of every trial in one call. It also means a
particle's cost is a function of (sample, hypothesis) only: with ``CPFConfig.evaluate`` "table"
(the default "auto" picks it for regions up to ``TABLE_RATIO * n_particles * n_steps``
samples) every region sample is scored once per hypothesis, in the object frame where its
wrench basis is a constant (two matrix products per hypothesis and one closed-form cone
selection, :func:`scope_torch.cone.cone_nnls_gram`), and the ``n_steps`` filter steps look the
costs up. ``CPFGrasp.run_many`` runs several objects' filters in lock-step (SCOPE's poker and
tool), so each step is one set of tensor ops for both.

The filter loop (schedule, resampling, normalisation, history) is the shared
:class:`~scope_torch.particle_filter.ContactParticleFilter`, the one RobotCPF runs too; this
module supplies its grasp-wrench model (``_GraspWrenchModel``). With the fast path
(:mod:`scope_torch.fast`) the whole loop is one fused call instead, with the same results.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch

from . import fast
from . import geometry as geo
from .cone import FrictionCone, cone_nnls_from_frame
from .cpf_tables import (
    MultiSnapper,
    cost_table,
    fast_kernels_for,
    gather_rows,
    lockstep_tables,
    tables_as,
)
from .events import ArmMeasurement, check_covariance
from .particle_filter import ContactParticleFilter
from .resample import low_variance_resample

__all__ = [
    "CPFConfig",
    "CPFGrasp",
    "ContactBelief",
    "CPFDraws",
    "NoContactError",
    "grasp_wrench_fit",
    "measurement_weight",
]


class NoContactError(ValueError):
    """The measured wrench is indistinguishable from zero: there is no contact to localise."""


@dataclass
class CPFConfig:
    """Parameters of the contact particle filter (defaults: the paper's CPFGrasp table).

    Attributes:
        n_particles: N_clp, contact particles per pose hypothesis.
        n_steps: N_cs, filter iterations.
        n_edges: N_f, edges of the polyhedral friction cone.
        mu: friction coefficient of the cone.
        step_size: half-width (m) of the uniform motion-model box.
        spread: log-likelihood factor (authors: -0.5).
        qp_scale: QP cost scale (authors: 10); log p = spread * QP / qp_scale.
        use_contact_region: draw particles only from the object's contact region
            (e.g. the poker's tip) instead of its whole surface.
        min_force_sigma: a measured force whose whitened norm is below this is "no contact".
        record_history: keep per-step particles and weights in the belief (for plots).
        init: "uniform" (the paper: initial particles uniform over the surface region) or
            "scored" (not in the paper: score every surface sample of the region once and draw
            the initial particles from that discrete posterior; robust against a filter that
            never visits the true contact's neighbourhood, at the cost of one fit per sample).
        evaluate: how particle costs are computed (the filter is the same): "particles" solves
            each particle's QP at every step; "table" solves every region sample's QP once per
            run and looks costs up (see :class:`CPFGrasp`); "auto" (default) picks "table" for
            regions of at most ``TABLE_RATIO * n_particles * n_steps`` samples.
    """

    n_particles: int = 40
    n_steps: int = 10
    n_edges: int = 8
    mu: float = 0.8
    step_size: float = 0.005
    spread: float = -0.5
    qp_scale: float = 10.0
    use_contact_region: bool = True
    min_force_sigma: float = 3.0
    record_history: bool = False
    init: str = "uniform"
    evaluate: str = "auto"

    def __post_init__(self) -> None:
        if self.init not in ("uniform", "scored"):
            raise ValueError(f"CPFConfig.init must be 'uniform' or 'scored', got {self.init!r}")
        if self.evaluate not in ("auto", "table", "particles"):
            raise ValueError(
                f"CPFConfig.evaluate must be 'auto', 'table' or 'particles', got {self.evaluate!r}"
            )
        for name in ("n_particles", "n_steps", "n_edges"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"CPFConfig.{name} must be a positive integer, got {v!r}")
        if self.n_edges < 3:
            raise ValueError(f"CPFConfig.n_edges must be >= 3 for a cone, got {self.n_edges}")
        if not (self.mu > 0 and math.isfinite(self.mu)):
            raise ValueError(f"CPFConfig.mu must be positive, got {self.mu}")
        if not self.step_size >= 0:
            raise ValueError(f"CPFConfig.step_size must be >= 0, got {self.step_size}")
        if not self.qp_scale > 0:
            raise ValueError(f"CPFConfig.qp_scale must be > 0, got {self.qp_scale}")


@dataclass
class CPFDraws:
    """All random numbers one CPFGrasp run consumes, so that runs can be replayed exactly.

    ``init (..., N)``, ``motion (n_steps, ..., N, 3)`` and ``resample (n_steps, ...)``, uniform in
    [0, 1). Slicing the batch dimensions of a draw and running on the matching slice of the pose
    hypotheses gives exactly the particles of the batched run: that is how "batched equals one at
    a time" is defined and tested.
    """

    init: torch.Tensor
    motion: torch.Tensor
    resample: torch.Tensor

    def select(self, idx: Any) -> CPFDraws:
        """The draws of a sub-batch: ``idx`` indexes the batch dimensions."""
        if not isinstance(idx, tuple):
            idx = (idx,)
        return CPFDraws(
            self.init[idx], self.motion[(slice(None),) + idx], self.resample[(slice(None),) + idx]
        )


@dataclass
class ContactBelief:
    """Contact particles after CPFGrasp, for a batch of pose hypotheses.

    All tensors have the batch shape ``...`` of the pose hypotheses in front. Points are metres,
    forces newtons; ``forces_*`` are the estimated contact forces that the environment applies to
    the object at each particle (the NNLS optimum), in the contact, hand (E) and world frames.
    """

    indices: torch.Tensor  # (..., N) into obj.surface_points
    points_obj: torch.Tensor  # (..., N, 3)
    points_ee: torch.Tensor  # (..., N, 3)
    points_world: torch.Tensor  # (..., N, 3)
    forces_contact: torch.Tensor  # (..., N, 3)
    forces_ee: torch.Tensor  # (..., N, 3)
    forces_world: torch.Tensor  # (..., N, 3)
    costs: torch.Tensor  # (..., N) QP costs
    log_weights: torch.Tensor  # (..., N) normalised
    history: list[dict[str, torch.Tensor]] | None = field(default=None, repr=False)

    @property
    def weights(self) -> torch.Tensor:
        return self.log_weights.exp()

    #: the per-particle tensor fields (``history`` aside)
    TENSORS = (
        "indices",
        "points_obj",
        "points_ee",
        "points_world",
        "forces_contact",
        "forces_ee",
        "forces_world",
        "costs",
        "log_weights",
    )

    def map(self, fn: Any, *others: ContactBelief) -> ContactBelief:
        """A belief whose every tensor field is ``fn(field, *the same field of others)``
        (selecting, gathering, combining beliefs field by field); no history."""
        return ContactBelief(
            **{f: fn(getattr(self, f), *(getattr(o, f) for o in others)) for f in self.TENSORS}
        )

    def mean_point(self, frame: str = "world") -> torch.Tensor:
        """Weighted mean contact point ``(..., 3)`` in "world", "ee" or "obj"."""
        pts = {"world": self.points_world, "ee": self.points_ee, "obj": self.points_obj}[frame]
        return (self.weights[..., None] * pts).sum(-2)

    def best_point(self, frame: str = "world") -> torch.Tensor:
        """The highest-weight particle's point ``(..., 3)``."""
        pts = {"world": self.points_world, "ee": self.points_ee, "obj": self.points_obj}[frame]
        i = self.log_weights.argmax(-1)
        return torch.gather(pts, -2, i[..., None, None].expand(*i.shape, 1, 3))[..., 0, :]

    def spread(self) -> torch.Tensor:
        """Weighted RMS distance ``(...)`` of the particles from their mean (m).

        A large spread with low costs means the wrench cannot tell the candidate contacts apart
        (a genuinely ambiguous contact), which the estimate alone would hide.
        """
        d = self.points_world - self.mean_point("world")[..., None, :]
        return (self.weights * (d * d).sum(-1)).sum(-1).sqrt()

    def mean_force(self, frame: str = "world") -> torch.Tensor:
        f = {"world": self.forces_world, "ee": self.forces_ee, "contact": self.forces_contact}
        return (self.weights[..., None] * f[frame]).sum(-2)


def measurement_weight(wrench_cov: torch.Tensor) -> torch.Tensor:
    """``Sigma_m^-1``: its diagonal ``(..., 6)`` if Sigma_m is diagonal, else ``(..., 6, 6)``."""
    off = wrench_cov - torch.diag_embed(torch.diagonal(wrench_cov, dim1=-2, dim2=-1))
    if not bool(off.any()):
        return 1.0 / torch.diagonal(wrench_cov, dim1=-2, dim2=-1)
    return torch.linalg.inv(wrench_cov)


def grasp_wrench_fit(
    R_contact_ee: torch.Tensor,
    points_ee: torch.Tensor,
    wrench: torch.Tensor,
    weight: torch.Tensor,
    edges: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The CPFGrasp QP for a batch of candidate contacts.

    Args:
        R_contact_ee: ``(..., 3, 3)`` contact frames in E (third column = outward normal).
        points_ee: ``(..., 3)`` contact points in E.
        wrench: ``(..., 6)`` measured wrench in E (broadcast against the candidates).
        weight: ``(..., 6)`` diagonal of Sigma_m^-1 or ``(..., 6, 6)``.
        edges: ``(3, N_f)`` friction cone edges in the contact frame.

    Returns:
        ``(alpha (..., N_f), force_contact (..., 3), cost (...))``.
    """
    res = cone_nnls_from_frame(R_contact_ee, points_ee, edges, wrench, weight, check=False)
    return res.alpha, res.force, res.cost


class _GraspWrenchModel:
    """CPFGrasp's measurement and surface model for :class:`~scope_torch.particle_filter.
    ContactParticleFilter` (see :class:`~scope_torch.particle_filter.SurfaceModel`).

    Particles are global indices into several objects' region samples (``lockstep_tables``),
    tensors ``(*batch, n_obj, N)``; the measurement is each object's hand wrench ``w_p`` with
    weight ``weight_p`` (the same for every update), the cost the CPFGrasp QP of the contact
    under the hypothesis' grasp ``(R_eo, p_eo)``; ``table`` (``(*batch, R_total)`` costs, or
    None) is :func:`cost_table`, looked up by the filter for every update but the last. The
    motion is a precomputed offset ``(*batch, n_obj, N, 3)`` per move, then the snap.
    """

    def __init__(
        self,
        pts: torch.Tensor,
        frames: torch.Tensor,
        gidx: torch.Tensor,
        snapper: MultiSnapper,
        R_eo: torch.Tensor,
        p_eo: torch.Tensor,
        w_p: torch.Tensor,
        weight_p: torch.Tensor,
        edges: FrictionCone,
        config: CPFConfig,
        table: torch.Tensor | None,
    ) -> None:
        self.pts, self.frames, self.gidx, self.snapper = pts, frames, gidx, snapper
        self.R_eo, self.p_eo, self.w_p, self.weight_p, self.edges = R_eo, p_eo, w_p, weight_p, edges
        self.spread, self.qp_scale, self.table = config.spread, config.qp_scale, table

    def score(self, idx: torch.Tensor, step: int) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        R_c = self.R_eo @ gather_rows(self.frames, idx)
        r_e = (self.R_eo @ gather_rows(self.pts, idx)[..., None])[..., 0] + self.p_eo
        _, f_c, cost = grasp_wrench_fit(R_c, r_e, self.w_p, self.weight_p, self.edges)
        return cost, (R_c, r_e, f_c)

    def log_likelihood(self, cost: torch.Tensor) -> torch.Tensor:
        return self.spread * cost / self.qp_scale

    def move(self, idx: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        return self.snapper.snap(gather_rows(self.pts, idx) + offsets)

    def cost_table(self) -> torch.Tensor | None:
        return self.table

    def record(
        self, idx: torch.Tensor, cost: torch.Tensor, log_w: torch.Tensor, extras: Any
    ) -> dict[str, torch.Tensor]:
        if extras is None:  # a table update: the points were not computed
            r_e = (self.R_eo @ self.pts[idx][..., None])[..., 0] + self.p_eo
        else:
            r_e = extras[1]
        return {"indices": self.gidx[idx], "points_ee": r_e, "log_weights": log_w, "costs": cost}


#: ``CPFConfig.evaluate="auto"`` scores the whole region once per run (a cost table) when the
#: region has at most this many samples per particle-step of the filter; else per particle.
TABLE_RATIO = 4.0


class CPFGrasp:
    """The paper's CPFGrasp: contact localisation on a grasped object of known pose.

    ``run`` filters any leading batch of pose hypotheses ``T_ee_obj (..., 4, 4)`` in one call;
    ``run_many`` filters several objects (e.g. SCOPE's poker and tool) in lock-step, so that
    each filter step costs one set of tensor ops for all of them.

    **Cost tables.** A particle's QP cost depends only on its surface sample and the pose
    hypothesis, and particles only ever sit on surface samples. With ``CPFConfig.evaluate``
    "table" (or "auto" for regions of at most ``TABLE_RATIO * n_particles * n_steps``
    samples) the QP is solved once for every sample of the region under every hypothesis, and
    the filter steps look costs up instead of solving: the same filter, far fewer (and larger)
    NNLS calls. The table's costs agree with per-particle QPs to ~1e-10 relative (float32
    candidate selection, float64 cost), so the filter takes the same path (tested on SCOPE and
    CPFGrasp runs); the final particles' QPs are solved again exactly, so the belief's costs,
    forces and weights are the per-particle solutions at those particles.
    """

    def __init__(self, config: CPFConfig | None = None) -> None:
        self.config = config or CPFConfig()
        if not isinstance(self.config, CPFConfig):
            raise TypeError(f"config must be a CPFConfig, got {type(self.config).__name__}")
        self._cones: dict[tuple, FrictionCone] = {}  # the friction cone per (dtype, device)

    def draw(
        self,
        batch_shape: tuple[int, ...] | torch.Size,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float64,
        device: Any = None,
    ) -> CPFDraws:
        """Draw every random number a run over ``batch_shape`` hypotheses needs."""
        c = self.config
        b = tuple(batch_shape)
        kw = dict(dtype=dtype, device=device, generator=generator)
        return CPFDraws(
            init=torch.rand(*b, c.n_particles, **kw),
            motion=torch.rand(c.n_steps, *b, c.n_particles, 3, **kw),
            resample=torch.rand(c.n_steps, *b, **kw),
        )

    def run(
        self,
        measurement: ArmMeasurement,
        obj: Any = None,
        T_ee_obj: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        draws: CPFDraws | None = None,
        check: bool = True,
    ) -> ContactBelief:
        """Run CPFGrasp.

        Args:
            measurement: the arm's :class:`ArmMeasurement` (wrench in E, Sigma_m, T_world_ee). It
                may carry a batch of trials ``B``.
            obj: the grasped object (default ``measurement.object``).
            T_ee_obj: pose hypotheses ``(*B, *H, 4, 4)``: the measurement's batch shape first,
                then any number of hypothesis dimensions. Default: the object's nominal grasp.
            generator: torch.Generator for the draws (ignored if ``draws`` is given).
            draws: replay a :class:`CPFDraws` (from :meth:`draw`) instead of drawing.
            check: validate inputs (set False in inner loops that already did).

        Returns:
            A :class:`ContactBelief` with batch shape ``(*B, *H)``.
        """
        return self.run_many(
            [measurement],
            objs=[obj],
            T_ee_obj=[T_ee_obj],
            generator=generator,
            draws=None if draws is None else [draws],
            check=check,
        )[0]

    def run_many(
        self,
        measurements: list[ArmMeasurement],
        objs: list[Any] | None = None,
        T_ee_obj: list[torch.Tensor | None] | None = None,
        generator: torch.Generator | None = None,
        draws: list[CPFDraws] | None = None,
        check: bool = True,
    ) -> list[ContactBelief]:
        """Run one CPFGrasp per measurement, in lock-step: the same beliefs as calling
        :meth:`run` on each in turn with the same generator (draws are made in that order).

        All hypothesis batches must have the same shape (else the runs are made one by one).
        """
        c = self.config
        n = len(measurements)
        if n == 0:
            return []
        objs = [None] * n if objs is None else list(objs)
        Ts = [None] * n if T_ee_obj is None else list(T_ee_obj)
        if len(objs) != n or len(Ts) != n or (draws is not None and len(draws) != n):
            raise ValueError("run_many needs one obj, T_ee_obj and draws entry per measurement")
        parts = []
        for i, (m, obj, T) in enumerate(zip(measurements, objs, Ts, strict=True)):
            if not isinstance(m, ArmMeasurement):
                raise TypeError(f"measurement must be an ArmMeasurement, got {type(m).__name__}")
            obj = m.object if obj is None else obj
            dtype, device = m.wrench.dtype, m.wrench.device
            mb = tuple(m.batch_shape)
            if T is None:
                T = torch.as_tensor(obj.T_ee_obj_nominal, dtype=dtype, device=device)
                T = T.expand(*mb, 4, 4)
            T = T.to(dtype=dtype, device=device)
            if check:
                geo.check_transform(T, "T_ee_obj")
                if tuple(T.shape[: len(mb)]) != mb:
                    raise ValueError(
                        f"T_ee_obj must have shape (*B, *H, 4, 4) with B = the measurement's "
                        f"batch shape {mb}; got {tuple(T.shape)}"
                    )
                check_covariance(m.wrench_cov, "measurement.wrench_cov")
                self._check_contact(m, "the measurement" if n == 1 else f"measurements[{i}]")
            parts.append({"m": m, "obj": obj, "T": T, "batch": tuple(T.shape[:-2])})
        batch = parts[0]["batch"]
        same = all(
            p["batch"] == batch
            and p["T"].dtype == parts[0]["T"].dtype
            and p["T"].device == parts[0]["T"].device
            for p in parts
        )
        if draws is None:
            draws = [self.draw(p["batch"], generator, p["T"].dtype, p["T"].device) for p in parts]
        for p, d in zip(parts, draws, strict=True):
            if tuple(d.init.shape) != (*p["batch"], c.n_particles):
                raise ValueError(
                    f"draws were made for batch {tuple(d.init.shape[:-1])}, run has {p['batch']}"
                )
        if not same:
            return [self._filter([p], [d])[0] for p, d in zip(parts, draws, strict=True)]
        return self._filter(parts, draws)

    def best_costs(self, measurement: ArmMeasurement, T_ee_obj: torch.Tensor) -> torch.Tensor:
        """``(*B, *H)``: for each pose hypothesis, the lowest QP cost over every contact-region
        sample of the object (the cost table's minimum): how well the hypothesis can explain the
        measured wrench with a single contact at all, whatever the particles. ``T_ee_obj`` has
        shape ``(*B, *H, 4, 4)`` with ``B`` the measurement's batch shape. No randomness."""
        if not isinstance(measurement, ArmMeasurement):
            raise TypeError(
                f"measurement must be an ArmMeasurement, got {type(measurement).__name__}"
            )
        m = measurement
        mb = tuple(m.batch_shape)
        if T_ee_obj.shape[-2:] != (4, 4) or tuple(T_ee_obj.shape[: len(mb)]) != mb:
            raise ValueError(
                f"T_ee_obj must have shape (*B, *H, 4, 4) with B = {mb}, got "
                f"{tuple(T_ee_obj.shape)}"
            )
        T = T_ee_obj.to(m.wrench)
        batch = tuple(T.shape[:-2])
        nb, extra = len(batch), len(batch) - len(mb)
        tab = lockstep_tables([m.object], self.config.use_contact_region)
        w = m.wrench.reshape(*mb, *([1] * extra), 6).expand(*batch, 6)
        wt = measurement_weight(m.wrench_cov)
        tail = wt.shape[len(mb) :]
        wt = wt.reshape(*mb, *([1] * extra), *tail).expand(*batch, *tail)
        edges = self._edges(T.dtype, T.device)
        table = cost_table(tab, T.unsqueeze(nb), w.unsqueeze(nb), wt.unsqueeze(nb), edges, nb)
        return table.amin(-1)

    def _edges(self, dtype: torch.dtype, device: Any) -> FrictionCone:
        """This filter's friction cone in ``dtype`` on ``device`` (built once per dtype and
        device and kept on the instance, with its NNLS constants)."""
        key = (dtype, str(device))
        cone = self._cones.get(key)
        if cone is None:
            cone = self._cones[key] = FrictionCone(
                self.config.mu, self.config.n_edges, dtype=dtype, device=device
            )
        return cone

    def _use_table(self, sizes: list[int]) -> bool:
        c = self.config
        if c.evaluate == "table":
            return True
        if c.evaluate == "particles":
            return False
        return max(sizes) <= TABLE_RATIO * c.n_particles * c.n_steps

    def _filter(self, parts: list[dict[str, Any]], draws: list[CPFDraws]) -> list[ContactBelief]:
        """The filter for objects ``parts`` (same hypothesis batch) in lock-step. Tensors carry
        an object axis just before the particle axis: ``(*batch, n_obj, N, ...)``."""
        c = self.config
        n_obj = len(parts)
        batch = parts[0]["batch"]
        nb = len(batch)
        T0 = parts[0]["T"]
        dtype, device = T0.dtype, T0.device
        tab = lockstep_tables([p["obj"] for p in parts], c.use_contact_region)
        pts, _, frames, gidx = tables_as(tab, dtype, device)
        snapper: MultiSnapper = tab["snapper"]
        sizes, starts = tab["sizes"], tab["starts"]
        edges = self._edges(dtype, device)

        # per-object measurement tensors stacked on the object axis: (*batch, n_obj, ...)
        ws, weights, T_wes = [], [], []
        full = False
        for p in parts:
            m = p["m"]
            mb = tuple(m.batch_shape)
            extra = nb - len(mb)
            ws.append(m.wrench.reshape(*mb, *([1] * extra), 6).expand(*batch, 6))
            wt = measurement_weight(m.wrench_cov)
            full = full or wt.dim() > m.wrench.dim()
            weights.append((wt, mb, extra))
            T_wes.append(m.T_world_ee.reshape(*mb, *([1] * extra), 4, 4).expand(*batch, 4, 4))
        wts = []
        for wt, mb, extra in weights:
            if full and wt.dim() == len(mb) + 1:
                wt = torch.diag_embed(wt)
            tail = wt.shape[len(mb) :]
            wts.append(wt.reshape(*mb, *([1] * extra), *tail).expand(*batch, *tail))
        w = torch.stack(ws, nb).to(dtype)  # (*batch, n_obj, 6)
        weight = torch.stack(wts, nb).to(dtype)  # (*batch, n_obj, 6[, 6])
        T = torch.stack([p["T"] for p in parts], nb)  # (*batch, n_obj, 4, 4)
        T_we = torch.stack(T_wes, nb).to(dtype)
        R_eo = T[..., None, :3, :3]  # (*batch, n_obj, 1, 3, 3)
        p_eo = T[..., None, :3, 3]
        w_p = w[..., None, :]
        weight_p = weight.unsqueeze(nb + 1)
        init = torch.stack([d.init for d in draws], nb)  # (*batch, n_obj, N)
        motion = torch.stack([d.motion for d in draws], nb + 1)  # (S, *batch, n_obj, N, 3)
        res_u = torch.stack([d.resample for d in draws], nb + 1)  # (S, *batch, n_obj)

        kern = fast_kernels_for(w, weight, T, c.record_history)
        use_table = kern is None and self._use_table(sizes)
        table = None
        if use_table or c.init == "scored":
            table = cost_table(tab, T, w, weight, edges, nb)  # (*batch, R_total)
        if c.init == "scored":
            idx = torch.stack(
                [
                    low_variance_resample(
                        c.spread * table[..., st : st + sz] / c.qp_scale,
                        c.n_particles,
                        u=init[..., o, 0],
                    )
                    + st
                    for o, (st, sz) in enumerate(zip(starts, sizes, strict=True))
                ],
                nb,
            )
        else:
            size_t = torch.tensor(sizes, device=device)[:, None]
            start_t = torch.tensor(starts, device=device)[:, None]
            idx = torch.minimum((init * size_t).long(), size_t - 1) + start_t
        offsets = (2.0 * motion - 1.0) * c.step_size
        if kern is not None:  # every step of every row in one fused call (scope_torch.fast)
            shape = (*batch, n_obj, c.n_particles)
            rows = math.prod(batch) * n_obj
            K = edges.consts(dtype)
            k_pos = torch.arange(c.n_particles, dtype=dtype, device=device)
            positions = (res_u[..., None] + k_pos) / c.n_particles  # systematic resampling
            out_k = fast.call(
                "cpf_filter",
                pts.contiguous(),
                frames.contiguous(),
                K["E"].contiguous(),
                K["nrm"].contiguous(),
                *snapper.kernel_tables(dtype),
                torch.tensor(starts),
                torch.tensor(sizes),
                torch.arange(n_obj).repeat(math.prod(batch)),
                T[..., :3, :3].reshape(rows, 9).contiguous(),
                T[..., :3, 3].reshape(rows, 3).contiguous(),
                w.reshape(rows, 6).contiguous(),
                weight.reshape(rows, 6).contiguous(),
                idx.reshape(rows, c.n_particles).contiguous(),
                offsets.reshape(c.n_steps, rows, c.n_particles, 3).contiguous(),
                positions.reshape(c.n_steps, rows, c.n_particles).contiguous(),
                float(c.spread),
                float(c.qp_scale),
                bool(c.step_size > 0),
            )
            idx, f_c, cost, log_w = (t.reshape(*shape, *t.shape[2:]) for t in out_k)
            R_c = R_eo @ gather_rows(frames, idx)
            r_e = (R_eo @ gather_rows(pts, idx)[..., None])[..., 0] + p_eo
            history = None
        else:  # the generic loop: move, score, then (resample, move, score) x (n_steps - 1)
            table = table if use_table else None  # (a scored init's table is not looked up)
            model = _GraspWrenchModel(
                pts, frames, gidx, snapper, R_eo, p_eo, w_p, weight_p, edges, c, table
            )
            pf = ContactParticleFilter(
                c.n_particles, c.n_steps, move_first=True, record_history=c.record_history
            )
            res = pf.run(model, idx, res_u[1:], offsets if c.step_size > 0 else None)
            idx, log_w, cost, history = res.indices, res.log_weights, res.costs, res.history
            R_c, r_e, f_c = res.extras
        f_e = (R_c @ f_c[..., None])[..., 0]
        T_w = T_we[..., None, :, :]
        p_w = (T_w[..., :3, :3] @ r_e[..., None])[..., 0] + T_w[..., :3, 3]
        f_w = (T_w[..., :3, :3] @ f_e[..., None])[..., 0]
        out = []
        for o in range(n_obj):

            def sel(t: torch.Tensor, o: int = o) -> torch.Tensor:
                return t.select(nb, o)

            hist_o = None
            if history is not None:
                hist_o = [
                    {
                        "indices": sel(h["indices"]),
                        "points_ee": sel(h["points_ee"]),
                        "log_weights": sel(h["log_weights"]),
                        "costs": sel(h["costs"]),
                    }
                    for h in history
                ]
            out.append(
                ContactBelief(
                    indices=sel(gidx[idx]),
                    points_obj=sel(pts[idx]),
                    points_ee=sel(r_e),
                    points_world=sel(p_w),
                    forces_contact=sel(f_c),
                    forces_ee=sel(f_e),
                    forces_world=sel(f_w),
                    costs=sel(cost),
                    log_weights=sel(log_w),
                    history=hist_o,
                )
            )
        return out

    def detected(self, m: ArmMeasurement) -> torch.Tensor:
        """Whether the arm's measured force stands out of its noise, ``(*B,)`` bool: the
        force's whitened norm (by the diagonal of ``wrench_cov``) is at least
        ``CPFConfig.min_force_sigma``."""
        var = torch.diagonal(m.wrench_cov, dim1=-2, dim2=-1)[..., :3]
        return (m.wrench[..., :3].square() / var).sum(-1).sqrt() >= self.config.min_force_sigma

    def _check_contact(self, m: ArmMeasurement, name: str = "measurement") -> None:
        """Raise :class:`NoContactError` naming ``name`` (the arm) if its force is in noise."""
        var = torch.diagonal(m.wrench_cov, dim1=-2, dim2=-1)[..., :3]
        z = (m.wrench[..., :3].square() / var).sum(-1).sqrt()
        low = z < self.config.min_force_sigma
        if bool(low.any()):
            where = f"trials {torch.nonzero(low).tolist()}" if low.dim() else "the event"
            obj = getattr(m.object, "name", None)
            held = f" (holding {obj!r})" if obj else ""
            raise NoContactError(
                f"no contact on {name}{held}: its measured force is within "
                f"{self.config.min_force_sigma} sigma of zero (whitened norm "
                f"{float(z.min()):.3g}) at {where}; CPFGrasp needs a contact wrench on every arm"
            )

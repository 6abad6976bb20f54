"""Contact particle filters: CPFGrasp (contact on a grasped object from the hand wrench).

The measurement model (the paper's CPFGrasp QP): a contact at surface point ``r`` with outward
normal ``n`` exerts a pure force ``f`` (no moment) from the friction cone
``{sum_i alpha_i f_i, alpha >= 0}``, ``f_i = (mu sin(2 pi i/N_f), mu cos(2 pi i/N_f), -1)`` in a
contact frame whose z is ``n``. In the end-effector frame E this is the wrench
``[R_c f; r x R_c f]``; the particle's cost is the weighted NNLS residual

    QP(r) = min_{alpha >= 0} (w - G E alpha)^T Sigma_m^-1 (w - G E alpha),   G = [R_c; [r]x R_c]

solved exactly and in batch by :func:`scope_torch.nnls.cone_nnls_from_frame`, and its
log-likelihood is ``spread * QP / qp_scale`` (the authors' defaults: -0.5 and 10).

Particles live on the object's surface samples (indices into ``obj.surface_points``), so the
motion model does not depend on the pose hypothesis: a uniform step in a +-5 mm box, then a snap to
the nearest surface sample. Pose hypotheses only enter through the measurement model, which is
what lets SCOPE filter every pose particle of every trial in one call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch

from . import geometry as geo
from .events import ArmMeasurement, check_covariance
from .nnls import cone_nnls_from_frame, friction_cone_edges
from .resample import low_variance_resample, normalize_log_weights

__all__ = [
    "CPFConfig",
    "CPFGrasp",
    "ContactBelief",
    "CPFDraws",
    "NoContactError",
    "SurfaceSnapper",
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

    def __post_init__(self) -> None:
        if self.init not in ("uniform", "scored"):
            raise ValueError(f"CPFConfig.init must be 'uniform' or 'scored', got {self.init!r}")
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


class SurfaceSnapper:
    """Nearest-surface-sample lookup for the motion model, batched and loop-free.

    torch has no spatial index, so this keeps two small tables built once per object with
    ``torch.cdist``: for every cell of a 1 mm grid around the samples, the nearest sample to the
    cell centre; for every sample, its ``k`` nearest samples. A query goes to its cell's sample and
    then to the nearest of that sample's neighbours. The result is the exact nearest sample except
    near sharp features, where it can be a neighbour a fraction of a millimetre farther (tested
    against brute force in tests/test_cpf.py).
    """

    def __init__(
        self, points: torch.Tensor, cell: float = 0.001, pad: float = 0.01, k: int = 12
    ) -> None:
        pts = points.detach().to(torch.float64)
        self.points = pts
        self.cell = cell
        lo = pts.amin(0) - pad
        hi = pts.amax(0) + pad
        dims = torch.ceil((hi - lo) / cell).long() + 1
        self.lo, self.dims = lo, dims
        axes = [lo[i] + cell * torch.arange(int(dims[i]), dtype=torch.float64) for i in range(3)]
        centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        nearest = torch.empty(centres.shape[0], dtype=torch.long)
        chunk = max(1, 4_000_000 // max(1, pts.shape[0]))
        for s in range(0, centres.shape[0], chunk):  # one-off table build, not a hot path
            nearest[s : s + chunk] = torch.cdist(centres[s : s + chunk], pts).argmin(-1)
        self.cell_nearest = nearest
        k = min(k, pts.shape[0])
        knn = torch.empty(pts.shape[0], k, dtype=torch.long)
        chunk = max(1, 4_000_000 // max(1, pts.shape[0]))
        for s in range(0, pts.shape[0], chunk):
            knn[s : s + chunk] = torch.cdist(pts[s : s + chunk], pts).topk(k, largest=False).indices
        self.knn = knn
        self._cache: dict[tuple, tuple[torch.Tensor, ...]] = {}

    def _tables(self, dtype: torch.dtype, device: Any) -> tuple[torch.Tensor, ...]:
        key = (dtype, str(device))
        if key not in self._cache:
            self._cache[key] = (
                self.points.to(dtype=dtype, device=device),
                self.lo.to(dtype=dtype, device=device),
                self.dims.to(device),
                self.cell_nearest.to(device),
                self.knn.to(device),
            )
        return self._cache[key]

    def snap(self, x: torch.Tensor) -> torch.Tensor:
        """Indices ``(...)`` of the (near-)nearest surface samples to points ``x (..., 3)``."""
        pts, lo, dims, cell_nearest, knn = self._tables(x.dtype, x.device)
        ijk = torch.round((x - lo) / self.cell).long()
        ijk = torch.minimum(ijk.clamp(min=0), dims - 1)
        flat = (ijk[..., 0] * dims[1] + ijk[..., 1]) * dims[2] + ijk[..., 2]
        cand = knn[cell_nearest[flat]]  # (..., k)
        d = (pts[cand] - x[..., None, :]).square().sum(-1)
        return torch.gather(cand, -1, d.argmin(-1, keepdim=True))[..., 0]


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


def _object_cache(obj: Any) -> dict:
    cache = getattr(obj, "_cpf_cache", None)
    if cache is None:
        cache = {}
        try:
            obj._cpf_cache = cache
        except AttributeError:  # objects that refuse attributes: no caching
            pass
    return cache


def surface_tables(obj: Any, use_contact_region: bool) -> dict[str, Any]:
    """Per-object, per-region tables (float64, CPU) shared by every CPFGrasp run."""
    cache = _object_cache(obj)
    key = ("region", bool(use_contact_region))
    if key not in cache:
        pts = torch.as_tensor(obj.surface_points).detach().to(torch.float64).cpu()
        nrm = torch.as_tensor(obj.surface_normals).detach().to(torch.float64).cpu()
        region = getattr(obj, "contact_region", None)
        if use_contact_region and region is not None:
            region_idx = torch.nonzero(torch.as_tensor(region).cpu(), as_tuple=False)[:, 0]
        else:
            region_idx = torch.arange(pts.shape[0])
        if region_idx.numel() == 0:
            raise ValueError(f"object {getattr(obj, 'name', '?')!r} has an empty contact region")
        cache[key] = {
            "points": pts[region_idx],
            "normals": nrm[region_idx],
            "frames": geo.rotation_from_z(nrm[region_idx]),
            "global_index": region_idx,
            "snapper": SurfaceSnapper(pts[region_idx]),
            "by_dtype": {},
        }
    return cache[key]


def _tables_as(tab: dict[str, Any], dtype: torch.dtype, device: Any) -> tuple[torch.Tensor, ...]:
    key = (dtype, str(device))
    if key not in tab["by_dtype"]:
        tab["by_dtype"][key] = tuple(
            tab[k].to(dtype=dtype, device=device) for k in ("points", "normals", "frames")
        ) + (tab["global_index"].to(device),)
    return tab["by_dtype"][key]


class CPFGrasp:
    """The paper's CPFGrasp: contact localisation on a grasped object of known pose.

    ``run`` filters any leading batch of pose hypotheses ``T_ee_obj (..., 4, 4)`` in one call.
    """

    def __init__(self, config: CPFConfig | None = None) -> None:
        self.config = config or CPFConfig()
        if not isinstance(self.config, CPFConfig):
            raise TypeError(f"config must be a CPFConfig, got {type(self.config).__name__}")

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
        c = self.config
        if not isinstance(measurement, ArmMeasurement):
            raise TypeError(
                f"measurement must be an ArmMeasurement, got {type(measurement).__name__}"
            )
        obj = measurement.object if obj is None else obj
        dtype, device = measurement.wrench.dtype, measurement.wrench.device
        mb = tuple(measurement.batch_shape)
        if T_ee_obj is None:
            T_ee_obj = torch.as_tensor(obj.T_ee_obj_nominal, dtype=dtype, device=device)
            T_ee_obj = T_ee_obj.expand(*mb, 4, 4)
        T_ee_obj = T_ee_obj.to(dtype=dtype, device=device)
        if check:
            geo.check_transform(T_ee_obj, "T_ee_obj")
            if tuple(T_ee_obj.shape[: len(mb)]) != mb:
                raise ValueError(
                    f"T_ee_obj must have shape (*B, *H, 4, 4) with B = the measurement's batch "
                    f"shape {mb}; got {tuple(T_ee_obj.shape)}"
                )
            check_covariance(measurement.wrench_cov, "measurement.wrench_cov")
            self._check_contact(measurement)
        batch = tuple(T_ee_obj.shape[:-2])
        extra = len(batch) - len(mb)
        w = measurement.wrench.reshape(*mb, *([1] * extra), 6)
        weight = measurement_weight(measurement.wrench_cov)
        weight = weight.reshape(*mb, *([1] * extra), *weight.shape[len(mb) :])

        tab = surface_tables(obj, c.use_contact_region)
        pts, nrm, frames, gidx = _tables_as(tab, dtype, device)
        snapper: SurfaceSnapper = tab["snapper"]
        n_region = pts.shape[0]
        edges = friction_cone_edges(c.mu, c.n_edges, dtype=dtype, device=device)
        if draws is None:
            draws = self.draw(batch, generator, dtype, device)
        elif tuple(draws.init.shape) != (*batch, c.n_particles):
            raise ValueError(
                f"draws were made for batch {tuple(draws.init.shape[:-1])}, run has {batch}"
            )

        R_eo = T_ee_obj[..., None, :3, :3]  # (..., 1, 3, 3)
        p_eo = T_ee_obj[..., None, :3, 3]
        w_p = w[..., None, :]
        weight_p = weight.unsqueeze(len(batch))
        if c.init == "scored":
            # score every region sample once and draw the initial particles from that exact
            # discrete posterior (low-variance resampling with the draw's first offset)
            R_all = R_eo @ frames
            r_all = (R_eo @ pts[..., None])[..., 0] + p_eo
            _, _, cost_all = grasp_wrench_fit(R_all, r_all, w_p, weight_p, edges)
            u0 = draws.init[..., 0]
            idx = low_variance_resample(c.spread * cost_all / c.qp_scale, c.n_particles, u=u0)
        else:
            idx = (draws.init * n_region).long().clamp_(max=n_region - 1)
        log_w = torch.zeros(*batch, c.n_particles, dtype=dtype, device=device)
        history: list[dict[str, torch.Tensor]] | None = [] if c.record_history else None
        for step in range(c.n_steps):
            if step > 0:
                pick = low_variance_resample(log_w, u=draws.resample[step])
                idx = torch.gather(idx, -1, pick)
            if c.step_size > 0:
                x = pts[idx] + (2.0 * draws.motion[step] - 1.0) * c.step_size
                idx = snapper.snap(x)
            R_c = R_eo @ frames[idx]
            r_e = (R_eo @ pts[idx][..., None])[..., 0] + p_eo
            alpha, f_c, cost = grasp_wrench_fit(R_c, r_e, w_p, weight_p, edges)
            log_w = normalize_log_weights(c.spread * cost / c.qp_scale)
            if history is not None:
                history.append(
                    {"indices": gidx[idx], "points_ee": r_e, "log_weights": log_w, "costs": cost}
                )
        T_we = measurement.T_world_ee.reshape(*mb, *([1] * extra), 4, 4)[..., None, :, :]
        f_e = (R_c @ f_c[..., None])[..., 0]
        return ContactBelief(
            indices=gidx[idx],
            points_obj=pts[idx],
            points_ee=r_e,
            points_world=(T_we[..., :3, :3] @ r_e[..., None])[..., 0] + T_we[..., :3, 3],
            forces_contact=f_c,
            forces_ee=f_e,
            forces_world=(T_we[..., :3, :3] @ f_e[..., None])[..., 0],
            costs=cost,
            log_weights=log_w,
            history=history,
        )

    def _check_contact(self, m: ArmMeasurement) -> None:
        var = torch.diagonal(m.wrench_cov, dim1=-2, dim2=-1)[..., :3]
        z = (m.wrench[..., :3].square() / var).sum(-1).sqrt()
        low = z < self.config.min_force_sigma
        if bool(low.any()):
            where = torch.nonzero(low).tolist() if low.dim() else "the event"
            raise NoContactError(
                f"no contact: the measured force is within {self.config.min_force_sigma} sigma "
                f"of zero (whitened norm {float(z.min()):.3g}) at {where}; CPFGrasp needs a "
                "contact wrench"
            )

"""SCOPE's pose-pair losses (the paper's penetration, contact-consistency and force-alignment
equations), batched over pose pairs and differentiable.

Shapes: contact beliefs of the poker ``(..., Np)`` particles and the tool ``(..., Nt)``; every
function returns one value per pair ``(...)``; the caller arranges ``...`` (SCOPE scores all
``N_opp x N_opp`` pairs by broadcasting ``(..., N_opp, 1, N)`` against ``(..., 1, N_opp, N)``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

from . import fast
from . import geometry as geo

__all__ = [
    "PointClusters",
    "point_clusters",
    "all_pairs",
    "contact_consistency",
    "force_alignment",
    "penetration_count",
    "model_error_cov",
    "penetrated_area",
    "penetration_loss",
    "penetration_smooth",
    "penetration_term",
    "scope_score",
    "pair_score",
    "LOSS_NAMES",
    "PAIR_LOSSES",
    "PairContext",
    "PairLoss",
    "SmoothPairContext",
    "register_pair_loss",
]


def _safe_norm(x: torch.Tensor, eps: float = 1e-18) -> torch.Tensor:
    """Euclidean norm along the last axis with a finite gradient at zero.

    The sum of squares goes through a matrix product with ones: eager torch's reduction over a
    trailing axis of size 3 is several times slower on the CPU (measured)."""
    ones = torch.ones(x.shape[-1], 1, dtype=x.dtype, device=x.device)
    return ((x.square() @ ones)[..., 0] + eps).sqrt()


def _pairwise_weighted_norm(
    a: torch.Tensor, wa: torch.Tensor, b: torch.Tensor, wb: torch.Tensor
) -> torch.Tensor:
    diff = a[..., :, None, :] - b[..., None, :, :]  # (..., Na, Nb, 3)
    return (wa[..., :, None] * wb[..., None, :] * _safe_norm(diff)).sum((-1, -2))


def contact_consistency(
    points_poker: torch.Tensor,
    weights_poker: torch.Tensor,
    points_tool: torch.Tensor,
    weights_tool: torch.Tensor,
) -> torch.Tensor:
    """L_C = sum_{p, t} p_S t_S ||p_c - t_c||: world-frame contact points ``(..., N, 3)`` and
    their normalised particle weights ``(..., N)``; metres."""
    return _pairwise_weighted_norm(points_poker, weights_poker, points_tool, weights_tool)


def force_alignment(
    forces_poker: torch.Tensor,
    weights_poker: torch.Tensor,
    forces_tool: torch.Tensor,
    weights_tool: torch.Tensor,
) -> torch.Tensor:
    """L_F = sum_{p, t} p_S t_S ||-p_F - t_F||: world-frame contact forces ``(..., N, 3)``; N."""
    return _pairwise_weighted_norm(forces_poker, weights_poker, -forces_tool, weights_tool)


def all_pairs(a: torch.Tensor, wa: torch.Tensor, b: torch.Tensor, wb: torch.Tensor) -> torch.Tensor:
    """L_C (or L_F) of every pair of hypotheses at once: ``a (..., Na, N, 3)`` with weights
    ``wa (..., Na, N)`` against ``b (..., Nb, M, 3)``, ``wb (..., Nb, M)`` -> ``(..., Na, Nb)``,
    ``out[i, j] = sum_{p, t} wa[i, p] wb[j, t] ||a[i, p] - b[j, t]||``.

    The same numbers as broadcasting :func:`contact_consistency` over ``(..., Na, 1, N)`` and
    ``(..., 1, Nb, M)``, from one ``torch.cdist`` (exact differences, not the matrix-product
    shortcut) and two weighted sums: what SCOPE scores its N_opp^2 pairs with. For the force
    loss pass ``-forces_tool`` as ``b``. Its gradient at coincident points is not defined; the
    differentiable losses above are the ones to refine with.
    """
    *batch, na, n, _ = a.shape
    nb, m = b.shape[-3], b.shape[-2]
    D = torch.cdist(
        a.reshape(*batch, na * n, 3),
        b.reshape(*batch, nb * m, 3),
        compute_mode="donot_use_mm_for_euclid_dist",
    )  # (..., Na N, Nb M)
    t = (wa.reshape(*batch, na, n, 1) * D.reshape(*batch, na, n, nb * m)).sum(-2)
    return (t * wb.reshape(*batch, 1, nb * m)).reshape(*batch, na, nb, m).sum(-1)


def penetration_count(sdf_values: torch.Tensor, threshold: float = 0.0) -> torch.Tensor:
    """How many of the poker's points have a tool SDF below ``threshold`` (m; 0: inside),
    ``(..., M) -> (...)``: the paper's N_PP in points, which depends on the sampling density;
    SCOPE scores :func:`penetrated_area` instead."""
    return (sdf_values < threshold).sum(-1).to(sdf_values.dtype)


def penetrated_area(
    sdf_values: torch.Tensor, areas: torch.Tensor, threshold: float = 0.0
) -> torch.Tensor:
    """N_PP in physical units: the poker surface area whose tool SDF is below ``threshold``
    (m; 0: inside the tool), ``sum_i areas_i [sdf_i < threshold]``, ``(..., M), (M,) -> (...)``
    in the units of ``areas`` (SCOPE passes mm^2). With area-weighted surface samples
    (:meth:`scope_torch.objects.ObjectModel.area_samples`) this estimates the same area at any
    sampling density, quantised at about one sample's area."""
    inside = (sdf_values < threshold).to(areas.dtype)
    return (inside * areas).sum(-1)


def penetration_loss(
    sdf_values: torch.Tensor,
    eps_pp: float,
    areas: torch.Tensor | None = None,
    threshold: float = 0.0,
) -> torch.Tensor:
    """The paper's L_P = max(0, N_PP - eps_PP) (piecewise constant: no useful gradient); N_PP is
    :func:`penetrated_area` with ``areas`` (then ``eps_pp`` is in the same units), or the point
    count without."""
    if areas is None:
        n_pp = penetration_count(sdf_values, threshold)
    else:
        n_pp = penetrated_area(sdf_values, areas, threshold)
    return (n_pp - eps_pp).clamp(min=0)


def penetration_smooth(
    sdf_values: torch.Tensor, margin: float = 0.0, areas: torch.Tensor | None = None
) -> torch.Tensor:
    """A hinge on the signed distance: zero without overlap, growing with depth, with a
    gradient that pushes points out along the SDF gradient. Without ``areas``
    ``sum relu(margin - sdf)`` (m, summed over points); with ``areas (M,)`` the area-weighted
    ``sum_i areas_i relu(margin - sdf_i)``: the overlap's volume measured along the poker's
    surface (units of ``areas`` x m), independent of the sampling density like
    :func:`penetrated_area`, whose smooth counterpart it is (one unit of area pushed one unit of
    depth inside)."""
    h = (margin - sdf_values).clamp(min=0)
    if areas is None:
        return h.sum(-1)
    return (h * areas).sum(-1)


def penetration_term(
    T_rel: torch.Tensor,
    points: torch.Tensor | PointClusters,
    areas: torch.Tensor | None,
    tool: Any,
    eps_pp: float = 0.0,
    threshold: float = 0.0,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(N_PP, L_P)``, each ``(...)``: the penetrated area of the point set ``points (M, 3)`` with
    per-point ``areas (M,)`` placed in ``tool``'s frame by ``T_rel (..., 4, 4)`` (tool SDF below
    ``threshold``, m) and ``L_P = max(0, N_PP - eps_pp)``; placements where ``mask`` is False
    get 0. The reusable penetration term (SCOPE's pair scoring; any estimator that checks a
    poker placement against a tool, e.g. across touches or for a missed poke): one clustered
    SDF query (:class:`PointClusters`) for all placements. ``points`` may be a PointClusters
    built once (then ``areas`` is ignored: the clusters carry the weights)."""
    clusters = points if isinstance(points, PointClusters) else point_clusters(points, areas)
    n_pp = clusters.area_below(T_rel, tool, threshold, mask)
    return n_pp, (n_pp - eps_pp).clamp(min=0)


def scope_score(
    l_p: torch.Tensor | None,
    l_c: torch.Tensor | None,
    l_f: torch.Tensor | None,
    eta_p: float,
    eta_c: float,
    eta_f: float = 1.0,
) -> torch.Tensor:
    """S_OPP = eta_P L_P + eta_C L_C + eta_F L_F; a term given as None is switched off."""
    terms: list[Any] = []
    for w, term in ((eta_p, l_p), (eta_c, l_c), (eta_f, l_f)):
        if term is not None:
            terms.append(w * term)
    if not terms:
        raise ValueError("scope_score needs at least one enabled loss term")
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out


class PointClusters:
    """A point set (the poker's surface samples), optionally with a weight (area) per point, in
    small clusters with bounding spheres, to evaluate an object's SDF at many rigid placements of
    it without querying the points that cannot be inside.

    For placements ``T_rel (..., 4, 4)`` (points into the object's frame) a cluster is placed
    only if its sphere comes within one SDF grid cell (plus the threshold asked for) of the
    object mesh's bounding box, and only its points within that padded box are looked up. A
    point farther than one grid cell plus ``threshold`` outside the box sits in a cell whose
    eight nodes are all farther than ``threshold`` from the mesh, where the trilinear SDF
    exceeds ``threshold``: counts, areas and depths below the threshold are exactly those of a
    query of every point (tested). Objects without ``bounds`` and ``resolution`` get every point
    queried.
    """

    def __init__(
        self, pts: torch.Tensor, cell: float = 0.01, weights: torch.Tensor | None = None
    ) -> None:
        pts = pts.detach()
        self.points = pts
        self.weights = (
            torch.ones(pts.shape[0], dtype=pts.dtype)
            if weights is None
            else weights.detach().to(pts.dtype).reshape(pts.shape[0])
        )
        key = torch.floor((pts - pts.amin(0)) / cell).long()
        _, cid = torch.unique(key, dim=0, return_inverse=True)
        n_c = int(cid.max()) + 1
        order = torch.argsort(cid, stable=True)
        counts = torch.bincount(cid, minlength=n_c)
        slot = torch.arange(pts.shape[0]) - torch.repeat_interleave(
            torch.cumsum(counts, 0) - counts, counts
        )
        p_max = int(counts.max())
        self.members = torch.zeros(n_c, p_max, dtype=torch.long)
        self.mask = torch.zeros(n_c, p_max, dtype=torch.bool)
        self.members[cid[order], slot] = order
        self.mask[cid[order], slot] = True
        self.centres = torch.zeros(n_c, 3, dtype=pts.dtype).index_add_(0, cid, pts) / counts[
            :, None
        ].to(pts.dtype)
        self.radii = torch.zeros(n_c, dtype=pts.dtype).scatter_reduce_(
            0, cid, (pts - self.centres[cid]).norm(dim=-1), reduce="amax"
        )
        self._fast: dict[torch.dtype, tuple[torch.Tensor, ...]] = {}  # the kernel's layout

    def sdf_where_below_possible(
        self,
        T_rel: torch.Tensor,
        obj: Any,
        mask: torch.Tensor | None = None,
        threshold: float = 0.0,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, tuple[int, ...]]:
        """``(placement (n,), point (n,), sdf (n,), batch)``: the SDF values of the placed points
        that can be below ``threshold`` (m, >= 0 for the pruning to be exact; a negative one is
        treated as 0), with the flat index of their placement in ``batch`` (``T_rel``'s batch
        shape broadcast with ``mask``'s) and the index of the point; placements where ``mask``
        is False are skipped."""
        batch = tuple(T_rel.shape[:-2]) if mask is None else tuple(mask.shape)
        T_flat = T_rel.expand(*batch, 4, 4).reshape(-1, 4, 4)
        pts = self.points.to(T_rel)
        bounds = getattr(obj, "bounds", None)
        res = getattr(obj, "resolution", None)
        if bounds is None or res is None:
            d, _ = obj.sdf(geo.transform_points(T_flat, pts), compute_grad=False)
            place = torch.arange(T_flat.shape[0], device=T_rel.device)[:, None].expand_as(d)
            point = torch.arange(pts.shape[0], device=T_rel.device)[None, :].expand_as(d)
            if mask is not None:
                keep = mask.reshape(-1)
                d, place, point = d[keep], place[keep], point[keep]
            return place.reshape(-1), point.reshape(-1), d.reshape(-1), batch
        b = torch.as_tensor(bounds).to(T_rel)
        pad = 1.001 * float(res) + max(float(threshold), 0.0)
        lo, hi = b[0] - pad, b[1] + pad
        c = geo.transform_points(T_flat, self.centres.to(T_rel))  # (S, C, 3)
        gap = (lo - c).clamp(min=0) + (c - hi).clamp(min=0)
        near = gap.square().sum(-1) <= self.radii.to(T_rel).square()  # (S, C)
        if mask is not None:
            near = near & mask.reshape(-1, 1)
        hit = near.nonzero()  # (K, 2): placement, cluster
        empty = torch.zeros(0, dtype=T_rel.dtype, device=T_rel.device)
        if hit.shape[0] == 0:
            return hit[:, 0], hit[:, 1], empty, batch
        members = self.members.to(T_rel.device)[hit[:, 1]]  # (K, P)
        valid = self.mask.to(T_rel.device)[hit[:, 1]]
        q = geo.transform_points(T_flat[hit[:, 0]], pts[members])  # (K, P, 3)
        k_idx, p_idx = (valid & ((q >= lo) & (q <= hi)).all(-1)).nonzero(as_tuple=True)
        if k_idx.numel() == 0:
            return hit[:0, 0], hit[:0, 1], empty, batch
        d, _ = obj.sdf(q[k_idx, p_idx], compute_grad=False)
        return hit[k_idx, 0], members[k_idx, p_idx], d, batch

    def sdf_where_negative_possible(
        self, T_rel: torch.Tensor, obj: Any, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, tuple[int, ...]]:
        """``(placement (n,), sdf (n,), batch)``: :meth:`sdf_where_below_possible` at 0."""
        place, _, d, batch = self.sdf_where_below_possible(T_rel, obj, mask)
        return place, d, batch

    def area_below(
        self,
        T_rel: torch.Tensor,
        obj: Any,
        threshold: float = 0.0,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``(...)``: the summed weights (areas) of the points whose SDF in ``obj`` is below
        ``threshold`` (m) per placement (0 where ``mask`` is False). On the CPU this is one
        fused kernel call (:mod:`scope_torch.fast`) where it is available: the same clusters,
        box test and trilinear SDF, point by point."""
        fast_out = self._area_below_fast(T_rel, obj, threshold, mask)
        if fast_out is not None:
            return fast_out
        place, point, d, batch = self.sdf_where_below_possible(T_rel, obj, mask, threshold)
        w = self.weights.to(device=T_rel.device, dtype=T_rel.dtype)[point]
        n = torch.zeros(math.prod(batch), dtype=T_rel.dtype, device=T_rel.device)
        return n.index_add_(0, place, (d < threshold).to(T_rel.dtype) * w).reshape(batch)

    def _area_below_fast(
        self, T_rel: torch.Tensor, obj: Any, threshold: float, mask: torch.Tensor | None
    ) -> torch.Tensor | None:
        grid = getattr(obj, "_grid_flat", None)
        bounds = getattr(obj, "bounds", None)
        if (
            grid is None
            or bounds is None
            or T_rel.device.type != "cpu"
            or grid.device.type != "cpu"
            or T_rel.dtype not in (torch.float32, torch.float64)
        ):
            return None
        if not fast.enabled():
            return None
        batch = tuple(T_rel.shape[:-2]) if mask is None else tuple(mask.shape)
        dt = T_rel.dtype
        consts = self._fast.get(dt)
        if consts is None:
            consts = self._fast[dt] = (
                self.points.to(dt).contiguous(),
                self.weights.to(dt).contiguous(),
                self.centres.to(dt).contiguous(),
                self.radii.to(dt).contiguous(),
                self.members.contiguous(),
                self.mask.sum(1).contiguous(),
            )
        lo, hi, _, top, _ = obj._consts(dt)
        b = torch.as_tensor(bounds).to(dt)
        pad = 1.001 * float(obj.resolution) + max(float(threshold), 0.0)
        T_flat = T_rel.detach().expand(*batch, 4, 4).reshape(-1, 4, 4).contiguous()
        pm = (
            torch.empty(0, dtype=torch.bool)
            if mask is None
            else mask.reshape(-1).to(torch.bool).contiguous()
        )
        out = fast.call(
            "area_below",
            T_flat,
            *consts,
            pm,
            grid,
            lo.contiguous(),
            hi.contiguous(),
            top.contiguous(),
            list(obj._strides),
            1.0 / float(obj.resolution),
            (b[0] - pad).contiguous(),
            (b[1] + pad).contiguous(),
            float(threshold),
            float(getattr(obj, "sdf_lipschitz", 0.0)),
        )
        return out.reshape(batch)

    def count_inside(self, T_rel: torch.Tensor, obj: Any) -> torch.Tensor:
        """``(...)``: how many points lie inside ``obj`` (SDF < 0) per placement."""
        place, d, batch = self.sdf_where_negative_possible(T_rel, obj)
        n = torch.zeros(math.prod(batch), dtype=T_rel.dtype, device=T_rel.device)
        return n.index_add_(0, place, (d < 0).to(T_rel.dtype)).reshape(batch)

    def deepest(
        self, T_rel: torch.Tensor, obj: Any, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``(...)`` depth (m, >= 0) of the deepest point inside ``obj`` per placement (0 where
        ``mask`` is False)."""
        place, d, batch = self.sdf_where_negative_possible(T_rel, obj, mask)
        depth = torch.zeros(math.prod(batch), dtype=T_rel.dtype, device=T_rel.device)
        return depth.scatter_reduce(0, place, (-d).clamp(min=0), reduce="amax").reshape(batch)


def point_clusters(pts: torch.Tensor, weights: torch.Tensor | None = None) -> PointClusters:
    """A :class:`PointClusters` of ``pts (P, 3)`` with optional per-point ``weights (P,)``, built
    on the CPU (the clustering is integer work; the queries follow the placements' device).
    Nothing is cached here: an estimator that queries one point set many times builds it once
    and passes the object (as SCOPE does for N_PP)."""
    p = pts.detach()
    w = None if weights is None else weights.detach().to(p.dtype).reshape(-1)
    return PointClusters(p.cpu(), weights=None if w is None else w.cpu())


# ---------------------------------------------------------------------------------------------
# the registry of pair losses: what SCOPE scores its pose pairs with
# ---------------------------------------------------------------------------------------------
@dataclass
class PairContext:
    """What a pair loss sees, for every (poker i, tool j) pose pair of a batch ``(*B)``.

    event: the ContactEvent (batch ``(*B)``); T_poker ``(*B, Np, 4, 4)`` and T_tool
    ``(*B, Nt, 4, 4)`` the pose hypotheses (``T_ee_obj``); belief_poker / belief_tool the
    ContactBeliefs ``(*B, Np|Nt, N)``; config the ScopeConfig; penetration_points the poker's
    clustered N_PP point set (or None when no loss needs it); extras: further per-pair outputs a
    loss records (the penetration loss puts ``"n_pp"`` there).
    """

    event: Any
    T_poker: torch.Tensor
    T_tool: torch.Tensor
    belief_poker: Any
    belief_tool: Any
    config: Any
    penetration_points: PointClusters | None = None
    extras: dict[str, torch.Tensor] = field(default_factory=dict)


@dataclass
class SmoothPairContext:
    """What a pair loss's smooth variant (:attr:`PairLoss.smooth`) sees: ``K`` pose pairs per
    trial of a batch ``(*B)``, the k-th poker pose paired with the k-th tool pose (not every
    combination, as in :class:`PairContext`). The gradient refinement
    (:func:`scope_torch.refine.pair_terms`) builds it and differentiates through it.

    event: the ContactEvent (batch ``(*B)``); T_poker, T_tool ``(*B, K, 4, 4)`` the pairs'
    ``T_ee_obj``, differentiable w.r.t. the poses being refined; scope_config the ScopeConfig,
    refine_config the RefineConfig; penetration_points ``(M, 3)`` the poker's points the smooth
    penetration places in the tool (None: the poker's ``surface_points``); refit: a callable
    returning the re-fitted contact particles (below), called at most once.

    ``contacts``: ``{"poker", "tool"}``, each a dict of the object's contact particles re-fitted
    at the pairs' poses (CPFGrasp's measurement model at fixed surface samples; all
    differentiable): "points_world" ``(*B, K, N, 3)``, "forces_world" ``(*B, K, N, 3)``, "costs"
    ``(*B, K, N)`` (the cone NNLS residuals), "log_weights" ``(*B, K, N)`` (normalised), and
    "points_ee", "forces_ee", "forces_contact". ``weights``: ``{"poker", "tool"}`` the particle
    weights ``exp(log_weights)`` ``(*B, K, N)``. Both are computed on first use, so a term that
    reads neither (the smooth penetration) costs no NNLS.
    """

    event: Any
    T_poker: torch.Tensor
    T_tool: torch.Tensor
    scope_config: Any
    refine_config: Any
    penetration_points: torch.Tensor | None = None
    refit: Callable[[], dict[str, dict[str, torch.Tensor]]] | None = field(default=None, repr=False)
    _contacts: dict[str, dict[str, torch.Tensor]] | None = field(
        default=None, init=False, repr=False
    )
    _weights: dict[str, torch.Tensor] | None = field(default=None, init=False, repr=False)

    @property
    def contacts(self) -> dict[str, dict[str, torch.Tensor]]:
        if self._contacts is None:
            if self.refit is None:
                raise ValueError("this SmoothPairContext has no contact re-fit (refit=None)")
            self._contacts = self.refit()
        return self._contacts

    @property
    def weights(self) -> dict[str, torch.Tensor]:
        if self._weights is None:
            c = self.contacts
            self._weights = {k: c[k]["log_weights"].exp() for k in c}
        return self._weights


@dataclass(frozen=True)
class PairLoss:
    """One term of S_OPP: ``name`` (an entry of ``ScopeConfig.losses``), ``symbol`` (tables,
    e.g. "L_C"), ``weight`` (the name of the ScopeConfig field that weighs it, e.g. "eta_c"),
    ``compute(ctx) -> (*B, Np, Nt)``, and whether it needs the poker's penetration point set.

    Optionally a differentiable stand-in for the gradient refinement (:mod:`scope_torch.refine`):
    ``smooth(ctx: SmoothPairContext) -> (*B, K)``, which makes ``name`` a valid entry of
    ``RefineConfig.terms``, weighed there by the RefineConfig field ``smooth_weight``; where that
    is None (no field named, or the field's value is None) by the ScopeConfig's ``weight``. A
    loss without ``smooth`` is scored by SCOPE and skipped by the refinement.
    """

    name: str
    symbol: str
    weight: str
    compute: Callable[[PairContext], torch.Tensor]
    needs_points: bool = False
    smooth: Callable[[SmoothPairContext], torch.Tensor] | None = None
    smooth_weight: str | None = None


#: the pair losses in scoring order; :func:`register_pair_loss` adds one
PAIR_LOSSES: dict[str, PairLoss] = {}


def register_pair_loss(loss: PairLoss) -> PairLoss:
    """Add a pair loss (a new name; its ``weight`` must be a ScopeConfig field, its
    ``smooth_weight``, if any, a RefineConfig field)."""
    if not isinstance(loss, PairLoss):
        raise TypeError(f"register_pair_loss needs a PairLoss, got {type(loss).__name__}")
    if loss.smooth is not None and not callable(loss.smooth):
        raise TypeError(f"pair loss {loss.name!r}: smooth must be callable or None")
    if loss.smooth_weight is not None and (
        loss.smooth is None or not isinstance(loss.smooth_weight, str)
    ):
        raise ValueError(
            f"pair loss {loss.name!r}: smooth_weight must be a RefineConfig field name, and "
            "only with a smooth variant"
        )
    if loss.name in PAIR_LOSSES:
        raise ValueError(f"a pair loss {loss.name!r} is already registered")
    PAIR_LOSSES[loss.name] = loss
    return loss


def pair_score(terms: dict[str, torch.Tensor], config: Any) -> torch.Tensor:
    """``S_OPP = sum_l w_l L_l`` over the losses of ``config.losses``, in registry order, each
    weighed by its ScopeConfig field (the paper: eta_P L_P + eta_C L_C + eta_F L_F)."""
    out = None
    for name, loss in PAIR_LOSSES.items():
        if name in config.losses:
            t = getattr(config, loss.weight) * terms[name]
            out = t if out is None else out + t
    if out is None:
        raise ValueError("pair_score needs at least one enabled loss term")
    return out


def _contact_term(ctx: PairContext) -> torch.Tensor:
    bp, bt = ctx.belief_poker, ctx.belief_tool
    return all_pairs(bp.points_world, bp.weights, bt.points_world, bt.weights)


def _force_term(ctx: PairContext) -> torch.Tensor:
    bp, bt = ctx.belief_poker, ctx.belief_tool
    return all_pairs(bp.forces_world, bp.weights, -bt.forces_world, bt.weights)


def _penetration_term(ctx: PairContext) -> torch.Tensor:
    ev, c = ctx.event, ctx.config
    lead = (*ev.batch_shape, 1, 4, 4)
    T_wp = ev.poker.T_world_ee.reshape(lead) @ ctx.T_poker
    T_wt = ev.tool.T_world_ee.reshape(lead) @ ctx.T_tool
    # poker surface points in the tool's frame, for every pair: (*B, Np, Nt, 4, 4)
    T_rel = geo.invert(T_wt)[..., None, :, :, :] @ T_wp[..., :, None, :, :]
    n_pp, l_p = penetration_term(
        T_rel, ctx.penetration_points, None, ev.tool.object, c.eps_pp, c.penetration_threshold
    )
    ctx.extras["n_pp"] = n_pp
    return l_p


def _contact_smooth(ctx: SmoothPairContext) -> torch.Tensor:
    """L_C of the re-fitted particles (m): already differentiable."""
    c, w = ctx.contacts, ctx.weights
    return contact_consistency(
        c["poker"]["points_world"], w["poker"], c["tool"]["points_world"], w["tool"]
    )


def _force_smooth(ctx: SmoothPairContext) -> torch.Tensor:
    """L_F of the forces re-fitted at the moved particles (N)."""
    c, w = ctx.contacts, ctx.weights
    return force_alignment(
        c["poker"]["forces_world"], w["poker"], c["tool"]["forces_world"], w["tool"]
    )


def _penetration_smooth(ctx: SmoothPairContext) -> torch.Tensor:
    """The smooth counterpart of N_PP (mm^3): :func:`penetration_smooth` with
    ``RefineConfig.margin`` of the poker's points carried into the tool frame, each weighted by
    the poker area it stands for (mesh area / points, mm^2), times depth in mm."""
    ev = ctx.event
    nb = len(ev.batch_shape)
    pts = ctx.penetration_points
    if pts is None:
        pts = torch.as_tensor(ev.poker.object.surface_points)
    pts = pts.to(ctx.T_poker)
    T_wp, T_wt = (
        t.reshape(*t.shape[:nb], 1, *t.shape[nb:]) @ T  # (*B, 1, 4, 4) @ (*B, K, 4, 4)
        for t, T in ((ev.poker.T_world_ee, ctx.T_poker), (ev.tool.T_world_ee, ctx.T_tool))
    )
    p = geo.transform_points(geo.invert(T_wt) @ T_wp, pts)  # (*B, K, M, 3)
    d, _ = ev.tool.object.sdf(p, compute_grad=False)
    area_mm2 = float(ev.poker.object.mesh.area) * 1e6 / pts.shape[0]
    areas = torch.full((pts.shape[0],), area_mm2, dtype=d.dtype, device=d.device)
    return 1e3 * penetration_smooth(d, ctx.refine_config.margin, areas)  # mm^3


def cached_clusters(obj: Any, key: tuple, build: Callable[[], PointClusters]) -> PointClusters:
    """``build()`` once per ``key`` in the object model's ``derived_tables`` (point clusters are
    ~10 ms to build; an object without that store gets them built per call)."""
    tables = getattr(obj, "derived_tables", None)
    if isinstance(tables, dict) and key in tables:
        return tables[key]
    out = build()
    if isinstance(tables, dict):
        tables[key] = out
    return out


def surface_clusters(obj: Any, dtype: torch.dtype) -> PointClusters:
    """:class:`PointClusters` of ``obj.surface_points`` in ``dtype``, kept on the model."""
    return cached_clusters(
        obj,
        ("surface_clusters", dtype),
        lambda: point_clusters(torch.as_tensor(obj.surface_points).to(dtype)),
    )


def _cone_costs(R: torch.Tensor, p: torch.Tensor, cone: Any, w: torch.Tensor, W: torch.Tensor):
    """The friction-cone fit's cost ``(...)``: ``W`` the diagonal ``(..., 6)`` of Sigma_m^-1
    (the fused kernel on the CPU, else eager) or the full ``(..., 6, 6)`` (eager)."""
    full = W.dim() == w.dim() + 1
    if not full and fast.enabled() and R.device.type == "cpu" and not torch.is_grad_enabled():
        return fast.cone_fit(R, p, cone, w, W, check=False)[1]
    from .cone import cone_nnls_from_frame

    kind = "full" if full else "diagonal"
    return cone_nnls_from_frame(R, p, cone, w, W, weight_kind=kind, check=False).cost


def model_error_cov(
    wrench: torch.Tensor, cov: torch.Tensor, force_sigma: float, lever_sigma: float
) -> torch.Tensor:
    """``Sigma_m`` plus a model-error floor that scales with the measured force ``|f|``:
    ``(force_sigma |f|)^2`` on each force axis (a relative force error; 0.05 is ~3 deg of
    direction) and ``(lever_sigma |f|)^2`` on each torque axis (a lever-arm error in metres,
    i.e. a contact point that is ``lever_sigma`` off). ``wrench (..., 6)``, ``cov (..., 6, 6)``;
    returns ``(..., 6, 6)``, diagonal where ``cov`` is."""
    for name, v in (("force_sigma", force_sigma), ("lever_sigma", lever_sigma)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"model_error_cov needs a finite {name} >= 0, got {v!r}")
    f = wrench[..., :3].norm(dim=-1, keepdim=True)  # (..., 1)
    add = torch.cat(
        (
            force_sigma * f,
            force_sigma * f,
            force_sigma * f,
            lever_sigma * f,
            lever_sigma * f,
            lever_sigma * f,
        ),
        -1,
    ).square()
    return cov + torch.diag_embed(add.to(cov))


def joint_contact(
    event: Any,
    T_poker: torch.Tensor,
    T_tool: torch.Tensor,
    mu: float,
    n_f: int,
    gap_sigma: float,
    tangency_sigma: float | None = None,
    model_sigma: tuple[float, float] | None = None,
    pairwise: bool = False,
    normals: str = "tool",
) -> dict[str, torch.Tensor]:
    """One contact, from the geometry of a pose pair, explaining both arms' wrenches.

    For every pair ``(i, j)`` of ``T_poker (*B, Np, 4, 4)`` and ``T_tool (*B, Nt, 4, 4)``: the
    poker's surface point deepest in (or nearest to) the tool, ``gap`` its tool SDF (m), and its
    projection ``c`` onto the tool's surface, with the tool's normal there. A single point
    contact at ``c`` must explain the tool arm's wrench (a force in the friction cone about
    the tool's outward normal) and the poker arm's (one about the poker's, the reverse
    normal): ``qp_tool`` and ``qp_poker`` are those fits' whitened residuals (the CPFGrasp QP
    at one fixed point each). ``L_J = qp_tool + qp_poker + (gap / gap_sigma)^2``, plus, with
    ``tangency_sigma``, ``|n_tool + n_poker|^2 / tangency_sigma^2``: touching surfaces are
    tangent, their outward normals opposite (``n_poker`` is the normal of the poker's surface
    sample, so it carries the sampling's resolution).

    ``model_sigma = (force_sigma, lever_sigma)`` adds the model's own error to each arm's
    Sigma_m before whitening (:func:`model_error_cov`): the contact point of a pose pair is
    only as exact as the surface sampling and the SE(2) model (the rig's calibration error is
    outside it), a millimetre or so, while the poking arm's F/T sensor fixes the force's line
    of action to a fraction of that; without the floor one such touch outweighs all others.

    ``pairwise=True`` scores only the pairs ``(T_poker[..., i], T_tool[..., i])`` (both
    ``(*B, N, 4, 4)``), the same values as the diagonal of the full table at a ``1/N`` of the
    work (the pose search's chains).

    ``normals``: which contact normal the friction cones are about. "tool" (default): the
    tool SDF's gradient at the contact. "both": also the poker's own normal at its contact
    sample (reversed), and each pair takes the better of the two explanations (the tangency
    term belongs to the first only). Where the poker's smooth tip or rod rests on an edge or
    corner of the tool, the physical normal is the poker's, and the tool's gradient there is
    tens of degrees off it (docs/multitouch.md, "Edges"); on a face both agree.

    Returns ``{"L_J", "gap", "tangency", "qp_tool", "qp_poker"}``, each ``(*B, Np, Nt)``
    (``(*B, N)`` with ``pairwise``).
    """
    from .cone import FrictionCone
    from .cpf import measurement_weight

    dt = T_poker.dtype
    poker, tool = event.poker.object, event.tool.object
    lead = (*event.batch_shape, 1, 4, 4)
    T_wp = event.poker.T_world_ee.reshape(lead) @ T_poker  # (*B, Np, 4, 4)
    T_wt = event.tool.T_world_ee.reshape(lead) @ T_tool
    if pairwise:
        if T_poker.shape != T_tool.shape:
            raise ValueError(
                "joint_contact(pairwise=True) needs T_poker and T_tool of one shape, got "
                f"{tuple(T_poker.shape)} and {tuple(T_tool.shape)}"
            )
        T_rel = geo.invert(T_wt) @ T_wp  # poker -> tool, (*B, N, 4, 4)
        Tt = T_tool
        T_et = geo.invert(event.poker.T_world_ee).reshape(lead) @ T_wt  # tool -> poker E
    else:
        T_rel = geo.invert(T_wt)[..., None, :, :, :] @ T_wp[..., :, None, :, :]  # poker -> tool
        Tt = T_tool[..., None, :, :, :]
        T_et = (
            geo.invert(event.poker.T_world_ee).reshape(lead)[..., None, :, :]
            @ T_wt[..., None, :, :, :]
        )  # tool frame -> poker E frame, (*B, 1, Nt, 4, 4)
    pair = (1,) if pairwise else (1, 1)
    pts = torch.as_tensor(poker.surface_points).to(dt)
    with torch.no_grad():
        gap, i = tool.min_sdf(T_rel, pts, surface_clusters(poker, dt))
    q = (T_rel[..., :3, :3] @ pts[i][..., None])[..., 0] + T_rel[..., :3, 3]  # tool frame
    d, g = tool.sdf(q)
    n = g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    c = q - d[..., None] * n  # on the tool's surface
    # tangency: the poker's outward normal at its point, in the tool frame, against -n
    n_po = torch.as_tensor(poker.surface_normals).to(dt)[i]
    n_p = (T_rel[..., :3, :3] @ n_po[..., None])[..., 0]
    tangency = (n + n_p).square().sum(-1)  # 0 when the normals are opposite; 4 when aligned
    # the tool arm: contact frame (z = the tool's outward normal) and point in its E frame
    R_t = Tt[..., :3, :3] @ geo.rotation_from_z(n)
    r_t = (Tt[..., :3, :3] @ c[..., None])[..., 0] + Tt[..., :3, 3]
    # the poker arm: the same world point, the reverse normal, in the poker's E frame
    R_p = T_et[..., :3, :3] @ geo.rotation_from_z(-n)
    r_p = (T_et[..., :3, :3] @ c[..., None])[..., 0] + T_et[..., :3, 3]
    if normals not in ("tool", "both"):
        raise ValueError(f"joint_contact: normals must be 'tool' or 'both', got {normals!r}")
    both = normals == "both"
    if both:  # the second explanation: the normal is the poker's (reversed), same point
        n2 = -n_p / n_p.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        R_t = torch.stack((R_t, Tt[..., :3, :3] @ geo.rotation_from_z(n2)))
        R_p = torch.stack((R_p, T_et[..., :3, :3] @ geo.rotation_from_z(-n2)))
        r_t, r_p = torch.stack((r_t, r_t)), torch.stack((r_p, r_p))
    cone = FrictionCone(mu, n_f, dtype=dt, device=T_poker.device)
    b = len(event.batch_shape)
    out = {"gap": gap, "tangency": tangency}
    for k, R, r in (("qp_tool", R_t, r_t), ("qp_poker", R_p, r_p)):
        m = getattr(event, "tool" if k == "qp_tool" else "poker")
        w = m.wrench.reshape(*m.wrench.shape[:b], *pair, 6)
        cov = m.wrench_cov
        if model_sigma is not None:
            cov = model_error_cov(m.wrench, cov, *model_sigma)
        W = measurement_weight(cov)  # (..., 6) diagonal or (..., 6, 6) full
        tail = W.shape[b:]
        W = W.reshape(*W.shape[:b], *pair, *tail).expand(*R.shape[:-2], *tail)
        out[k] = _cone_costs(R, r, cone, w.expand(*R.shape[:-2], 6), W)
    g2 = (gap / gap_sigma).square()
    L = out["qp_tool"] + out["qp_poker"] + g2
    if not both:
        out["L_J"] = L if tangency_sigma is None else L + tangency / tangency_sigma**2
        return out
    L_tool = L[0] if tangency_sigma is None else L[0] + tangency / tangency_sigma**2
    use_poker = L[1] < L_tool
    out["normal_from_poker"] = use_poker
    out["L_J"] = torch.where(use_poker, L[1], L_tool)
    for k in ("qp_tool", "qp_poker"):
        out[k] = torch.where(use_poker, out[k][1], out[k][0])
    return out


def _joint_contact_term(ctx: PairContext) -> torch.Tensor:
    c = ctx.config
    j = joint_contact(
        ctx.event,
        ctx.T_poker,
        ctx.T_tool,
        c.mu,
        c.n_f,
        c.joint_gap_sigma,
        getattr(c, "joint_tangency_sigma", None),
    )
    ctx.extras["joint_gap"] = j["gap"]
    return j["L_J"]


register_pair_loss(
    PairLoss(
        "penetration",
        "L_P",
        "eta_p",
        _penetration_term,
        needs_points=True,
        smooth=_penetration_smooth,
        smooth_weight="eta_pen",
    )
)
register_pair_loss(
    PairLoss(
        "contact", "L_C", "eta_c", _contact_term, smooth=_contact_smooth, smooth_weight="eta_c"
    )
)
register_pair_loss(
    PairLoss("force", "L_F", "eta_f", _force_term, smooth=_force_smooth, smooth_weight="eta_f")
)
register_pair_loss(PairLoss("joint_contact", "L_J", "eta_joint", _joint_contact_term))

#: the paper's three losses, in its order (ScopeConfig.losses' default)
LOSS_NAMES = ("penetration", "contact", "force")

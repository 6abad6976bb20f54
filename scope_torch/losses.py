"""SCOPE's pose-pair losses (the paper's penetration, contact-consistency and force-alignment
equations), batched over pose pairs and differentiable.

Shapes: contact beliefs of the poker ``(..., Np)`` particles and the tool ``(..., Nt)``; every
function returns one value per pair ``(...)``; the caller arranges ``...`` (SCOPE scores all
``N_opp x N_opp`` pairs by broadcasting ``(..., N_opp, 1, N)`` against ``(..., 1, N_opp, N)``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

from . import geometry as geo
from .point_index import PointClusters, point_clusters

__all__ = [
    "all_pairs",
    "contact_consistency",
    "force_alignment",
    "penetration_count",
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


def _joint_contact_term(ctx: PairContext) -> torch.Tensor:
    from .contact_model import joint_contact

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

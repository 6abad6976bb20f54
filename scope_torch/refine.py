"""Gradient refinement of SCOPE's best pose pairs through differentiable versions of its losses.

After an iteration has picked its best ``N_opp`` pose pairs (and before they are resampled), the
``top_k`` best of them take a few gradient steps on their SE(2) parameters ``[x, z, theta]_E``
(both objects of the pair at once, batched over pairs and trials). The objective is a smooth
stand-in for ``S_OPP`` in which everything moves with the poses:

* **penetration**: ``penetration_smooth`` (a hinge on the tool's signed distance) of the
  poker's surface points carried into the tool frame, ``eta_pen * sum relu(margin - sdf)``;
* **contact**: contact consistency ``L_C`` of the pair's contact particles, which ride with
  their objects (``p_world = T_world_ee se2(xzt) T_nominal p_obj``, fixed surface samples),
  with particle weights re-computed from their NNLS costs at the moved pose;
* **force**: force alignment ``L_F`` of the contact forces *re-fitted* at the moved points and
  normals by the differentiable friction-cone NNLS (:func:`scope_torch.nnls.cone_nnls_from_frame`;
  autograd goes through the closed form of the selected active set);
* **cpf** (optional): the CPF evidence, a soft minimum over each object's particles of the
  whitened NNLS residual ``QP / 2`` (how well the pose explains its arm's wrench at all);
* **grasp validity**: ``grasp_weight * sum relu(|sdf(pad centre)| - grasp_tol)^2`` keeps the
  pad centres on the surface; an iterate that fails :func:`scope_torch.grasp.grasp_valid` is
  never accepted.

Every iterate (the parent included) is scored with the same objective; each pair keeps its best
valid iterate, so a refined pair replaces its parent only where its score went down, and the
chosen score is never worse than the parent's. At the parent's pose the re-fitted belief equals
the CPF's own final belief (same particles, same closed-form NNLS), so the refinement starts
from exactly the pair SCOPE chose.

What refinement can and cannot do: it pulls each pair onto the set of poses where the two
contact particles coincide, the forces are equal and opposite and the objects do not overlap.
It removes the jitter the pose noise model leaves on the kept pairs and the violations that
the discrete search did not resolve. It cannot resolve what a single contact leaves ambiguous
(poses that slide or turn the tool about the contact keep every loss at zero); along that
direction the gradients vanish and the estimate stays where the filter left it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import torch

from . import geometry as geo
from .cpf import ContactBelief, measurement_weight
from .grasp import finger_centres, grasp_valid
from .losses import contact_consistency, force_alignment, penetration_smooth
from .nnls import cone_nnls_from_frame, friction_cone_edges
from .resample import normalize_log_weights

__all__ = [
    "RefineConfig",
    "RefineResult",
    "PairContacts",
    "REFINE_TERMS",
    "pair_terms",
    "pair_objective",
    "refine_pairs",
    "refine_kept",
    "eval_refine",
    "format_refine",
]

OBJECTS = ("poker", "tool")
REFINE_TERMS = ("penetration", "contact", "force", "cpf")


@dataclass
class RefineConfig:
    """Switch and parameters of the gradient refinement (``ScopeConfig(refine=RefineConfig())``).

    The defaults (every iteration, 10 Adam steps on all kept pairs, all four terms, CPF weight
    0.2, reweighting 5) are the best of a small sweep on simulated trials (seeds 0-5); the
    paper's-losses-only variant is ``RefineConfig(terms=("penetration", "contact", "force"))``.

    Attributes:
        steps: gradient steps per refinement (0: score only, nothing moves).
        lr: step size. Parameters are optimised in units of ``scale`` (so with Adam, the default,
            ``lr = 0.3`` moves each coordinate by about 0.3 mm / 0.3 deg per step).
        top_k: how many of the kept pairs (best first) are refined; None: all ``N_opp``.
        when: "last" (only the last iteration, before its resampling: the estimate is the
            refined pairs' weighted mean) or "every" (every iteration: the filter continues
            from the refined poses).
        terms: subset of ("penetration", "contact", "force", "cpf") in the objective.
        margin: hinge margin of the smooth penetration (m): points within ``margin`` of the
            tool's surface already count.
        eta_pen: weight of the smooth penetration (per metre of summed hinge depth).
        eta_c, eta_f: weights of L_C and L_F (None: the ScopeConfig's eta_c / eta_f).
        eta_cpf: weight of the CPF evidence term (used when "cpf" is in ``terms``).
        grasp_weight: weight of the grasp-validity penalty (per m^2).
        scale: units of the optimised parameters [x (m), z (m), theta (rad)].
        optimizer: "adam" (torch.optim.Adam, per-coordinate step sizes) or "sgd" (plain
            gradient descent, torch.optim.SGD).
        objects: which objects of each pair move ("poker", "tool" or both).
        penetration_points: poker surface points for the smooth penetration (evenly
            subsampled; None: the ones SCOPE uses for N_PP).
        reweight: if > 0, the kept pairs' weights are multiplied by ``exp(-reweight * J)``
            with ``J`` their refinement objective after refinement (pairs beyond ``top_k`` are
            scored unmoved), so the estimate and the resampling favour the pairs that satisfy
            the smooth losses best; 0 keeps SCOPE's pair weights.
    """

    steps: int = 10
    lr: float = 0.3
    top_k: int | None = None
    when: str = "every"
    terms: tuple[str, ...] = REFINE_TERMS
    margin: float = 0.0
    eta_pen: float = 20.0
    eta_c: float | None = None
    eta_f: float | None = None
    eta_cpf: float = 0.2
    grasp_weight: float = 1.0e4
    scale: tuple[float, float, float] = (0.001, 0.001, math.radians(1.0))
    optimizer: str = "adam"
    objects: tuple[str, ...] = OBJECTS
    penetration_points: int | None = 256
    reweight: float = 5.0

    def __post_init__(self) -> None:
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 0:
            raise ValueError(f"RefineConfig.steps must be an integer >= 0, got {self.steps!r}")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"RefineConfig.lr must be a finite number > 0, got {self.lr!r}")
        if self.top_k is not None and (
            isinstance(self.top_k, bool) or not isinstance(self.top_k, int) or self.top_k < 1
        ):
            raise ValueError(
                f"RefineConfig.top_k must be None or an integer >= 1, got {self.top_k!r}"
            )
        if self.when not in ("last", "every"):
            raise ValueError(f"RefineConfig.when must be 'last' or 'every', got {self.when!r}")
        if isinstance(self.terms, str):
            self.terms = (self.terms,)
        self.terms = tuple(self.terms)
        bad = [t for t in self.terms if t not in REFINE_TERMS]
        if bad or not self.terms:
            raise ValueError(
                f"RefineConfig.terms must be a non-empty subset of {REFINE_TERMS}, got {self.terms}"
            )
        if isinstance(self.objects, str):
            self.objects = (self.objects,)
        self.objects = tuple(self.objects)
        if not self.objects or any(o not in OBJECTS for o in self.objects):
            raise ValueError(f"RefineConfig.objects must be a non-empty subset of {OBJECTS}")
        for name in ("margin", "eta_pen", "eta_cpf", "grasp_weight", "reweight"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"RefineConfig.{name} must be a finite number >= 0, got {v!r}")
        for name in ("eta_c", "eta_f"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"RefineConfig.{name} must be None or >= 0, got {v!r}")
        self.scale = tuple(float(s) for s in self.scale)
        if len(self.scale) != 3 or any(not (s > 0 and math.isfinite(s)) for s in self.scale):
            raise ValueError(f"RefineConfig.scale must be three positive numbers, got {self.scale}")
        if self.optimizer not in ("adam", "sgd"):
            raise ValueError(
                f"RefineConfig.optimizer must be 'adam' or 'sgd', got {self.optimizer!r}"
            )
        if self.penetration_points is not None and self.penetration_points < 1:
            raise ValueError("RefineConfig.penetration_points must be None or >= 1")


@dataclass
class PairContacts:
    """The contact particles of a batch of pose pairs, fixed on their objects' surfaces.

    ``indices[k] (*B, K, N)`` into ``obj.surface_points`` for k in {"poker", "tool"};
    ``points_obj`` / ``normals_obj`` / ``frames_obj`` are the corresponding object-frame points
    ``(*B, K, N, 3)``, outward normals and contact frames ``(*B, K, N, 3, 3)``.
    """

    indices: dict[str, torch.Tensor]
    points_obj: dict[str, torch.Tensor]
    normals_obj: dict[str, torch.Tensor]
    frames_obj: dict[str, torch.Tensor]

    @classmethod
    def from_indices(cls, event: Any, indices: dict[str, torch.Tensor], dtype=None) -> PairContacts:
        """Look the particles up on each object's surface samples (frames as CPFGrasp builds
        them: from the float64 normals, then cast)."""
        pts, nrm, frm = {}, {}, {}
        for k in OBJECTS:
            obj = getattr(event, k).object
            dt = dtype or getattr(event, k).wrench.dtype
            idx = indices[k]
            p64 = torch.as_tensor(obj.surface_points).detach().to(torch.float64)
            n64 = torch.as_tensor(obj.surface_normals).detach().to(torch.float64)
            pts[k] = p64[idx].to(dt)
            nrm[k] = n64[idx].to(dt)
            frm[k] = geo.rotation_from_z(n64[idx]).to(dt)
        return cls(dict(indices), pts, nrm, frm)

    @classmethod
    def from_beliefs(cls, event: Any, beliefs: dict[str, ContactBelief]) -> PairContacts:
        return cls.from_indices(event, {k: beliefs[k].indices for k in OBJECTS})


@dataclass
class RefineResult:
    """What :func:`refine_pairs` returns for pairs ``(*B, K)``.

    Attributes:
        xzt: {"poker": (*B, K, 3), "tool": ...} accepted poses (the parent where nothing
            improved).
        score_before, score_after: ``(*B, K)`` objective of the parent and of the accepted pose
            (``score_after <= score_before`` everywhere).
        improved: ``(*B, K)`` bool, where a refined iterate replaced the parent.
        terms_before, terms_after: the objective's terms (unweighted) at both.
        beliefs: {"poker": ContactBelief, "tool": ...} re-fitted at the accepted poses.
        trace: ``(steps + 1, *B, K)`` objective of every iterate.
        elapsed_s: wall time.
    """

    xzt: dict[str, torch.Tensor]
    score_before: torch.Tensor
    score_after: torch.Tensor
    improved: torch.Tensor
    terms_before: dict[str, torch.Tensor]
    terms_after: dict[str, torch.Tensor]
    beliefs: dict[str, ContactBelief]
    trace: torch.Tensor
    elapsed_s: float = 0.0


# ------------------------------------------------------------------------------ the objective
def _batch_view(t: torch.Tensor, nb: int, extra: int) -> torch.Tensor:
    """``(*B, *tail)`` -> ``(*B, 1 x extra, *tail)``."""
    return t.reshape(*t.shape[:nb], *([1] * extra), *t.shape[nb:])


def _refit(
    m: Any,
    T_eo: torch.Tensor,
    pts_obj: torch.Tensor,
    frames_obj: torch.Tensor,
    scfg: Any,
    nb: int,
) -> dict[str, torch.Tensor]:
    """CPFGrasp's measurement model at fixed particles and moving poses ``T_eo (*B, K, 4, 4)``:
    points, re-fitted cone-NNLS forces and costs, particle log-weights; all differentiable."""
    R_eo = T_eo[..., None, :3, :3]
    p_eo = T_eo[..., None, :3, 3]
    r_e = (R_eo @ pts_obj[..., None])[..., 0] + p_eo  # (*B, K, N, 3)
    R_c = R_eo @ frames_obj  # (*B, K, N, 3, 3)
    w = _batch_view(m.wrench, nb, 2)
    weight = measurement_weight(m.wrench_cov)
    weight = _batch_view(weight, nb, 2)
    edges = friction_cone_edges(scfg.mu, scfg.n_f, dtype=r_e.dtype, device=r_e.device)
    res = cone_nnls_from_frame(R_c, r_e, edges, w, weight, check=False)
    log_w = normalize_log_weights(scfg.spread * res.cost / scfg.qp_scale)
    f_e = (R_c @ res.force[..., None])[..., 0]
    T_we = _batch_view(m.T_world_ee, nb, 2)
    R_we, p_we = T_we[..., :3, :3], T_we[..., :3, 3]
    return {
        "points_ee": r_e,
        "points_world": (R_we @ r_e[..., None])[..., 0] + p_we,
        "forces_contact": res.force,
        "forces_ee": f_e,
        "forces_world": (R_we @ f_e[..., None])[..., 0],
        "costs": res.cost,
        "log_weights": log_w,
    }


def _grasp_violation(m: Any, T_eo: torch.Tensor, tol: float, nb: int) -> torch.Tensor:
    """``sum_pads relu(|sdf(pad centre)| - tol)^2`` (m^2), ``(*B, K)``."""
    width = m.gripper_width.to(T_eo).reshape(*m.batch_shape, *([1] * (T_eo.dim() - 2 - nb)))
    c = finger_centres(width, T_eo.dtype, T_eo.device)  # (*B, 1, 2, 3)
    c_obj = geo.transform_points(geo.invert(T_eo), c)
    d, _ = m.object.sdf(c_obj, compute_grad=False)
    return (d.abs() - tol).clamp(min=0).square().sum(-1)


def pair_terms(
    event: Any,
    xzt: dict[str, torch.Tensor],
    contacts: PairContacts,
    scope_config: Any,
    refine_config: RefineConfig | None = None,
    pen_points: torch.Tensor | None = None,
    with_beliefs: bool = False,
    which: Any = None,
) -> dict[str, Any]:
    """The refinement objective's terms for pose pairs ``xzt[k] (*B, K, 3)``, unweighted.

    Returns a dict of ``(*B, K)`` tensors: "penetration" (smooth, m), "contact" (L_C, m),
    "force" (L_F, N), "cpf" (soft-min of QP / 2 over particles, summed over both objects),
    "grasp" (pad-centre violation, m^2), differentiable w.r.t. ``xzt``; with ``with_beliefs``
    also "beliefs": the re-fitted contact beliefs as ContactBelief per object. ``which``
    (default: all) limits the terms computed.
    """
    rc = refine_config or RefineConfig()
    sc = scope_config
    nb = len(event.batch_shape)
    want = set(REFINE_TERMS + ("grasp",) if which is None else which)
    need_fit = with_beliefs or bool(want & {"contact", "force", "cpf"})
    out: dict[str, Any] = {}
    fits, T_eo = {}, {}
    for k in OBJECTS:
        m = getattr(event, k)
        v = xzt[k]
        if v.shape[:nb] != event.batch_shape or v.dim() != nb + 2 or v.shape[-1] != 3:
            raise ValueError(
                f"xzt[{k!r}] must have shape (*B, K, 3) with B = {tuple(event.batch_shape)}, "
                f"got {tuple(v.shape)}"
            )
        if not bool(torch.isfinite(v).all()):
            raise ValueError(f"xzt[{k!r}] contains NaN or inf")
        nominal = torch.as_tensor(m.object.T_ee_obj_nominal).to(v)
        T_eo[k] = geo.se2_to_matrix(v) @ nominal
        if need_fit:
            fits[k] = _refit(m, T_eo[k], contacts.points_obj[k], contacts.frames_obj[k], sc, nb)
    if need_fit:
        wp, wt = fits["poker"]["log_weights"].exp(), fits["tool"]["log_weights"].exp()
    if "contact" in want:
        out["contact"] = contact_consistency(
            fits["poker"]["points_world"], wp, fits["tool"]["points_world"], wt
        )
    if "force" in want:
        out["force"] = force_alignment(
            fits["poker"]["forces_world"], wp, fits["tool"]["forces_world"], wt
        )
    if "cpf" in want:
        cpf = 0.0
        for k in OBJECTS:
            q = 0.5 * fits[k]["costs"]
            cpf = cpf - torch.logsumexp(-q, -1) + math.log(q.shape[-1])
        out["cpf"] = cpf
    if "penetration" in want:
        if pen_points is None:
            pen_points = torch.as_tensor(event.poker.object.surface_points)
        pen_points = pen_points.to(xzt["poker"])
        T_wp = _batch_view(event.poker.T_world_ee, nb, 1) @ T_eo["poker"]
        T_wt = _batch_view(event.tool.T_world_ee, nb, 1) @ T_eo["tool"]
        pts = geo.transform_points(geo.invert(T_wt) @ T_wp, pen_points)  # (*B, K, M, 3)
        d, _ = event.tool.object.sdf(pts, compute_grad=False)
        out["penetration"] = penetration_smooth(d, rc.margin)
    if "grasp" in want:
        out["grasp"] = sum(
            _grasp_violation(getattr(event, k), T_eo[k], sc.grasp_tol, nb) for k in OBJECTS
        )
    if with_beliefs:
        out["beliefs"] = {
            k: ContactBelief(
                indices=contacts.indices[k],
                points_obj=contacts.points_obj[k],
                **{f: fits[k][f].detach() for f in fits[k]},
            )
            for k in OBJECTS
        }
    return out


def _weights(rc: RefineConfig, sc: Any) -> dict[str, float]:
    w = {
        "penetration": rc.eta_pen,
        "contact": sc.eta_c if rc.eta_c is None else rc.eta_c,
        "force": sc.eta_f if rc.eta_f is None else rc.eta_f,
        "cpf": rc.eta_cpf,
    }
    return {t: float(w[t]) for t in rc.terms}


def pair_objective(
    event: Any,
    xzt: dict[str, torch.Tensor],
    contacts: PairContacts,
    scope_config: Any,
    refine_config: RefineConfig | None = None,
    pen_points: torch.Tensor | None = None,
    with_beliefs: bool = False,
) -> tuple[torch.Tensor, dict[str, Any]]:
    """``(J (*B, K), terms)``: the weighted sum of the enabled terms plus the grasp penalty."""
    rc = refine_config or RefineConfig()
    terms = pair_terms(
        event, xzt, contacts, scope_config, rc, pen_points, with_beliefs, rc.terms + ("grasp",)
    )
    J = rc.grasp_weight * terms["grasp"]
    for t, w in _weights(rc, scope_config).items():
        J = J + w * terms[t]
    return J, terms


# ------------------------------------------------------------------------------ refinement
def _pair_valid(event: Any, xzt: dict[str, torch.Tensor], tol: float) -> torch.Tensor:
    ok = None
    for k in OBJECTS:
        m = getattr(event, k)
        T = geo.se2_to_matrix(xzt[k]) @ torch.as_tensor(m.object.T_ee_obj_nominal).to(xzt[k])
        width = m.gripper_width.to(T).reshape(
            *m.batch_shape, *([1] * (xzt[k].dim() - 1 - len(m.batch_shape)))
        )
        v = grasp_valid(m.object, T, width, tol)
        ok = v if ok is None else ok & v
    return ok


def _subsample(pts: torch.Tensor, n: int | None) -> torch.Tensor:
    if n is not None and n < pts.shape[0]:
        idx = torch.linspace(0, pts.shape[0] - 1, n).round().long()
        pts = pts[idx]
    return pts


def refine_pairs(
    event: Any,
    xzt: dict[str, torch.Tensor],
    contacts: PairContacts,
    scope_config: Any,
    refine_config: RefineConfig | None = None,
    pen_points: torch.Tensor | None = None,
) -> RefineResult:
    """Refine pose pairs ``xzt[k] (*B, K, 3)`` with fixed contact particles ``contacts``.

    Gradient steps (Adam or SGD on ``xzt / scale``) on the sum of the pairs' objectives; every
    pair and trial is one slice of the same tensors (no Python loop over them). Each pair keeps
    the best grasp-valid iterate, the parent included.
    """
    t0 = time.perf_counter()
    rc = refine_config or RefineConfig()
    if not isinstance(rc, RefineConfig):
        raise TypeError(f"refine_config must be a RefineConfig, got {type(rc).__name__}")
    sc = scope_config
    if pen_points is None:
        pen_points = torch.as_tensor(event.poker.object.surface_points)
    ref = xzt["poker"]
    pen_points = _subsample(pen_points.detach().to(ref), rc.penetration_points)
    parent = {k: xzt[k].detach() for k in OBJECTS}
    scale = torch.tensor(rc.scale, dtype=ref.dtype, device=ref.device)
    u = torch.zeros(*ref.shape[:-1], len(rc.objects), 3, dtype=ref.dtype, device=ref.device)
    u.requires_grad_(True)
    opt_cls = torch.optim.Adam if rc.optimizer == "adam" else torch.optim.SGD
    opt = opt_cls([u], lr=rc.lr)

    def poses(uu: torch.Tensor) -> dict[str, torch.Tensor]:
        out = dict(parent)
        for i, k in enumerate(rc.objects):
            out[k] = parent[k] + uu[..., i, :] * scale
        return out

    J0 = terms0 = best_J = best_u = None
    trace = []
    for step in range(rc.steps + 1):
        cur = poses(u)
        if step < rc.steps:  # the objective of this iterate, with its gradient
            J, terms = pair_objective(event, cur, contacts, sc, rc, pen_points)
        else:
            with torch.no_grad():
                J, terms = pair_objective(event, cur, contacts, sc, rc, pen_points)
        Jd = J.detach()
        trace.append(Jd)
        if step == 0:  # the parent (u = 0)
            J0, terms0 = Jd, {t: v.detach() for t, v in terms.items()}
            best_J, best_u = Jd.clone(), torch.zeros_like(u.detach())
        else:
            with torch.no_grad():
                ok = _pair_valid(event, cur, sc.grasp_tol) & torch.isfinite(Jd) & (Jd < best_J)
                best_J = torch.where(ok, Jd, best_J)
                best_u = torch.where(ok[..., None, None], u.detach(), best_u)
        if step == rc.steps:
            break
        opt.zero_grad(set_to_none=True)
        J.sum().backward()
        with torch.no_grad():
            u.grad.nan_to_num_(0.0, 0.0, 0.0)
        opt.step()
    with torch.no_grad():
        acc = poses(best_u)
        J1, terms1 = pair_objective(event, acc, contacts, sc, rc, pen_points, with_beliefs=True)
        worse = J1 > J0  # cannot happen unless the objective is not deterministic: revert
        if bool(worse.any()):
            best_u = torch.where(worse[..., None, None], torch.zeros_like(best_u), best_u)
            acc = poses(best_u)
            J1, terms1 = pair_objective(event, acc, contacts, sc, rc, pen_points, with_beliefs=True)
    improved = J1 < J0
    beliefs = terms1.pop("beliefs")
    return RefineResult(
        xzt={k: acc[k].detach() for k in OBJECTS},
        score_before=J0,
        score_after=J1,
        improved=improved,
        terms_before={k: v.detach() for k, v in terms0.items()},
        terms_after={k: v.detach() for k, v in terms1.items()},
        beliefs=beliefs,
        trace=torch.stack(trace),
        elapsed_s=time.perf_counter() - t0,
    )


def _take(t: torch.Tensor, nb: int, k: int) -> torch.Tensor:
    return t.narrow(nb, 0, k)


def _put_belief(full: ContactBelief, top: ContactBelief, nb: int, k: int) -> ContactBelief:
    """``full`` (batch ``(*B, n)``) with its first ``k`` pairs replaced by ``top``."""

    def put(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        rest = a.narrow(nb, k, a.shape[nb] - k)
        return torch.cat((b.to(a.dtype), rest), nb)

    return ContactBelief(
        **{
            f: put(getattr(full, f), getattr(top, f))
            for f in (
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
        }
    )


def refine_kept(
    event: Any,
    kept_xzt: dict[str, torch.Tensor],
    kept_beliefs: dict[str, ContactBelief],
    log_weights: torch.Tensor,
    scope_config: Any,
    pen_points: torch.Tensor | None = None,
) -> tuple[dict[str, torch.Tensor], dict[str, ContactBelief], torch.Tensor, RefineResult]:
    """SCOPE's hook: refine the best ``top_k`` of an iteration's kept pairs (sorted best first).

    Args:
        kept_xzt: {"poker": (*B, n, 3), "tool": ...} the kept pairs' poses.
        kept_beliefs: the kept pairs' CPF beliefs (batch ``(*B, n)``).
        log_weights: ``(*B, n)`` the kept pairs' normalised log-weights.
        scope_config: the ScopeConfig; its ``refine`` is the RefineConfig used.
    Returns:
        ``(xzt, beliefs, log_weights, result)``: the kept set with its first ``top_k`` pairs
        replaced by their accepted poses and re-fitted beliefs, the pair log-weights
        (unchanged unless ``reweight > 0``), and the :class:`RefineResult` of the refined pairs.
    """
    rc = scope_config.refine
    nb = len(event.batch_shape)
    n = kept_xzt["poker"].shape[nb]
    k = n if rc.top_k is None else min(rc.top_k, n)
    top = {o: _take(kept_xzt[o], nb, k) for o in OBJECTS}
    idx = {o: _take(kept_beliefs[o].indices, nb, k) for o in OBJECTS}
    contacts = PairContacts.from_indices(event, idx, dtype=kept_xzt["poker"].dtype)
    res = refine_pairs(event, top, contacts, scope_config, rc, pen_points)
    xzt, bel = {}, {}
    for o in OBJECTS:
        rest = kept_xzt[o].narrow(nb, k, n - k)
        xzt[o] = torch.cat((res.xzt[o], rest), nb)
        bel[o] = _put_belief(kept_beliefs[o], res.beliefs[o], nb, k)
    if rc.reweight > 0:
        J = res.score_after
        if k < n:  # the unrefined pairs, scored where they are
            rest_c = PairContacts.from_indices(
                event,
                {o: kept_beliefs[o].indices.narrow(nb, k, n - k) for o in OBJECTS},
                dtype=kept_xzt["poker"].dtype,
            )
            pts = event.poker.object.surface_points if pen_points is None else pen_points
            pts = _subsample(torch.as_tensor(pts).detach().to(J), rc.penetration_points)
            with torch.no_grad():
                J_rest, _ = pair_objective(
                    event,
                    {o: kept_xzt[o].narrow(nb, k, n - k) for o in OBJECTS},
                    rest_c,
                    scope_config,
                    rc,
                    pts,
                )
            J = torch.cat((J, J_rest), nb)
        log_weights = normalize_log_weights(log_weights - rc.reweight * J.to(log_weights))
    return xzt, bel, log_weights, res


# ------------------------------------------------------------------------------ evaluation
def eval_refine(
    trials: int = 10,
    seed: int = 0,
    quiet: bool = True,
    refine_config: RefineConfig | None = None,
    tool: str = "wrench",
    poker: str = "poker",
    repeats: int = 1,
    **scope_overrides: Any,
) -> dict[str, Any]:
    """SCOPE without and with refinement on the SAME simulated trials and the same seed.

    Returns ``{"base": row, "refined": row, "time_ratio": refined / base wall time,
    "trials": n, ...}`` with rows from :func:`scope_torch.evaluate.summary_row` (plus
    "elapsed_s"), and the mean objective of the refined pairs before / after refinement.
    ``repeats > 1`` runs both ``repeats`` times, interleaved, and keeps each one's fastest
    wall time (the results are identical; on a shared machine the minimum is the fair time).
    """
    import sys

    from . import metrics, sim
    from .evaluate import summary_row
    from .scope import Scope, ScopeConfig

    rc = refine_config or RefineConfig()
    if not isinstance(rc, RefineConfig):
        raise TypeError(f"refine_config must be a RefineConfig, got {type(rc).__name__}")
    t0 = time.perf_counter()
    events = sim.sample_dual_arm_events(trials, seed=seed, tool=tool, poker=poker)
    if not quiet:
        print(f"sampled {trials} events in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats must be an integer >= 1, got {repeats!r}")
    out: dict[str, Any] = {"trials": int(trials), "seed": int(seed), "repeats": repeats}
    runs = [
        ("base", ScopeConfig(**scope_overrides)),
        ("refined", ScopeConfig(refine=rc, **scope_overrides)),
    ] * repeats
    for name, cfg in runs:
        t = time.perf_counter()
        res = Scope(cfg).run_batch(events, seed=seed)
        el = time.perf_counter() - t
        if name in out:
            out[name]["elapsed_s"] = min(out[name]["elapsed_s"], el)
            out[name]["elapsed_all_s"].append(el)
            continue
        row = summary_row(metrics.pose_errors(res, events.truth), res.radius_of_gyration)
        row["elapsed_s"] = el
        row["elapsed_all_s"] = [el]
        row["trials"] = int(trials)
        out[name] = row
        if name == "refined":
            hs = [h for h in res.history if "refine_before" in h]
            out["refine_score_before"] = float(torch.stack([h["refine_before"] for h in hs]).mean())
            out["refine_score_after"] = float(torch.stack([h["refine_after"] for h in hs]).mean())
            out["refine_improved_fraction"] = float(
                torch.stack([h["refine_improved"] for h in hs]).double().mean()
            )
        if not quiet:
            print(f"{name}: E_agg {row['e_agg']:.3f} in {el:.1f} s", file=sys.stderr)
    out["time_ratio"] = out["refined"]["elapsed_s"] / max(out["base"]["elapsed_s"], 1e-12)
    out["e_agg_ratio"] = out["refined"]["e_agg"] / max(out["base"]["e_agg"], 1e-12)
    out["refine_config"] = {
        k: (list(v) if isinstance(v, tuple) else v) for k, v in rc.__dict__.items()
    }
    return out


def format_refine(res: dict[str, Any]) -> str:
    """A small table: base vs refined rows, E_agg ratio and time ratio."""
    cols = ("poker_trans_cm", "poker_rot_deg", "tool_trans_cm", "tool_rot_deg")
    head = (
        f"{'':10s}{'poker cm':>14s}{'poker deg':>14s}{'tool cm':>14s}{'tool deg':>14s}"
        f"{'E_agg':>8s}{'time s':>8s}"
    )
    lines = [
        f"SCOPE with gradient refinement ({res['trials']} trials, seed {res.get('seed')})",
        head,
    ]
    for name in ("base", "refined"):
        r = res[name]
        cells = "".join(f"{r[c]['mean']:7.2f} +-{r[c]['std']:4.2f}" for c in cols)
        lines.append(f"{name:10s}{cells}{r['e_agg']:8.2f}{r.get('elapsed_s', float('nan')):8.2f}")
    lines.append(
        f"E_agg ratio {res['refined']['e_agg'] / max(res['base']['e_agg'], 1e-12):.3f} "
        f"(goal <= 0.7); time ratio {res['time_ratio']:.2f} (goal <= 2)"
    )
    if "refine_score_before" in res:
        lines.append(
            f"refinement objective of the refined pairs: {res['refine_score_before']:.4g} -> "
            f"{res['refine_score_after']:.4g} ({100 * res['refine_improved_fraction']:.0f}% of "
            "pairs improved)"
        )
    return "\n".join(lines)

"""Gradient refinement of SCOPE's best pose pairs through differentiable versions of its losses.

After an iteration has picked its best ``N_opp`` pose pairs (and before they are resampled), the
``top_k`` best of them take a few gradient steps on their SE(2) parameters ``[x, z, theta]_E``
(both objects of the pair at once, batched over pairs and trials). The objective is a smooth
stand-in for ``S_OPP`` in which everything moves with the poses, made of the smooth variants
of the pair losses (``PairLoss.smooth``, registered with each loss in
:data:`~scope_torch.losses.PAIR_LOSSES`; a loss without one is skipped; the paper's three are
the first three below) and two terms of its own (the CPF evidence and the grasp penalty):

* **penetration**: ``penetration_smooth`` (a hinge on the tool's signed distance) of the
  poker's surface points carried into the tool frame, weighted by the poker area each stands
  for (mesh area / points), ``eta_pen * sum a_i relu(margin - sdf_i)`` in mm^2 x mm = mm^3: the
  smooth counterpart of SCOPE's penetrated area N_PP (mm^2), independent of how many points;
* **contact**: contact consistency ``L_C`` of the pair's contact particles, which ride with
  their objects (``p_world = T_world_ee se2(xzt) T_nominal p_obj``, fixed surface samples),
  with particle weights re-computed from their NNLS costs at the moved pose;
* **force**: force alignment ``L_F`` of the contact forces *re-fitted* at the moved points and
  normals by the differentiable friction-cone NNLS (:func:`scope_torch.cone.cone_nnls_from_frame`;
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
direction the gradients vanish. Measured on simulated trials, that ambiguity is most of the
refined estimate's error: the kept pairs sit close together at some point of the family, and
even the best of them is hardly better than their mean.

**Family mean** (``family_samples > 0``, in the last iteration only): since the prior is
uniform in the box, the posterior given the contact is uniform on that family (cut by the box,
grasp validity, the friction cone and no overlap), and its mean has a smaller expected error
than any one point of it. :func:`family_means` replaces each kept pair by the mean of
``family_samples`` poses of its contact family per object (turned about and slid along the
pair's contact point, quasi-random, checked; the tool's contact point is moved halfway to the
poker's, ``family_anchor``) and, with ``family_mass``, multiplies the
pair weights by the family's sampled volume (the pair's marginal likelihood). The kept pairs
of the last iteration are then these means, not points of the family; their contact beliefs
stay those of the refined pairs.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import torch

from . import geometry as geo
from .cone import FrictionCone, cone_nnls_from_frame
from .cpf import ContactBelief, measurement_weight
from .grasp import finger_centres, grasp_valid
from .losses import PAIR_LOSSES, SmoothPairContext
from .point_index import point_clusters
from .resample import normalize_log_weights

__all__ = [
    "RefineConfig",
    "RefineResult",
    "PairContacts",
    "REFINE_TERMS",
    "DEFAULT_TERMS",
    "refine_terms",
    "pair_terms",
    "pair_objective",
    "refine_pairs",
    "refine_kept",
    "family_means",
]

OBJECTS = ("poker", "tool")
#: the objective's own terms (no pair loss) and the RefineConfig field that weighs each: the CPF
#: evidence. A pair loss's smooth variant is weighed by its ``PairLoss.smooth_weight``
_OWN_TERMS = {"cpf": "eta_cpf"}
#: RefineConfig.terms' default: the paper's three losses' smooth variants and the CPF evidence;
#: fixed, so that registering a pair loss (smooth or not) changes no default result
DEFAULT_TERMS = ("penetration", "contact", "force", "cpf")


def refine_terms() -> tuple[str, ...]:
    """The terms ``RefineConfig.terms`` may name: every pair loss now registered with a smooth
    variant (:data:`~scope_torch.losses.PAIR_LOSSES` order), then the CPF evidence "cpf"."""
    smooth = tuple(name for name, loss in PAIR_LOSSES.items() if loss.smooth is not None)
    return smooth + tuple(_OWN_TERMS)


#: the objective's terms at import: the smooth variants of the registered pair losses of the
#: same names and the CPF evidence "cpf" (:func:`refine_terms` is the live list)
REFINE_TERMS = refine_terms()


@dataclass
class RefineConfig:
    """Switch and parameters of the gradient refinement (``ScopeConfig(refine=RefineConfig())``).

    The defaults (every iteration, 2 Adam steps of 0.9 on all kept pairs, all four terms, CPF
    weight 0.2, reweighting 5, a 128-pose family mean on box chords in the last iteration, the
    tool's family about the midpoint of the pair's two contact points) are
    the best of a small sweep on simulated trials (seeds 100-103) that stays within twice the
    base estimator's time (3 steps of 0.6 are a little more accurate and ~2.2x); the
    paper's-losses-only
    variant is
    ``RefineConfig(terms=("penetration", "contact", "force"))``.

    Attributes:
        steps: gradient steps per refinement (0: score only, nothing moves).
        lr: step size. Parameters are optimised in units of ``scale`` (so with Adam, the default,
            ``lr = 0.3`` moves each coordinate by about 0.3 mm / 0.3 deg per step).
        top_k: how many of the kept pairs (best first) are refined; None: all ``N_opp``.
        when: "last" (only the last iteration, before its resampling: the estimate is the
            refined pairs' weighted mean) or "every" (every iteration: the filter continues
            from the refined poses).
        terms: the terms of the objective: pair losses with a smooth variant
            (:func:`refine_terms`; a registered loss without one, such as "joint_contact", is
            refused) and "cpf"; default :data:`DEFAULT_TERMS`, ("penetration", "contact",
            "force", "cpf"). A pair loss's term is weighed by the RefineConfig field its
            ``PairLoss.smooth_weight`` names, or where that is None by its ScopeConfig weight.
        margin: hinge margin of the smooth penetration (m): points within ``margin`` of the
            tool's surface already count.
        eta_pen: weight of the smooth penetration, per mm^3 (mm^2 of poker surface x mm of
            depth). The default 1.3738e-3 is the earlier 20 per metre of depth summed over 256
            points of the 3,727 mm^2 poker (14.56 mm^2 each): the same objective there.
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
        family_samples: poses per object and pair averaged by the family mean in the last
            iteration (:func:`family_means`); 0: off, the estimate is the refined pairs' mean.
        family_tol: a family pose must put its surface within this of the contact point (m);
            the poker's contact must also lie within twice this of its contact region.
        family_pen_tol: deepest allowed overlap of a family pose with the pair's other object
            (m, poker surface points inside the tool).
        family_mass: multiply the pair weights by their families' sampled volume.
        family_seed: seed of the scrambled Sobol points of the family (the family uses no
            random numbers of SCOPE's generator).
        family_chord: draw each turn's slides on the chord of the prior box along the turned
            tangent (weighted by the chord's length, so the family stays uniform) instead of
            on ``[-diag, diag]``, where most slides leave the box.
        family_cone: draw the turns only where the parent's contact normal stays in the
            friction cone (a closed-form interval; off by default: it cuts family members
            whose contact normal differs from the parent's, and measured worse).
        family_anchor: where the tool's family touches: ``(1 - a)`` x the tool's own weighted
            contact point plus ``a`` x the poker's (0: its own; the poker's family always
            touches at the poker's own point). The two contact means of a pair lie several
            mm apart (the tool's particles spread over its surface, the poker's sit on its
            small tip); the midpoint measured best.
    """

    steps: int = 2
    lr: float = 0.9
    top_k: int | None = None
    when: str = "every"
    terms: tuple[str, ...] = DEFAULT_TERMS
    margin: float = 0.0
    eta_pen: float = 1.3738e-3
    eta_c: float | None = None
    eta_f: float | None = None
    eta_cpf: float = 0.2
    grasp_weight: float = 1.0e4
    scale: tuple[float, float, float] = (0.001, 0.001, math.radians(1.0))
    optimizer: str = "adam"
    objects: tuple[str, ...] = OBJECTS
    penetration_points: int | None = 256
    reweight: float = 5.0
    family_samples: int = 128
    family_tol: float = 0.001
    family_pen_tol: float = 0.001
    family_mass: bool = True
    family_seed: int = 0
    family_cone: bool = False
    family_chord: bool = True
    family_anchor: float = 0.5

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
        avail = refine_terms()
        rough = [t for t in self.terms if t in PAIR_LOSSES and t not in avail]
        if rough:
            raise ValueError(
                f"RefineConfig.terms: the pair loss(es) {rough} have no smooth variant "
                f"(PairLoss.smooth), so the refinement cannot use them; terms must be a "
                f"non-empty subset of {avail}"
            )
        bad = [t for t in self.terms if t not in avail]
        if bad or not self.terms:
            raise ValueError(
                f"RefineConfig.terms must be a non-empty subset of {avail}, got {self.terms}"
            )
        for t in self.terms:
            field = PAIR_LOSSES[t].smooth_weight if t in PAIR_LOSSES else _OWN_TERMS[t]
            if field is not None and not hasattr(self, field):
                raise ValueError(
                    f"RefineConfig.terms: {t!r} is weighed by RefineConfig.{field}, which "
                    f"{type(self).__name__} lacks (add that field to a RefineConfig subclass)"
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
        fs = self.family_samples
        if isinstance(fs, bool) or not isinstance(fs, int) or fs < 0:
            raise ValueError(f"RefineConfig.family_samples must be an integer >= 0, got {fs!r}")
        for name in ("family_tol", "family_pen_tol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"RefineConfig.{name} must be a finite number > 0, got {v!r}")
        a = self.family_anchor
        if isinstance(a, bool) or not (isinstance(a, (int, float)) and 0 <= a <= 1):
            raise ValueError(f"RefineConfig.family_anchor must be in [0, 1], got {a!r}")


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
        elapsed_s: wall time (with the family mean, where it ran).
        family_accepted: {"poker", "tool"} (*B, K) accepted family poses per pair (the parent
            included), where the family mean ran; else None.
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
    family_accepted: dict[str, torch.Tensor] | None = None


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
    edges = FrictionCone(scfg.mu, scfg.n_f, dtype=r_e.dtype, device=r_e.device)
    res = cone_nnls_from_frame(R_c, r_e, edges, w, weight, check=False, certify=False)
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

    Returns a dict of ``(*B, K)`` tensors: the smooth variant of every registered pair loss that
    has one (``PairLoss.smooth`` of a :class:`~scope_torch.losses.SmoothPairContext`; the
    paper's: "penetration" (mm^3), "contact" (L_C, m), "force" (L_F, N)), "cpf" (soft-min of
    QP / 2 over particles, summed over both objects), "grasp" (pad-centre violation, m^2),
    differentiable w.r.t. ``xzt``; with ``with_beliefs`` also "beliefs": the re-fitted contact
    beliefs as ContactBelief per object. ``which`` (default: all, :func:`refine_terms` and
    "grasp") limits the terms computed.
    """
    rc = refine_config or RefineConfig()
    sc = scope_config
    nb = len(event.batch_shape)
    avail = refine_terms()
    want = set(avail + ("grasp",) if which is None else which)
    unknown = want - set(avail) - {"grasp"}
    if unknown:
        raise ValueError(
            f"pair_terms: no refinement term {sorted(unknown)}; known: {avail + ('grasp',)}"
        )
    out: dict[str, Any] = {}
    T_eo = {}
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

    def refit() -> dict[str, dict[str, torch.Tensor]]:
        return {
            k: _refit(
                getattr(event, k), T_eo[k], contacts.points_obj[k], contacts.frames_obj[k], sc, nb
            )
            for k in OBJECTS
        }

    ctx = SmoothPairContext(event, T_eo["poker"], T_eo["tool"], sc, rc, pen_points, refit)
    # the CPF evidence and the beliefs need the re-fit anyway: done once, before the terms
    fits = ctx.contacts if with_beliefs or "cpf" in want else None
    for name, loss in PAIR_LOSSES.items():
        if name in want and loss.smooth is not None:
            out[name] = loss.smooth(ctx)
    if "cpf" in want:
        cpf = 0.0
        for k in OBJECTS:
            q = 0.5 * fits[k]["costs"]
            cpf = cpf - torch.logsumexp(-q, -1) + math.log(q.shape[-1])
        out["cpf"] = cpf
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
    """Each enabled term's weight, in ``rc.terms`` order: the RefineConfig field of the term
    (``PairLoss.smooth_weight`` of a pair loss; eta_cpf), where that is None the pair loss's
    ScopeConfig weight (``PairLoss.weight``)."""
    out = {}
    for t in rc.terms:
        if t in _OWN_TERMS:
            out[t] = float(getattr(rc, _OWN_TERMS[t]))
            continue
        loss = PAIR_LOSSES[t]
        w = None if loss.smooth_weight is None else getattr(rc, loss.smooth_weight)
        if w is None:
            if not hasattr(sc, loss.weight):
                raise ValueError(
                    f"refinement term {t!r} is weighed by ScopeConfig.{loss.weight} (no "
                    f"RefineConfig weight), which {type(sc).__name__} lacks"
                )
            w = getattr(sc, loss.weight)
        out[t] = float(w)
    return out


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


def _where_belief(ok: torch.Tensor, a: ContactBelief, b: ContactBelief) -> ContactBelief:
    """Pair-wise choice between two beliefs of the same particles: ``a`` where ``ok (*B, K)``."""

    def pick(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return torch.where(ok.reshape(*ok.shape, *([1] * (x.dim() - ok.dim()))), x, y)

    fields = ("points_ee", "points_world", "forces_contact", "forces_ee", "forces_world")
    return ContactBelief(
        indices=a.indices,
        points_obj=a.points_obj,
        costs=pick(a.costs, b.costs),
        log_weights=pick(a.log_weights, b.log_weights),
        **{f: pick(getattr(a, f), getattr(b, f)) for f in fields},
    )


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

    J0 = terms0 = best_J = best_u = best_terms = best_bel = None
    trace = []
    for step in range(rc.steps + 1):
        cur = poses(u)
        grad = step < rc.steps  # the objective of this iterate, with its gradient
        with torch.set_grad_enabled(grad):
            J, terms = pair_objective(event, cur, contacts, sc, rc, pen_points, with_beliefs=True)
        Jd = J.detach()
        trace.append(Jd)
        bel = terms.pop("beliefs")
        tdet = {t: v.detach() for t, v in terms.items()}
        if step == 0:  # the parent (u = 0)
            J0, terms0 = Jd, tdet
            best_J, best_u, best_terms, best_bel = (
                Jd.clone(),
                torch.zeros_like(u.detach()),
                tdet,
                bel,
            )
        else:
            with torch.no_grad():
                ok = _pair_valid(event, cur, sc.grasp_tol) & torch.isfinite(Jd) & (Jd < best_J)
                best_J = torch.where(ok, Jd, best_J)
                best_u = torch.where(ok[..., None, None], u.detach(), best_u)
                best_terms = {t: torch.where(ok, tdet[t], best_terms[t]) for t in tdet}
                best_bel = {o: _where_belief(ok, bel[o], best_bel[o]) for o in OBJECTS}
        if not grad:
            break
        opt.zero_grad(set_to_none=True)
        J.sum().backward()
        with torch.no_grad():
            u.grad.nan_to_num_(0.0, 0.0, 0.0)
        opt.step()
    with torch.no_grad():
        acc = poses(best_u)
    J1, terms1, beliefs = best_J, best_terms, best_bel
    improved = J1 < J0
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


def _rot2(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """In-plane vectors ``v (..., 2)`` ([x, z] of E) rotated by ``R_y(a)``."""
    c, s = a.cos(), a.sin()
    return torch.stack((c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]), -1)


def _cone_interval(
    T0: torch.Tensor, g: torch.Tensor, f_e: torch.Tensor, mu: float, A: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(lo, hi) (*B, K)``: the turns ``alpha`` in ``[-A, A]`` about E's y axis that keep the
    parent's outward normal (object-frame gradient ``g`` at the contact, pose ``T0``) within the
    friction cone of ``-f_e``: ``-(R_y(alpha) n) . f / |f| >= cos(atan mu)``, i.e.
    ``rho cos(alpha - beta) >= kappa``. Where that interval misses ``[-A, A]``: ``[-A, A]``."""
    n = (T0[..., :3, :3] @ g[..., None])[..., 0]
    n = n / n.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    f = f_e / f_e.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    # R_y(alpha) n . f = cos(alpha) (n_x f_x + n_z f_z) + sin(alpha) (n_z f_x - n_x f_z) + n_y f_y
    a = -(n[..., 0] * f[..., 0] + n[..., 2] * f[..., 2])
    b = -(n[..., 2] * f[..., 0] - n[..., 0] * f[..., 2])
    kappa = math.cos(math.atan(mu)) + n[..., 1] * f[..., 1]
    rho = torch.sqrt(a.square() + b.square()).clamp(min=1e-12)
    beta = torch.atan2(b, a)
    w = torch.acos((kappa / rho).clamp(-1.0, 1.0))
    lo = torch.maximum(beta - w, -A)
    hi = torch.minimum(beta + w, A)
    bad = (hi <= lo) | (kappa > rho)
    return torch.where(bad, -A, lo), torch.where(bad, A, hi)


def _box_chord(
    pivot: torch.Tensor, tang: torch.Tensor, half: torch.Tensor, cap: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(lo, hi) (...)``: the slides ``s`` in ``[-cap, cap]`` with ``pivot + s tang (..., 2)``
    inside the box ``|x| <= half[0], |z| <= half[1]`` (an empty chord gives ``lo == hi``)."""
    tj = torch.where(tang.abs() < 1e-12, torch.full_like(tang, 1e-12), tang)
    e1 = (-half - pivot) / tj
    e2 = (half - pivot) / tj
    lo = torch.minimum(e1, e2).amax(-1).clamp(min=-cap)
    hi = torch.maximum(e1, e2).amin(-1).clamp(max=cap)
    return lo, torch.maximum(hi, lo)


def _family_samples(
    event: Any,
    k: str,
    u0: torch.Tensor,
    c_w: torch.Tensor,
    f_w: torch.Tensor,
    sc: Any,
    rc: RefineConfig,
    q: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Poses of object ``k`` on the contact family of each pair: its surface passes through the
    pair's contact point ``c_w (*B, K, 3)`` (world) with an outward normal inside the friction
    cone of the force ``f_w`` on the object, inside the prior box, grasp-valid, touching with
    its contact region.

    Candidates: the parent ``u0 (*B, K, 3)`` turned by ``alpha`` about the contact (the in-plane
    axis through it) and slid by ``s`` along the turned surface tangent, ``(alpha, s)`` from the
    unit square ``q (M, >= 2)``: ``alpha`` uniform on a range that contains every such turn of
    the box (a turn by more than twice the cone's half-angle breaks the cone; with
    ``rc.family_cone`` only the turns keeping the parent's normal in the cone,
    :func:`_cone_interval`), ``s`` uniform on that turn's chord of the box
    (:func:`_box_chord`, with ``rc.family_chord``; else ``[-diag, diag]``); then two Newton steps
    along the in-plane normal put the surface back onto the contact point.
    Returns ``(u (*B, K, 1 + M, 3), ok (*B, K, 1 + M), T_ee_obj (..., 4, 4), log_range (*B, K),
    chord (*B, K, 1 + M))`` with the parent first (always accepted), ``log_range`` the log
    length of the ``alpha`` range and ``chord`` each candidate's slide range (its importance
    weight: ``mean(ok * chord) * exp(log_range)`` estimates the family's area in ``(alpha, s)``).
    """
    m = getattr(event, k)
    nb = len(event.batch_shape)
    obj = m.object
    dt = u0.dtype
    nom = torch.as_tensor(obj.T_ee_obj_nominal).to(u0)
    T_ew = geo.invert(_batch_view(m.T_world_ee.to(u0), nb, 1))  # (*B, 1, 4, 4)
    c_e = geo.transform_points(T_ew, c_w[..., None, :])[..., 0, :]  # (*B, K, 3)
    f_e = (T_ew[..., :3, :3] @ f_w[..., None])[..., 0]
    T0 = geo.se2_to_matrix(u0) @ nom
    c_o = geo.transform_points(geo.invert(T0), c_e[..., None, :])[..., 0, :]
    _, g = obj.sdf(c_o)
    n2 = (T0[..., :3, :3] @ g[..., None])[..., 0][..., [0, 2]]
    n2 = n2 / n2.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    tangent = torch.stack((-n2[..., 1], n2[..., 0]), -1)  # (*B, K, 2)
    half = torch.tensor(sc.init_box[k], dtype=dt, device=u0.device)
    diag = 2 * half[:2].norm()
    p = c_e[..., None, :][..., [0, 2]]  # (*B, K, 1, 2)
    lever = (u0[..., None, :2] - p).norm(dim=-1).clamp(min=1e-9)  # (*B, K, 1)
    a_max = min(2 * float(half[2]), 2 * math.atan(sc.mu))
    A = (diag / lever).clamp(max=a_max)[..., 0]  # (*B, K)
    a_lo, a_hi = -A, A
    if rc.family_cone:  # the turns that keep the parent's normal in the cone: an interval
        a_lo, a_hi = _cone_interval(T0, g, f_e, sc.mu, A)
    q = q.to(u0)
    alpha = a_lo[..., None] + q[:, 0] * (a_hi - a_lo)[..., None]  # (*B, K, M)
    alpha = torch.cat((torch.zeros_like(alpha[..., :1]), alpha), -1)  # the parent first
    pivot = p + _rot2(alpha, u0[..., None, :2] - p)  # (*B, K, 1 + M, 2)
    tang = _rot2(alpha, tangent[..., None, :])
    if rc.family_chord:  # slides that keep the translation in the box: a chord per turn
        s_lo, s_hi = _box_chord(pivot, tang, half[:2], diag)
    else:
        s_lo, s_hi = torch.full_like(alpha, -diag), torch.full_like(alpha, diag)
    chord = s_hi - s_lo
    slide = s_lo + torch.cat((torch.zeros_like(q[:1, 1]), q[:, 1])) * chord
    slide[..., 0] = 0.0
    t = pivot + slide[..., None] * tang
    u = torch.cat((t, (u0[..., None, 2] + alpha)[..., None]), -1)  # (*B, K, 1 + M, 3)
    u[..., 0, :] = u0
    ce = c_e[..., None, None, :]  # (*B, K, 1, 1, 3)
    for it in range(3):
        T = geo.se2_to_matrix(u) @ nom
        co = geo.transform_points(geo.invert(T), ce)[..., 0, :]
        d, g = obj.sdf(co)
        n_e = (T[..., :3, :3] @ g[..., None])[..., 0]
        if it == 2:
            break
        nin = n_e[..., [0, 2]]
        step = d[..., None] * nin / nin.square().sum(-1, keepdim=True).clamp(min=1e-6)
        u = torch.cat((u[..., :2] + step, u[..., 2:]), -1)
    cos = -(n_e * f_e[..., None, :]).sum(-1) / (
        n_e.norm(dim=-1) * f_e.norm(dim=-1)[..., None]
    ).clamp(min=1e-12)
    ok = (d.abs() < rc.family_tol) & (cos >= math.cos(math.atan(sc.mu)))
    ok = ok & ((u / half).abs() <= 1).all(-1)
    width = m.gripper_width.to(u).reshape(*m.batch_shape, 1, 1)
    ok = ok & grasp_valid(obj, T, width, sc.grasp_tol)
    region = getattr(obj, "contact_region", None)
    if sc.use_contact_region and region is not None and not bool(region.all()):
        cp = torch.as_tensor(obj.contact_points).to(u)
        near = (co[..., None, :] - cp).norm(dim=-1).amin(-1)
        ok = ok & (near < 2 * rc.family_tol)
    log_range = (a_hi - a_lo).clamp(min=1e-12).log()
    return u, ok, T, log_range, chord


def family_means(
    event: Any,
    xzt: dict[str, torch.Tensor],
    beliefs: dict[str, ContactBelief],
    scope_config: Any,
    refine_config: RefineConfig | None = None,
    pen_points: torch.Tensor | None = None,
) -> tuple[dict[str, torch.Tensor], torch.Tensor, dict[str, torch.Tensor]]:
    """The mean pose of each object over the contact family of each pair ``xzt[k] (*B, K, 3)``.

    One contact leaves a two-parameter family of tool poses (turn about the contact, slide
    along the surface) and a smaller one of poker poses on which every loss vanishes; with the
    uniform prior box the posterior is uniform on the family (within the box, grasp validity,
    the friction cone and no overlap with the pair's other object), so its mean, not the point
    where the filter stopped, is the estimate with the least expected error. Per pair and
    object, ``rc.family_samples`` poses of that family (see :func:`_family_samples`) around the
    pair's weighted contact point (its beliefs; the tool's moved ``rc.family_anchor`` of the way
    to the poker's) and force, checked for overlap with the
    other object of the pair (deepest poker point inside the tool > ``family_pen_tol``), are
    averaged (SE(2) mean; the parent is always one of them).

    Returns ``(means {"poker", "tool"} (*B, K, 3), log_volume (*B, K), accepted {k: (*B, K)})``:
    ``log_volume`` is the log of the family's sampled volume of both objects (accepted
    fraction x sampled range), the pair's marginal likelihood up to a constant.
    """

    rc = refine_config or RefineConfig()
    sc = scope_config
    nb = len(event.batch_shape)
    ref = xzt["poker"]
    if pen_points is None:
        pen_points = torch.as_tensor(event.poker.object.surface_points)
    pen = _subsample(pen_points.detach().to(ref), rc.penetration_points)
    eng = torch.quasirandom.SobolEngine(2, scramble=True, seed=rc.family_seed)
    q = eng.draw(rc.family_samples, dtype=torch.float64).to(ref)
    samples, oks, Ts = {}, {}, {}
    log_vol = torch.zeros_like(ref[..., 0])
    wts = {}
    c_w = {k: beliefs[k].mean_point().to(ref) for k in OBJECTS}
    a = float(rc.family_anchor)
    c_w["tool"] = (1 - a) * c_w["tool"] + a * c_w["poker"]  # the tool touches nearer the poker
    for k in OBJECTS:
        b = beliefs[k]
        f_w = (b.weights[..., None] * b.forces_world).sum(-2).to(ref)
        samples[k], oks[k], Ts[k], lr, wts[k] = _family_samples(
            event, k, xzt[k], c_w[k], f_w, sc, rc, q
        )
        log_vol = log_vol + lr
    # overlap with the other object of the pair, at its own (parent) pose
    T_we = {k: _batch_view(getattr(event, k).T_world_ee.to(ref), nb, 1) for k in OBJECTS}
    T_w0 = {k: T_we[k] @ Ts[k][..., 0, :, :] for k in OBJECTS}  # (*B, K, 4, 4) parents
    T_rel = {
        "poker": geo.invert(T_w0["tool"])[..., None, :, :]
        @ (T_we["poker"][..., None, :, :] @ Ts["poker"]),
        "tool": geo.invert(T_we["tool"][..., None, :, :] @ Ts["tool"])
        @ T_w0["poker"][..., None, :, :],
    }
    for k in OBJECTS:
        deep = point_clusters(pen).deepest(T_rel[k], event.tool.object, oks[k])
        oks[k] = oks[k] & (deep < rc.family_pen_tol)
        oks[k][..., 0] = True
    means, accepted = {}, {}
    for k in OBJECTS:
        accepted[k] = oks[k].to(ref).sum(-1)
        # importance weights: a slide drawn on a chord of length L has density 1 / L
        w = oks[k].to(ref) * wts[k].clamp(min=1e-9)
        means[k] = geo.se2_weighted_mean(samples[k], w)
        log_vol = log_vol + (w.sum(-1) / w.shape[-1]).log()
    return means, log_vol, accepted


def _take(t: torch.Tensor, nb: int, k: int) -> torch.Tensor:
    return t.narrow(nb, 0, k)


def _put_belief(full: ContactBelief, top: ContactBelief, nb: int, k: int) -> ContactBelief:
    """``full`` (batch ``(*B, n)``) with its first ``k`` pairs replaced by ``top``."""

    def put(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        rest = a.narrow(nb, k, a.shape[nb] - k)
        return torch.cat((b.to(a.dtype), rest), nb)

    return full.map(put, top)


def refine_kept(
    event: Any,
    kept_xzt: dict[str, torch.Tensor],
    kept_beliefs: dict[str, ContactBelief],
    log_weights: torch.Tensor,
    scope_config: Any,
    pen_points: torch.Tensor | None = None,
    final: bool | None = None,
) -> tuple[dict[str, torch.Tensor], dict[str, ContactBelief], torch.Tensor, RefineResult]:
    """SCOPE's hook: refine the best ``top_k`` of an iteration's kept pairs (sorted best first).

    Args:
        kept_xzt: {"poker": (*B, n, 3), "tool": ...} the kept pairs' poses.
        kept_beliefs: the kept pairs' CPF beliefs (batch ``(*B, n)``).
        log_weights: ``(*B, n)`` the kept pairs' normalised log-weights.
        scope_config: the ScopeConfig; its ``refine`` is the RefineConfig used.
        final: whether this is SCOPE's last iteration (the family mean runs only there);
            SCOPE passes it. None: True with ``when="last"`` (only the last iteration is
            refined), False with ``when="every"``.
    Returns:
        ``(xzt, beliefs, log_weights, result)``: the kept set with its first ``top_k`` pairs
        replaced by their accepted poses and re-fitted beliefs (in the final call with
        ``family_samples > 0``: every pair replaced by its family mean, see
        :func:`family_means`), the pair log-weights (unchanged unless ``reweight > 0`` or
        ``family_mass``), and the :class:`RefineResult` of the refined pairs.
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
    if final is None:
        final = rc.when == "last"
    if final and rc.family_samples > 0:
        t0 = time.perf_counter()
        with torch.no_grad():
            xzt, log_vol, acc = family_means(event, xzt, bel, scope_config, rc, pen_points)
        if rc.family_mass:
            log_weights = normalize_log_weights(log_weights + log_vol.to(log_weights))
        res.family_accepted = acc
        res.elapsed_s += time.perf_counter() - t0
    return xzt, bel, log_weights, res

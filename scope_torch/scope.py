"""SCOPE: simultaneous contact and object pose estimation for two grasped objects in contact.

Per iteration (the paper's SCOPE algorithm), batched end to end:

1. the pose noise model moves every pose particle ``[x, z, theta]_E`` of both objects
   (uniform, +-2.5 mm and +-2.5 deg by default; moves that break grasp validity are undone);
2. CPFGrasp runs for every pose particle of both objects in one batched, lock-step call;
3. all ``N_opp^2`` (poker, tool) pose pairs are scored with
   ``S_OPP = eta_P L_P + eta_C L_C + eta_F L_F`` (see :mod:`scope_torch.losses`);
4. the best ``N_opp`` pairs are kept, their likelihoods ``exp(spread * S_OPP)`` renormalised,
   and ``N_opp`` pairs drawn among them by low-variance resampling; each object's new particle
   set is the corresponding member of the drawn pairs.

Pose particles live in the hand plane of each end-effector: ``T_ee_obj = se2(x, z, theta) @
T_ee_obj_nominal``. A trial batch (``run_batch``) is one more leading dimension of every tensor.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import torch

from . import geometry as geo
from .contact_model import JointContact
from .cpf import ContactBelief, CPFConfig, CPFGrasp, NoContactError
from .events import ContactEvent, check_covariance, stack_events
from .geometry import se2_weighted_mean
from .grasp import grasp_valid
from .losses import LOSS_NAMES, PAIR_LOSSES, PairContext, pair_score, penetration_term
from .point_index import PointClusters, derived_table, point_clusters
from .pose_prior import UniformBoxPrior
from .pose_search import PoseSearchConfig, sample_chains, search_pairs
from .refine import RefineConfig, refine_kept
from .resample import low_variance_resample, normalize_log_weights

__all__ = [
    "ScopeConfig",
    "Scope",
    "ScopeResult",
    "PoseBelief",
    "SearchRecord",
    "PosteriorRecord",
    "se2_weighted_mean",
    "best_pairs",
]

OBJECTS = ("poker", "tool")
#: what a touch that one arm's noise hides does (:attr:`ScopeConfig.soft_touch`)
SOFT_TOUCH = ("use", "skip", "refuse")


@dataclass
class ScopeConfig:
    """SCOPE parameters; defaults are the paper's SCOPE table and the authors' code.

    Attributes:
        n_clp: contact particles per pose particle (N_clp).
        n_opp: pose particles per object (N_opp); N_opp^2 pairs are scored per iteration.
        n_cs: CPFGrasp steps per pose iteration (N_cs).
        n_os: pose iterations (N_os; the paper's table says 10, the authors' config runs 20).
        n_f: friction cone edges (N_f).
        mu: friction coefficient of the cone.
        eta_p, eta_c, eta_f: weights of L_P, L_C, L_F in S_OPP.
        eps_pp: epsilon_PP, the penetrated poker area (mm^2) that costs nothing. L_P = max(0, N_PP -
            eps_PP) with N_PP the area (mm^2) of the poker's surface whose tool SDF is below
            ``penetration_threshold`` (:func:`~scope_torch.losses.penetration_term`), not the
            authors' point count, which depends on how densely the poker is sampled. Conversion
            of their 144 points (MMintLab/scope, models/poking_tool.pkl and scripts/scope.py):
            their poker SDF is a 100^3 grid whose values are in cm and whose smallest magnitude,
            one voxel, is 0.0773, i.e. 0.773 mm voxels; its surface points are the voxel
            centres with |SDF| < 0.08 cm, the two voxel layers either side of the surface:
            18,162 points, most of them on the 49.5 mm disk; N_PP counts only the ones on the
            rod beyond the disk (z > 26.55 mm: 1,416 points on ~472 mm^2 of rod, i.e. 3.0 points
            per mm^2; 3.45 per mm^2 on the disk's flat faces, 2 / 0.773^2 = 3.35 in theory). So
            144 points = 144 / 3.0 = 48 mm^2 of poker surface (what a 4 mm hemispherical tip
            shows within 1.9 mm of a flat face), and eps_pp = 48.
        eta_p: weight of L_P per mm^2: the authors' 0.005 per point x 3.0 points per mm^2 =
            0.015, so that one mm^2 beyond eps_PP costs what 3 of their points did.
        penetration_threshold: a poker point counts towards N_PP where the tool's SDF is below
            this (m). 0: inside the tool (the paper's definition). The authors' code compares
            the tool's voxel value (cm) at the point's voxel with sdf_upper = 0.11 (both
            divided by the grid size, 100), i.e. it also counts points in the first free voxel
            layer, within about 1.1 mm of the tool; ``penetration_threshold=0.0011`` is that.
        penetration_set: the poker point set of N_PP: "area" (default: Poisson-disk samples
            ``penetration_spacing`` apart with Monte Carlo Voronoi areas,
            :meth:`~scope_torch.objects.ObjectModel.area_samples`) or "voxel_band" (the authors'
            kind: centres of a 0.773 mm grid within one voxel of the surface, each mesh area / P,
            :meth:`~scope_torch.objects.ObjectModel.voxel_band_samples`).
        penetration_spacing: sample spacing of the "area" set (m).
        eta_q: weight of an evidence term that is not in the paper (0 = the paper's score):
            ``S_OPP += eta_q (QP_min(H_p) + QP_min(H_t)) / 2``, the negative profile
            log-likelihood of each pose (its best contact particle's whitened NNLS residual), so
            that poses whose CPF cannot explain their arm's wrench at all are penalised.
        losses: which of "penetration", "contact", "force" (the paper's) and "joint_contact"
            enter S_OPP (the ablation switch).
        spread: pair likelihood exp(spread * S_OPP) and contact likelihood
            exp(spread * QP / qp_scale) (authors: -0.5).
        qp_scale: CPF cost scale (authors: 10).
        contact_step: contact motion model half-width (m).
        pose_noise: half-widths of the uniform pose noise per iteration [x (m), z (m), theta (rad)].
        init_box: half-widths of the uniform initial pose box per object, [x, z, theta].
        grasp_tol: grasp validity distance (m): a pad centre within this of the surface.
        init_oversample: candidates drawn per wanted initial particle before validity filtering.
        min_acceptance: error if fewer than this fraction of initial candidates are valid.
        penetration_points: if set, N_PP uses this many points of its set (evenly subsampled;
            each then stands for the set's total area / this many), and the refinement's
            smooth penetration this many of the poker's ``surface_points``; None: all of them.
        use_contact_region: contact particles only on each object's contact region (the
            poker's tip; the whole tool).
        cpf_init: CPFGrasp's particle initialisation, "uniform" (the paper) or "scored" (see
            :class:`~scope_torch.cpf.CPFConfig`).
        cpf_evaluate: how CPFGrasp computes particle costs, "auto" (default), "table" or
            "particles" (:class:`~scope_torch.cpf.CPFConfig`): the same filter either way; the
            cost tables make a trial several times faster.
        num_threads: torch intra-op threads of the eager ops on the CPU during a run,
            restored afterwards (default 1: those tensors are small, and on a 2-core machine
            torch's intra-op threading made them slower, up to ~10x under load, measured); None
            keeps torch's setting. The fused kernels of :mod:`scope_torch.fast` run on
            :func:`scope_torch.fast.kernel_threads` threads (every core by default) whatever
            this is.
        refine: optional refinement config (see scope_torch.refine), None for the paper's method.
        eta_prior: weight of an optional log-prior term of the pose prior (``Scope(config,
            prior)``) in the pair score, ``S_OPP -= eta_prior (log p(H_p) + log p(H_t))``
            (log-probabilities floored at -1e4); 0 (the default) leaves the score untouched.
        eta_miss: several touches: weight of the free-space term of a missed poke, per mm^2 of
            poker surface inside the tool (tool SDF < 0) summed over the stroke's poses
            (``ArmMeasurement.path``); the same unit cost as L_P's ``eta_p``: a pose pair under
            which the missed stroke would have gone through the tool is penalised by how much.
        eta_joint, joint_gap_sigma: weight of the joint contact loss L_J (not in the paper; it
            enters S_OPP only when "joint_contact" is in ``losses``): for each pose pair the
            point where the two surfaces meet (the poker's surface point deepest in or nearest
            to the tool, projected onto the tool) must explain both arms' wrenches with one
            friction-cone force each, and the surfaces must touch, ``L_J = QP_tool + QP_poker +
            (gap / joint_gap_sigma)^2`` (:func:`~scope_torch.losses.joint_contact`), plus
            ``|n_tool + n_poker|^2 / joint_tangency_sigma^2`` when that is set (None: off).
        eta_approach: several touches (not in the paper; 0, the default, leaves the score
            as it is): weight of the same free-space term for the stroke of a touch that hit,
            over its poses before the stop (the poker reached the contact through free space),
            per mm^2 of poker surface inside the tool.
        miss_path_poses: the stroke of a miss is resampled to this many evenly spaced poses.
        touch_tol: several touches: the largest difference (m) between two touches' gripper
            widths on one arm; a larger one means another grasp, which memory cannot model.
        rejuvenate: several touches: when a run continues from a previous result, this many
            fresh candidates per object are drawn from the prior box beside the previous
            particles, and the ``N_opp`` with the lowest summed single-contact evidence over
            all touches (:meth:`~scope_torch.cpf.CPFGrasp.best_costs`: the best QP cost over
            the object's whole contact region) start the run. A single touch cannot tell the
            modes of the tool's rotation apart, so the previous particles may all sit in a wrong
            one; the touches so far may tell. 0: continue from the previous particles only.
            Its measured effect and cost: docs/multitouch.md ("Memory").
        soft_touch: several touches: what a touch that only one arm detects does (a hit whose
            force on the other arm is within ``CPFConfig.min_force_sigma`` of that arm's noise:
            at a Franka's joint-torque noise a push of a few newtons often is, while the
            poking arm's F/T sensor sees it clearly). "use" (default): it is scored on what it
            holds: in the filter by its geometry only (the penetration term; the quiet arm's
            contact fit is noise, so the contact and force terms and the evidence term skip
            it), in the pose search by the joint contact model, which whitens each arm's
            wrench by its own noise, so the quiet arm just weighs little; rejuvenation reads
            only the detecting arm's evidence; refinement needs the latest touch detected by
            both. "skip": it is left out, with a warning naming it (a sequence of one grasp
            runs as if it had not been recorded). "refuse": :class:`NoContactError` naming
            the event, as the paper's single-touch SCOPE does. A touch neither arm detects
            (and not marked a miss) is skipped with a warning under "use" and "skip". A
            single touch without memory is always refused (the paper's SCOPE needs both
            arms' contact wrenches), and so is a sequence none of whose touches is usable.
        search: several touches (not in the paper; on by default, None returns the filter's
            kept pairs as before): after the pose iterations of a run with several touches,
            for the trials with at least ``search.min_hits`` (1) touches that hit, a
            cross-entropy search over pose pairs on the joint contact model of every touch
            and the misses' free space (:mod:`scope_torch.pose_search`), started from the
            kept pairs, then (``search.chain_steps`` > 0, the default) Markov chains on the
            posterior ``exp(search.spread * S)`` from its best pairs: ``N_opp`` posterior
            samples become the result's poses (equal weights; without the chains the search's
            best pairs, weights ``exp(search.spread * S)``), with CPFGrasp's contacts re-fitted
            on them, and the posterior mean is the estimate (:attr:`ScopeResult.posterior`).
            A single touch is never searched (the paper's SCOPE). What the search and the
            chains buy, and what they cost: docs/multitouch.md ("What one more touch buys") and
            docs/results.md (speed); ``chain_steps`` sets the chains' cost.
    """

    n_clp: int = 20
    n_opp: int = 10
    n_cs: int = 30
    n_os: int = 10
    n_f: int = 8
    mu: float = 0.4
    eta_p: float = 0.015
    eta_c: float = 20.0
    eta_f: float = 1.0
    eta_joint: float = 0.0
    joint_gap_sigma: float = 0.001
    joint_tangency_sigma: float | None = None
    eps_pp: float = 48.0
    penetration_threshold: float = 0.0011
    penetration_set: str = "area"
    penetration_spacing: float = 0.0007
    eta_q: float = 0.0
    losses: tuple[str, ...] = LOSS_NAMES
    spread: float = -0.5
    qp_scale: float = 10.0
    contact_step: float = 0.005
    pose_noise: tuple[float, float, float] = (0.0025, 0.0025, math.radians(2.5))
    init_box: dict[str, tuple[float, float, float]] = field(
        default_factory=lambda: {
            "poker": (0.01, 0.01, math.radians(45.0)),
            "tool": (0.03, 0.03, math.radians(45.0)),
        }
    )
    grasp_tol: float = 0.001
    init_oversample: int = 20
    min_acceptance: float = 0.005
    penetration_points: int | None = None
    use_contact_region: bool = True
    cpf_init: str = "uniform"
    cpf_evaluate: str = "auto"
    refine: RefineConfig | None = None
    num_threads: int | None = 1
    eta_prior: float = 0.0
    eta_miss: float = 0.015
    eta_approach: float = 0.0
    miss_path_poses: int = 8
    touch_tol: float = 0.001
    rejuvenate: int = 100
    search: PoseSearchConfig | None = field(default_factory=PoseSearchConfig)
    soft_touch: str = "use"

    def __post_init__(self) -> None:
        for name, allowed in (
            ("cpf_init", ("uniform", "scored")),
            ("cpf_evaluate", ("auto", "table", "particles")),
            ("penetration_set", ("area", "voxel_band")),
            ("soft_touch", SOFT_TOUCH),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"ScopeConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}"
                )
        if self.refine is not None:
            if not isinstance(self.refine, RefineConfig):
                raise TypeError(
                    "ScopeConfig.refine must be None or a scope_torch.refine.RefineConfig, got "
                    f"{type(self.refine).__name__}"
                )
        if self.search is not None and not isinstance(self.search, PoseSearchConfig):
            raise TypeError(
                "ScopeConfig.search must be None or a scope_torch.pose_search.PoseSearchConfig, "
                f"got {type(self.search).__name__}"
            )
        if (
            self.search is not None
            and self.search.size(self.n_opp) - self.search.fresh < self.n_opp
        ):
            raise ValueError(
                f"ScopeConfig.search: n - fresh ({self.search.n - self.search.fresh}) must be at "
                f"least n_opp ({self.n_opp}), the pairs it keeps (or leave search.n None)"
            )
        if self.num_threads is not None and (
            not isinstance(self.num_threads, int) or self.num_threads < 1
        ):
            raise ValueError(
                f"ScopeConfig.num_threads must be None or >= 1, got {self.num_threads!r}"
            )
        for name in ("n_clp", "n_opp", "n_cs", "n_os", "n_f", "init_oversample"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"ScopeConfig.{name} must be an integer >= 1, got {v!r}")
        self.losses = tuple(self.losses)
        bad = [x for x in self.losses if x not in PAIR_LOSSES]
        if bad or not self.losses:
            raise ValueError(
                f"ScopeConfig.losses must be a non-empty subset of {tuple(PAIR_LOSSES)}, got "
                f"{self.losses}"
            )
        for x in self.losses:
            if not hasattr(self, PAIR_LOSSES[x].weight):
                raise ValueError(
                    f"ScopeConfig.losses: {x!r} is weighed by ScopeConfig.{PAIR_LOSSES[x].weight}"
                    ", which this config does not have"
                )
        for k in OBJECTS:
            if k not in self.init_box or len(self.init_box[k]) != 3:
                raise ValueError(f"ScopeConfig.init_box needs a 3-tuple for {k!r}")
        self._check_ranges()

    def _check_ranges(self) -> None:
        """Every numeric field in its valid range, named ``ScopeConfig.<field>`` on failure."""

        def num(name: str, v: Any) -> float:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"ScopeConfig.{name} must be a finite number, got {v!r}")
            return float(v)

        def need(name: str, ok: bool, what: str) -> None:
            if not ok:
                raise ValueError(f"ScopeConfig.{name} must be {what}, got {getattr(self, name)!r}")

        need("mu", num("mu", self.mu) > 0.0, "> 0 (a friction coefficient)")
        for name in (
            "eta_p",
            "eta_c",
            "eta_f",
            "eta_q",
            "eta_prior",
            "eps_pp",
            "eta_miss",
            "eta_approach",
            "eta_joint",
        ):
            need(name, num(name, getattr(self, name)) >= 0.0, ">= 0")
        need("joint_gap_sigma", num("joint_gap_sigma", self.joint_gap_sigma) > 0.0, "> 0 (metres)")
        if self.joint_tangency_sigma is not None:
            ts = num("joint_tangency_sigma", self.joint_tangency_sigma)
            need("joint_tangency_sigma", ts > 0.0, "None or > 0")
        need("spread", num("spread", self.spread) < 0.0, "< 0 (likelihood exp(spread * cost))")
        need("qp_scale", num("qp_scale", self.qp_scale) > 0.0, "> 0")
        need("contact_step", num("contact_step", self.contact_step) >= 0.0, ">= 0 (metres)")
        pt = num("penetration_threshold", self.penetration_threshold)
        need("penetration_threshold", pt >= 0.0, ">= 0 (metres)")
        ps = num("penetration_spacing", self.penetration_spacing)
        need("penetration_spacing", ps > 0.0, "> 0 (metres)")
        need("grasp_tol", num("grasp_tol", self.grasp_tol) > 0.0, "> 0 (metres)")
        need("touch_tol", num("touch_tol", self.touch_tol) >= 0.0, ">= 0 (metres)")
        rj = self.rejuvenate
        need(
            "rejuvenate",
            isinstance(rj, int) and not isinstance(rj, bool) and rj >= 0,
            "an integer >= 0",
        )
        mp = self.miss_path_poses
        need(
            "miss_path_poses",
            isinstance(mp, int) and not isinstance(mp, bool) and mp >= 1,
            "an integer >= 1",
        )
        ma = num("min_acceptance", self.min_acceptance)
        need("min_acceptance", 0.0 <= ma <= 1.0, "in [0, 1] (a fraction)")
        if len(self.pose_noise) != 3 or any(num("pose_noise", v) < 0.0 for v in self.pose_noise):
            raise ValueError(
                "ScopeConfig.pose_noise must be 3 half-widths >= 0 [x (m), z (m), theta (rad)], "
                f"got {self.pose_noise!r}"
            )
        for k in OBJECTS:
            if any(num("init_box", v) <= 0.0 for v in self.init_box[k]):
                raise ValueError(
                    f"ScopeConfig.init_box[{k!r}] must hold half-widths > 0 (the prior box), "
                    f"got {self.init_box[k]!r}"
                )
        pp = self.penetration_points
        if pp is not None and (isinstance(pp, bool) or not isinstance(pp, int) or pp < 1):
            raise ValueError(f"ScopeConfig.penetration_points must be None or >= 1, got {pp!r}")
        if not isinstance(self.use_contact_region, bool):
            raise ValueError(
                f"ScopeConfig.use_contact_region must be a bool, got {self.use_contact_region!r}"
            )

    def cpf_config(self) -> CPFConfig:
        return CPFConfig(
            n_particles=self.n_clp,
            n_steps=self.n_cs,
            n_edges=self.n_f,
            mu=self.mu,
            step_size=self.contact_step,
            spread=self.spread,
            qp_scale=self.qp_scale,
            use_contact_region=self.use_contact_region,
            init=self.cpf_init,
            evaluate=self.cpf_evaluate,
        )


def best_pairs(S: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ``k`` lowest-score pairs of ``S (..., N_p, N_t)``, best first.

    Returns ``(i_poker (..., k), j_tool (..., k), score (..., k))``.
    """
    n_t = S.shape[-1]
    flat = S.reshape(*S.shape[:-2], -1)
    kept, idx = flat.topk(k, dim=-1, largest=False, sorted=True)
    return idx // n_t, idx % n_t, kept


@dataclass
class PoseBelief:
    """Pose particles of one object: ``xzt (..., N, 3)`` in-hand-plane parameters relative to
    the nominal grasp, ``T_ee_obj (..., N, 4, 4)``, and normalised ``log_weights (..., N)``."""

    xzt: torch.Tensor
    T_ee_obj: torch.Tensor
    log_weights: torch.Tensor

    @property
    def weights(self) -> torch.Tensor:
        return self.log_weights.exp()


@dataclass
class SearchRecord:
    """The several-touch pose search of a result (:attr:`ScopeResult.search`), batch ``(*B)``.

    Attributes:
        used: ``(*B,)`` bool: the trials whose poses are the search's (the others, with fewer
            than ``search.min_hits`` touches that hit, keep the filter's pairs and weights).
        start_score: ``(*B,)`` the best pair score of the filter's kept pairs.
        score: ``(*B, N_opp)`` the found pairs' scores.
        xzt: ``{"poker", "tool"}: (*B, N_opp, 3)`` the filter's kept pairs before the search.
        elapsed_s: the search's wall time (with its chains).
    """

    used: torch.Tensor
    start_score: torch.Tensor
    score: torch.Tensor
    xzt: dict[str, torch.Tensor]
    elapsed_s: float = 0.0

    def to_dict(self) -> dict[str, torch.Tensor]:
        """The flat form (the JSON keys): ``start_score``, ``score``, ``used``, ``xzt_poker``,
        ``xzt_tool``, ``elapsed_s``."""
        return {
            "start_score": self.start_score,
            "score": self.score,
            "used": self.used,
            **{f"xzt_{k}": v for k, v in self.xzt.items()},
            "elapsed_s": torch.tensor(self.elapsed_s),
        }


@dataclass
class PosteriorRecord:
    """The several-touch search's posterior chains (:attr:`ScopeResult.posterior`).

    Attributes:
        used: ``(*B,)`` bool, as :attr:`SearchRecord.used`.
        mean: ``{"poker", "tool"}: (*B, 3)`` the posterior means (:meth:`ScopeResult.estimate_xzt`
            returns them for the used trials).
        sd: ``{"poker", "tool"}: (*B, 3)`` the posterior standard deviations.
        acceptance: ``(*B,)`` the share of accepted moves.
        score: ``(*B, N_opp)`` S of the posterior samples kept as ``poses`` (equal weights).
    """

    used: torch.Tensor
    mean: dict[str, torch.Tensor]
    sd: dict[str, torch.Tensor]
    acceptance: torch.Tensor
    score: torch.Tensor

    def to_dict(self) -> dict[str, torch.Tensor]:
        """The flat form (the JSON keys): ``used``, ``acceptance``, ``mean_poker``,
        ``mean_tool``, ``sd_poker``, ``sd_tool``, ``score``."""
        return {
            "used": self.used,
            "acceptance": self.acceptance,
            **{f"mean_{k}": v for k, v in self.mean.items()},
            **{f"sd_{k}": v for k, v in self.sd.items()},
            "score": self.score,
        }


@dataclass
class ScopeResult:
    """What SCOPE returns for one event (or a batch of events: one more leading dimension).

    Attributes:
        poses: {"poker": PoseBelief, "tool": PoseBelief}: the kept pose pairs of the last
            iteration (before its resampling) with their pair weights.
        contacts: {"poker": ContactBelief, "tool": ContactBelief} of those kept pairs.
        particles: {"poker": (..., N_opp, 3), "tool": ...}: the resampled particle sets after the
            last iteration (what a next event's filter would start from).
        history: per-iteration dict of tensors: "xzt_poker", "xzt_tool" (kept pairs),
            "weights", "penetration", "n_pp" (N_PP, mm^2), "contact", "force", "score" (each
            (..., N_opp)).
        nominal: {"poker": (4, 4), "tool": (4, 4)} nominal grasps the xzt are relative to.
        radius_of_gyration: {"poker": m, "tool": m} from the objects' metadata (for E_agg).
        config: the ScopeConfig used. elapsed_s: wall time of the run.
        events: every touch this result has seen, in order (the last is this run's event);
            ``Scope.run(next_event, init=result)`` continues from them (memory).
        touch_contacts: with several touches, {"poker", "tool"}: ContactBelief of every touch
            for the kept pairs, batch ``(..., K, N_opp)`` (``contacts`` holds the last touch's);
            None for a single touch.
        search: a :class:`SearchRecord` when ``ScopeConfig.search`` ran; else None.
        posterior: a :class:`PosteriorRecord` when the search's posterior chains ran
            (``search.chain_steps > 0``); else None.
    """

    poses: dict[str, PoseBelief]
    contacts: dict[str, ContactBelief]
    particles: dict[str, torch.Tensor]
    history: list[dict[str, torch.Tensor]]
    nominal: dict[str, torch.Tensor]
    radius_of_gyration: dict[str, float]
    config: ScopeConfig
    elapsed_s: float = 0.0
    events: list[ContactEvent] = field(default_factory=list)
    touch_contacts: dict[str, ContactBelief] | None = None
    search: SearchRecord | None = None
    posterior: PosteriorRecord | None = None

    def estimate_xzt(self) -> dict[str, torch.Tensor]:
        """Each object's estimated hand-plane pose, ``(..., 3)``: the weighted SE(2) mean of its
        kept pose particles, or, for the trials whose several-touch search ran its posterior
        chains (``posterior.used``), the posterior mean of the chains' samples."""
        out = {k: se2_weighted_mean(p.xzt, p.weights) for k, p in self.poses.items()}
        post = self.posterior
        if post is not None:
            u = post.used[..., None]
            out = {k: torch.where(u, post.mean[k].to(v), v) for k, v in out.items()}
        return out

    def estimate(self) -> dict[str, torch.Tensor]:
        """``{"poker": (..., 4, 4), "tool": (..., 4, 4)}``: estimated T_ee_obj of each object."""
        return {
            k: geo.se2_to_matrix(v) @ self.nominal[k].to(v) for k, v in self.estimate_xzt().items()
        }

    def contact_point(self) -> torch.Tensor:
        """``(..., 3)`` world-frame contact estimate: the weighted mean over kept pairs of the
        mean of both objects' contact particles."""
        w = self.poses["tool"].weights
        mid = 0.5 * (self.contacts["poker"].mean_point() + self.contacts["tool"].mean_point())
        return (w[..., None] * mid).sum(-2)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary: estimates, particles, weights, per-iteration losses, and the
        several-touch posterior (``"posterior"``, when its chains ran)."""

        def lst(t: torch.Tensor) -> Any:
            return t.detach().cpu().tolist()

        return {
            "estimate": {k: lst(v) for k, v in self.estimate().items()},
            "estimate_xzt": {k: lst(v) for k, v in self.estimate_xzt().items()},
            "poses": {
                k: {"xzt": lst(p.xzt), "weights": lst(p.weights)} for k, p in self.poses.items()
            },
            "contact_point": lst(self.contact_point()),
            "history": [{k: lst(v) for k, v in h.items()} for h in self.history],
            "config": {
                k: (list(v) if isinstance(v, tuple) else v)
                for k, v in asdict(self.config).items()
                if k != "refine"
            },
            "elapsed_s": self.elapsed_s,
            **(
                {"posterior": {k: lst(v) for k, v in self.posterior.to_dict().items()}}
                if self.posterior is not None
                else {}
            ),
        }


class Scope:
    """The SCOPE estimator. ``Scope(ScopeConfig()).run(event, seed=0)``."""

    def __init__(self, config: ScopeConfig | None = None, prior: Any = None) -> None:
        self.config = config or ScopeConfig()
        if not isinstance(self.config, ScopeConfig):
            raise TypeError(f"config must be a ScopeConfig, got {type(self.config).__name__}")
        if prior is not None and not (hasattr(prior, "sample") and hasattr(prior, "log_prob")):
            raise TypeError(
                f"prior must be a PosePrior (sample and log_prob), got {type(prior).__name__}"
            )
        self.prior = prior  # the user's prior (its log-density enters S_OPP with eta_prior)
        # the initial particles always come from a prior: the given one, else the paper's box
        self.init_prior = prior if prior is not None else UniformBoxPrior.from_config(self.config)
        self.cpf = CPFGrasp(self.config.cpf_config())

    # ------------------------------------------------------------------ public API
    def run(
        self,
        event: ContactEvent,
        seed: int | None = None,
        generator: torch.Generator | None = None,
        init: ScopeResult | None = None,
        particles: dict[str, torch.Tensor] | None = None,
    ) -> ScopeResult:
        """Estimate both in-hand poses and the contact from one event (one touch).

        Args:
            event: a :class:`ContactEvent` (single or batched: then use :meth:`run_batch`).
            seed: seeds a fresh torch.Generator (default 0) unless ``generator`` is given.
            generator: the source of all randomness.
            init: a previous :class:`ScopeResult` to continue from (memory over touches: its
                resampled ``particles`` start this run, and every pose pair is scored on all
                of ``init.events`` plus ``event``, the in-hand poses shared, each touch with its
                own contact).
            particles: starting particles without memory, {"poker": (..., N_opp, 3), "tool":
                ...} in-hand xzt, instead of drawing them from the prior box (not with
                ``init``).
        """
        if not isinstance(event, ContactEvent):
            raise TypeError(f"event must be a ContactEvent, got {type(event).__name__}")
        if init is not None and not isinstance(init, ScopeResult):
            raise TypeError(
                f"init must be a previous ScopeResult (memory), got {type(init).__name__}; "
                "starting particles go in particles="
            )
        if init is not None and particles is not None:
            raise ValueError("give init (a previous result) or particles, not both")
        if particles is not None and not isinstance(particles, dict):
            raise TypeError(
                "particles must be a dict {'poker': (..., N_opp, 3), 'tool': ...}, got "
                f"{type(particles).__name__}"
            )
        touches = [event]
        if isinstance(init, ScopeResult):
            touches, particles = [*(init.events or []), event], init.particles
            memory = bool(init.events) and self.config.soft_touch != "refuse"
            if memory:
                self._check_touches(touches, soft_ok=True)
                if self._drop(touches[-1:], len(touches) - 1)[0]:
                    return init  # skipped: the belief is the previous one
                self._check_usable(touches)
        else:
            memory = False
        return self._run_touches(touches, seed, generator, particles, soft_ok=memory)

    def run_sequence(
        self,
        events: list[ContactEvent],
        seed: int | None = None,
        generator: torch.Generator | None = None,
    ) -> ScopeResult:
        """SCOPE with memory over a recorded list of touches (same grasps, same objects): the
        result of running the touches one after another, each continuing from the previous
        result (``run(events[k], init=result)``), with one generator (``seed``, default 0).
        Each update scores every pose pair on all touches so far in one tensor pass."""
        if isinstance(events, ContactEvent):
            events = [events]
        if not isinstance(events, (list, tuple)) or len(events) < 1:
            raise ValueError("run_sequence needs a non-empty list of ContactEvents")
        events = list(events)
        soft_ok = self.config.soft_touch != "refuse"
        self._check_touches(events, soft_ok=soft_ok)  # every touch checked before any work
        if soft_ok:
            drop = self._drop(events)
            events = [e for e, d in zip(events, drop, strict=True) if not d]
            if not events:
                raise NoContactError(
                    "run_sequence: no touch of the sequence is usable (every one is a hit that "
                    f"ScopeConfig.soft_touch={self.config.soft_touch!r} leaves out)"
                )
            self._check_usable(events)
            if len(events) == 1:  # a single touch: the paper's SCOPE, both arms' wrenches
                soft_ok = False
                self._check_touches(events)
        if generator is None:
            device = events[0].poker.wrench.device
            generator = torch.Generator(device=device).manual_seed(0 if seed is None else int(seed))
        result = None
        for k in range(len(events)):  # one update per touch: the online order, each one batched
            particles = None if result is None else result.particles
            result = self._run_touches(events[: k + 1], None, generator, particles, soft_ok)
        return result

    def _detection(self, touches: list[ContactEvent]) -> dict[str, torch.Tensor]:
        """Per touch, stacked ``(*B, K)``: ``miss``, and whether each arm detects the contact
        (its force out of its noise, :meth:`~scope_torch.cpf.CPFGrasp.detected`)."""
        nb = len(touches[0].batch_shape)
        out = {
            "miss": torch.stack(
                [
                    torch.as_tensor(e.miss, device=e.poker.wrench.device).expand(e.batch_shape)
                    for e in touches
                ],
                nb,
            )
        }
        for k in OBJECTS:
            out[k] = torch.stack([self.cpf.detected(getattr(e, k)) for e in touches], nb)
        return out

    def _touch_roles(self, touches: list[ContactEvent]) -> dict[str, torch.Tensor]:
        """``(*B, K)`` masks: ``full`` (a hit both arms detect: every term), ``geo`` (a hit
        scored by its geometry in the filter and by the joint contact model in the search:
        one arm detects it, ``soft_touch="use"``), ``search`` (the touches the pose search
        scores as hits), ``miss``; a hit in none of them is left out."""
        d = self._detection(touches)
        hit = ~d["miss"]
        both = hit & d["poker"] & d["tool"]
        if self.config.soft_touch != "use":  # "refuse" was checked; "skip" leaves them out
            return {"full": both, "geo": torch.zeros_like(both), "search": both, "miss": d["miss"]}
        one = hit & (d["poker"] ^ d["tool"])
        return {"full": both, "geo": one, "search": both | one, "miss": d["miss"]}

    def _drop(self, touches: list[ContactEvent], offset: int = 0) -> list[bool]:
        """Which touches are left out in every trial (warned, naming them); in a batch whose
        trials differ, a left-out touch weighs nothing in its trials (warned too)."""
        r = self._touch_roles(touches)
        d = self._detection(touches)
        out = []
        nb = r["full"].dim() - 1
        for i in range(len(touches)):  # over the touches of a check, not a hot path
            sel = (slice(None),) * nb + (i,)
            left = ~(r["full"][sel] | r["geo"][sel] | r["miss"][sel])
            if not bool(left.any()):
                out.append(False)
                continue
            where = f" in trials {torch.nonzero(left).tolist()}" if left.dim() else ""
            whole = bool(left.all())
            none = bool((left & ~d["poker"][sel] & ~d["tool"][sel]).all())
            warnings.warn(
                f"events[{i + offset}]{where}: a hit whose force "
                f"{'neither arm' if none else 'only one arm'} "
                f"detects (within CPFConfig.min_force_sigma {self.cpf.config.min_force_sigma} "
                "sigma of the noise) is left out (ScopeConfig.soft_touch="
                f"{self.config.soft_touch!r})",
                stacklevel=3,
            )
            out.append(whole)
        return out

    def _check_usable(self, touches: list[ContactEvent]) -> None:
        """Refuse a sequence that, in some trial, has no usable touch."""
        r = self._touch_roles(touches)
        ok = (r["full"] | r["geo"] | r["miss"]).any(-1)
        if not bool(ok.all()):
            where = f" in trials {torch.nonzero(~ok).tolist()}" if ok.dim() else ""
            raise NoContactError(
                f"no touch of the sequence is usable{where}: each is a hit whose force "
                "neither arm (or, with ScopeConfig.soft_touch='skip', only one arm) detects"
            )

    def _run_touches(
        self,
        touches: list[ContactEvent],
        seed: Any,
        generator: Any,
        init: Any,
        soft_ok: bool = False,
    ) -> ScopeResult:
        event = touches[-1]
        if generator is None:
            device = event.poker.wrench.device
            generator = torch.Generator(device=device).manual_seed(0 if seed is None else int(seed))
        n_threads = self.config.num_threads
        if n_threads is None or event.poker.wrench.device.type != "cpu":
            return self._run(touches, generator, init, soft_ok)
        before = torch.get_num_threads()
        torch.set_num_threads(n_threads)
        try:
            return self._run(touches, generator, init, soft_ok)
        finally:
            torch.set_num_threads(before)

    def run_batch(
        self,
        events: ContactEvent | list[ContactEvent],
        seed: int | None = None,
        generator: torch.Generator | None = None,
        init: ScopeResult | None = None,
        particles: dict[str, torch.Tensor] | None = None,
    ) -> ScopeResult:
        """Many trials in one call: a batched event (leading dimension B) or a list of events
        (stacked). Every tensor of the result has the leading dimension B. ``init`` and
        ``particles`` as in :meth:`run` (a batched previous result continues with memory)."""
        from .events import stack_events

        if isinstance(events, list):
            events = stack_events(events)
        if len(events.batch_shape) != 1:
            raise ValueError(
                f"run_batch needs events with one batch dimension, got {tuple(events.batch_shape)}"
            )
        return self.run(events, seed=seed, generator=generator, init=init, particles=particles)

    # ------------------------------------------------------------------ internals
    def _check_event(self, event: ContactEvent, name: str = "event", soft_ok: bool = False) -> None:
        for k in OBJECTS:
            m = getattr(event, k)
            obj = m.object
            for attr in ("sdf", "surface_points", "surface_normals", "T_ee_obj_nominal"):
                if not hasattr(obj, attr):
                    raise TypeError(
                        f"{name}.{k}.object must be an ObjectModel (load_object(...)); "
                        f"{type(obj).__name__} has no {attr!r}"
                    )
            check_covariance(m.wrench_cov, f"{name}.{k}.wrench_cov")
            miss = torch.as_tensor(event.miss)
            if bool(miss.all()) or soft_ok:
                continue  # a miss has no contact force; its stroke is what it tells
            hit = ~miss
            self.cpf._check_contact(m if not miss.any() else m[hit], f"{name}.{k} (the {k} arm)")

    def _check_touches(self, touches: list[ContactEvent], soft_ok: bool = False) -> None:
        """Every touch valid on its own, and all of one grasp: the same batch shape, objects,
        dtype, device and (within ``touch_tol``) gripper widths; a miss carries its stroke."""
        c = self.config
        first = touches[0]
        many = len(touches) > 1
        for i, e in enumerate(touches):
            name = f"events[{i}]" if many else "event"
            if not isinstance(e, ContactEvent):
                raise TypeError(f"{name} must be a ContactEvent, got {type(e).__name__}")
            self._check_event(e, name, soft_ok)
            if bool(torch.as_tensor(e.miss).any()) and e.poker.path is None:
                raise ValueError(
                    f"{name} is a miss but has no poker.path: a missed poke tells the estimator "
                    "only where the poker went (its stroke), so it needs the path"
                )
            if i == 0:
                continue
            if e.batch_shape != first.batch_shape:
                raise ValueError(
                    f"{name} has batch shape {tuple(e.batch_shape)}, events[0] "
                    f"{tuple(first.batch_shape)}: all touches of a sequence need one batch shape"
                )
            for k in OBJECTS:
                a, b = getattr(first, k), getattr(e, k)
                na, nb = getattr(a.object, "name", None), getattr(b.object, "name", None)
                if a.object is not b.object and na != nb:
                    raise ValueError(
                        f"{name}.{k} holds {nb!r} but events[0].{k} holds {na!r}: the touches of "
                        "a sequence share their objects and grasps"
                    )
                if a.dtype != b.dtype or a.device != b.device:
                    raise ValueError(
                        f"{name}.{k} is {b.dtype} on {b.device}, events[0].{k} {a.dtype} on "
                        f"{a.device}: one dtype and device for all touches"
                    )
                dw = (a.gripper_width - b.gripper_width).abs()
                if float(dw.max()) > c.touch_tol:
                    raise ValueError(
                        f"{name}.{k}'s gripper width differs from events[0]'s by "
                        f"{float(dw.max()) * 1e3:.2f} mm (ScopeConfig.touch_tol "
                        f"{c.touch_tol * 1e3:.2f} mm): another grasp, which memory over touches "
                        "cannot model (the in-hand poses are shared by all touches)"
                    )

    def _stack_touches(self, touches: list[ContactEvent]) -> ContactEvent:
        """The touches as one event with batch ``(*B, K)``: touch k at index k after the trial
        dimensions. Strokes are resampled to ``miss_path_poses`` poses (a touch without one
        stands still at its ``T_world_ee``; only misses use them)."""
        P = self.config.miss_path_poses
        nb = len(touches[0].batch_shape)
        fixed = []
        for e in touches:
            path = e.poker.path
            if path is None:
                path = e.poker.T_world_ee.unsqueeze(-3).expand(*e.batch_shape, P, 4, 4)
            else:
                idx = torch.linspace(0, path.shape[-3] - 1, P, device=path.device).round().long()
                path = path.index_select(nb, idx)
            fixed.append(
                ContactEvent(
                    replace(e.poker, path=path.contiguous(), series=None), e.tool, None, {}, e.miss
                )
            )
        return stack_events(fixed, dim=nb)

    def _sample_init(
        self,
        k: str,
        event: ContactEvent,
        gen: torch.Generator,
        dtype: torch.dtype,
        n: int | None = None,
    ) -> torch.Tensor:
        n = self.config.n_opp if n is None else n
        return self.init_prior.sample(n, {"event": event, "object": k}, gen).to(dtype)

    def _rejuvenate(
        self,
        ev: ContactEvent,
        event0: ContactEvent,
        xzt: dict[str, torch.Tensor],
        hit_w: dict[str, torch.Tensor],
        nominal: dict[str, torch.Tensor],
        gen: torch.Generator,
    ) -> dict[str, torch.Tensor]:
        """The ``N_opp`` best of the previous particles and ``rejuvenate`` fresh prior draws per
        object, by the summed best single-contact cost over the touches that hit (``hit_w[k]``,
        ``(*B, K)``: the touches whose arm ``k`` detected the contact)."""
        c = self.config
        B = tuple(event0.batch_shape)
        nb, K = len(B), ev.batch_shape[-1]
        out = {}
        for k in OBJECTS:
            fresh = self._sample_init(k, event0, gen, xzt[k].dtype, c.rejuvenate)
            cand = torch.cat((xzt[k], fresh), -2)  # (*B, n + R, 3)
            T = geo.se2_to_matrix(cand) @ nominal[k]
            Tk = T.unsqueeze(nb).expand(*B, K, *T.shape[nb:])
            cost = self.cpf.best_costs(getattr(ev, k), Tk)  # (*B, K, n + R)
            total = (cost * hit_w[k][..., None]).sum(nb)
            best = total.topk(c.n_opp, dim=-1, largest=False, sorted=True).indices
            out[k] = torch.gather(cand, -2, best[..., None].expand(*B, c.n_opp, 3))
        return out

    def _valid(self, k: str, m: Any, xzt: torch.Tensor) -> torch.Tensor:
        nominal = torch.as_tensor(m.object.T_ee_obj_nominal).to(xzt)
        T = geo.se2_to_matrix(xzt) @ nominal
        width = m.gripper_width.to(xzt).reshape(
            *m.batch_shape, *([1] * (xzt.dim() - 1 - len(m.batch_shape)))
        )
        return grasp_valid(m.object, T, width, self.config.grasp_tol)

    def _pose_noise(self, xzt: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        half = torch.tensor(self.config.pose_noise, dtype=xzt.dtype, device=xzt.device)
        noise = torch.rand(xzt.shape, dtype=xzt.dtype, device=xzt.device, generator=gen)
        return xzt + (2 * noise - 1) * half

    def _penetration_points(self, obj: Any, dtype: torch.dtype) -> torch.Tensor:
        pts = torch.as_tensor(obj.surface_points).to(dtype)
        n = self.config.penetration_points
        if n is not None and n < pts.shape[0]:
            idx = torch.linspace(0, pts.shape[0] - 1, n).round().long()
            pts = pts[idx]
        return pts

    def _penetration_set(self, obj: Any, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """``(points (M, 3), areas (M,) in mm^2)`` of the poker for N_PP."""
        c = self.config
        if c.penetration_set == "voxel_band":
            pts, w = obj.voxel_band_samples()
        else:
            pts, w = obj.area_samples(c.penetration_spacing)
        pts, w = pts.to(dtype), w.to(dtype) * 1e6
        n = c.penetration_points
        if n is not None and n < pts.shape[0]:
            idx = torch.linspace(0, pts.shape[0] - 1, n).round().long()
            pts, w = pts[idx], torch.full((n,), float(w.sum()) / n, dtype=dtype)
        return pts, w

    def _penetration_clusters(self, obj: Any, dtype: torch.dtype) -> PointClusters:
        """The poker's N_PP point set, clustered: built once per (object, point-set settings,
        dtype) and kept on the object model (:func:`~scope_torch.point_index.derived_table`)."""
        c = self.config
        key = (
            "penetration_clusters",
            c.penetration_set,
            c.penetration_spacing,
            c.penetration_points,
            dtype,
        )
        return derived_table(obj, key, lambda: point_clusters(*self._penetration_set(obj, dtype)))

    def _pair_losses(
        self,
        event: ContactEvent,
        T_p: torch.Tensor,
        T_t: torch.Tensor,
        bel_p: ContactBelief,
        bel_t: ContactBelief,
        pen_set: PointClusters | None,
    ) -> dict[str, torch.Tensor | None]:
        """Every enabled pair loss (:data:`~scope_torch.losses.PAIR_LOSSES`) for every (poker i,
        tool j) pair, each ``(*B, N_opp, N_opp)``, plus the losses' extras (``"n_pp"``)."""
        c = self.config
        ctx = PairContext(event, T_p, T_t, bel_p, bel_t, c, pen_set)
        out: dict[str, torch.Tensor | None] = {
            name: loss.compute(ctx) for name, loss in PAIR_LOSSES.items() if name in c.losses
        }
        out.update(ctx.extras)
        return out

    def _run(
        self, touches: list[ContactEvent], gen: torch.Generator, init: Any, soft_ok: bool = False
    ) -> ScopeResult:
        t0 = time.perf_counter()
        c = self.config
        self._check_touches(touches, soft_ok)
        event = touches[0]  # the grasp (validity, prior context) is that of every touch
        dtype = event.poker.wrench.dtype
        B = tuple(event.batch_shape)
        nb, K = len(B), len(touches)
        roles = self._touch_roles(touches) if soft_ok else None
        # one touch that both arms detect: the paper's SCOPE, unchanged. Otherwise every
        # per-touch tensor has batch (*B, K): all touches of all pose pairs in one pass, summed
        # over touches.
        multi = (
            K > 1
            or bool(torch.as_tensor(event.miss).any())
            or (roles is not None and not bool(roles["full"].all()))
        )
        ev = self._stack_touches(touches) if multi else event
        if multi:
            miss = torch.as_tensor(ev.miss, device=ev.poker.device).expand(ev.batch_shape)
            if roles is None:  # every hit detected by both arms (checked)
                full = ~miss
                roles = {"full": full, "geo": torch.zeros_like(full), "search": full}
            full_w = roles["full"].to(dtype)
            hit_w = (roles["full"] | roles["geo"]).to(dtype)  # the filter's touches
            search_w = roles["search"].to(dtype)
            geo_only = roles["geo"]
            any_geo = bool(geo_only.any())
            any_miss = bool(miss.any()) and c.eta_miss > 0
        nominal = {
            k: torch.as_tensor(getattr(event, k).object.T_ee_obj_nominal).to(dtype) for k in OBJECTS
        }
        if init is None:
            xzt = {k: self._sample_init(k, event, gen, dtype) for k in OBJECTS}
        else:  # starting particles: given, or the previous result's (memory)
            xzt = {}
            for k in OBJECTS:
                if k not in init:
                    raise ValueError(f"particles needs the key {k!r} (both objects' particles)")
                v = torch.as_tensor(init[k]).to(dtype)
                if tuple(v.shape) != (*B, c.n_opp, 3):
                    raise ValueError(
                        f"particles[{k!r}] must have shape {(*B, c.n_opp, 3)}, got {tuple(v.shape)}"
                    )
                if not bool(torch.isfinite(v).all()):
                    raise ValueError(f"particles[{k!r}] contains NaN or inf")
                xzt[k] = v.clone()
        pen_pts = self._penetration_points(event.poker.object, dtype)  # refinement's
        pen_set = None  # the poker's N_PP point set, clustered once per run
        if any(PAIR_LOSSES[x].needs_points for x in c.losses) or (
            multi and (any_miss or c.eta_approach > 0)
        ):
            pen_set = self._penetration_clusters(event.poker.object, dtype)
        if multi and init is not None and c.rejuvenate > 0 and bool((hit_w > 0).any()):
            # each object's single-contact evidence from the touches its own arm detected
            if any_geo:
                det = self._detection(touches)
                rj_w = {k: (hit_w > 0) & det[k] for k in OBJECTS}
                rj_w = {k: v.to(dtype) for k, v in rj_w.items()}
            else:
                rj_w = {k: hit_w for k in OBJECTS}
            xzt = self._rejuvenate(ev, event, xzt, rj_w, nominal, gen)
        history: list[dict[str, torch.Tensor]] = []
        n = c.n_opp
        for _it in range(c.n_os):
            # 1. pose noise model (moves that break grasp validity are undone)
            for k in OBJECTS:
                moved = self._pose_noise(xzt[k], gen)
                ok = self._valid(k, getattr(event, k), moved)
                xzt[k] = torch.where(ok[..., None], moved, xzt[k])
            T = {k: geo.se2_to_matrix(xzt[k]) @ nominal[k] for k in OBJECTS}
            # every touch sees the same pose hypotheses: (*B, K, n, 4, 4) with several touches
            Tt = {k: T[k].unsqueeze(nb).expand(*B, K, n, 4, 4) for k in OBJECTS} if multi else T
            # 2. CPFGrasp for every pose particle of both objects (and every touch), in
            # lock-step in one call
            bel = self._contacts(ev, Tt, gen)
            # 3. score all N_opp^2 pairs (on every touch, summed)
            L = self._pair_losses(ev, Tt["poker"], Tt["tool"], bel["poker"], bel["tool"], pen_set)
            S = pair_score(L, c)  # (*B, n, n), or (*B, K, n, n) per touch
            if c.eta_q:
                ev_p = _log_evidence(bel["poker"], c)  # (*B, [K,] n)
                ev_t = _log_evidence(bel["tool"], c)
                S = S - c.eta_q * (ev_p[..., :, None] + ev_t[..., None, :])
            if multi:  # misses have no contact to score: only their free space counts
                if any_geo:  # a touch one arm detects: its geometry only (soft_touch "use")
                    pen = PAIR_LOSSES["penetration"]
                    S_geo = (
                        getattr(c, pen.weight) * L["penetration"]
                        if "penetration" in c.losses
                        else torch.zeros_like(S)
                    )
                    S = torch.where(geo_only[..., None, None], S_geo, S)
                S = (S * hit_w[..., None, None]).sum(nb)
                L = {
                    name: None
                    if v is None
                    else (
                        v * (hit_w if name in ("penetration", "n_pp") else full_w)[..., None, None]
                    ).sum(nb)
                    for name, v in L.items()
                }
                if any_miss:
                    L["free_space"] = self._free_space(ev, Tt, miss, pen_set)
                    S = S + c.eta_miss * L["free_space"]
                if c.eta_approach > 0:
                    # a hit's stroke before its stop pose went through free space too
                    P = ev.poker.path.shape[-3]
                    before = torch.arange(P, device=miss.device) < P - 1
                    approach = (~miss)[..., None] & before
                    L["approach_space"] = self._free_space(ev, Tt, approach, pen_set)
                    S = S + c.eta_approach * L["approach_space"]
            if self.prior is not None and c.eta_prior:
                S = S - c.eta_prior * self._log_prior(xzt, event, S)
            ip, jt, keptS = best_pairs(S, n)
            log_w = normalize_log_weights(c.spread * keptS)
            kept = {"poker": ip, "tool": jt}
            hist = {
                f"xzt_{k}": torch.gather(xzt[k], -2, kept[k][..., None].expand(*B, n, 3))
                for k in OBJECTS
            }
            hist["weights"] = log_w.exp()
            hist["score"] = keptS
            for name in (*PAIR_LOSSES, "n_pp", "free_space", "approach_space"):
                if L.get(name) is not None:
                    hist[name] = torch.gather(L[name].reshape(*B, n * n), -1, ip * n + jt)
            refined = None
            # with several touches refinement works on the latest touch (when it hit): its
            # contact, with the pose pairs that all touches chose
            last_bel = {k: _touch_belief(bel[k], K - 1, nb) for k in OBJECTS} if multi else bel
            can_refine = not bool(torch.as_tensor(touches[-1].miss).any()) and (
                not multi or bool(roles["full"][..., -1].all())
            )
            if (
                c.refine is not None
                and can_refine
                and (c.refine.when == "every" or _it == c.n_os - 1)
            ):
                rx, rbel, log_w, rres = refine_kept(
                    touches[-1],
                    {k: hist[f"xzt_{k}"] for k in OBJECTS},
                    {k: _gather_belief(last_bel[k], kept[k]) for k in OBJECTS},
                    log_w,
                    c,
                    pen_pts,
                    final=_it == c.n_os - 1,
                )
                for k in OBJECTS:
                    hist[f"xzt_{k}"] = rx[k]
                hist["weights"] = log_w.exp()
                hist["refine_before"] = rres.score_before  # (*B, top_k)
                hist["refine_after"] = rres.score_after
                hist["refine_improved"] = rres.improved
                hist["refine_s"] = torch.tensor(rres.elapsed_s)  # the refinement's own time
                refined = rbel
            history.append(hist)
            draw = low_variance_resample(log_w, generator=gen)  # (*B, n) into kept pairs
            new = {
                k: torch.gather(hist[f"xzt_{k}"], -2, draw[..., None].expand(*B, n, 3))
                for k in OBJECTS
            }
            last = (kept, log_w, bel, last_bel, T, refined)
            xzt = new
        kept, log_w, bel, last_bel, T, refined = last
        final_xzt = {k: history[-1][f"xzt_{k}"] for k in OBJECTS}
        search_info = None
        posterior = None
        use = None
        if K > 1 and c.search is not None:
            # the trials with enough touches that hit (one hit leaves the poses open)
            use = (search_w > 0).sum(nb) >= c.search.min_hits  # (*B,)
        if use is not None and bool(use.any()):
            t_s = time.perf_counter()
            score = self._objective(ev, event, miss, search_w, nominal, pen_set)
            found, chains = self._search(score, event, nominal, final_xzt, gen)
            search_info = SearchRecord(
                used=use,
                start_score=found.start_score,
                score=found.score,
                xzt={k: final_xzt[k] for k in OBJECTS},
            )
            if chains is not None:
                posterior = PosteriorRecord(
                    used=use,
                    mean=dict(chains.mean),
                    sd=dict(chains.sd),
                    acceptance=chains.acceptance,
                    score=chains.score,
                )
            if chains is None:  # the archive's best pairs, weighted by exp(spread * S)
                kept_xzt, kept_lw = found.xzt, normalize_log_weights(c.search.spread * found.score)
            else:  # posterior samples, equally weighted: the belief the next touch is chosen by
                kept_xzt, kept_lw = chains.xzt, torch.full_like(chains.score, -math.log(n))
            u = use[..., None]
            final_xzt = {k: torch.where(u[..., None], kept_xzt[k], final_xzt[k]) for k in OBJECTS}
            log_w = torch.where(u, kept_lw, log_w)
            T = {k: geo.se2_to_matrix(final_xzt[k]) @ nominal[k] for k in OBJECTS}
            Tt = {k: T[k].unsqueeze(nb).expand(*B, K, n, 4, 4) for k in OBJECTS}
            bel = self._contacts(ev, Tt, gen)
            last_bel = {k: _touch_belief(bel[k], K - 1, nb) for k in OBJECTS}
            ar = torch.arange(n, device=log_w.device).expand(*B, n)
            kept, refined = {"poker": ar, "tool": ar}, None
            draw = low_variance_resample(log_w, generator=gen)
            xzt = {
                k: torch.gather(final_xzt[k], -2, draw[..., None].expand(*B, n, 3)) for k in OBJECTS
            }
            search_info.elapsed_s = time.perf_counter() - t_s
        poses, contacts = {}, {}
        touch_contacts = {} if multi else None
        for k in OBJECTS:
            idx = kept[k]
            poses[k] = PoseBelief(
                xzt=final_xzt[k],
                T_ee_obj=torch.gather(T[k], -3, idx[..., None, None].expand(*B, n, 4, 4)),
                log_weights=log_w,
            )
            contacts[k] = _gather_belief(last_bel[k], idx)
            if multi:
                touch_contacts[k] = _gather_belief(bel[k], idx.unsqueeze(nb).expand(*B, K, n))
            if refined is not None:  # the refined pairs' poses and re-fitted contact beliefs
                poses[k].T_ee_obj = geo.se2_to_matrix(poses[k].xzt) @ nominal[k]
                contacts[k] = refined[k]
        rg = {
            k: float(getattr(getattr(event, k).object, "radius_of_gyration", float("nan")))
            for k in OBJECTS
        }
        return ScopeResult(
            poses=poses,
            contacts=contacts,
            particles=xzt,
            history=history,
            nominal=nominal,
            radius_of_gyration=rg,
            config=c,
            elapsed_s=time.perf_counter() - t0,
            events=list(touches),
            touch_contacts=touch_contacts,
            search=search_info,
            posterior=posterior,
        )

    def _contacts(
        self, ev: ContactEvent, T: dict[str, torch.Tensor], gen: torch.Generator
    ) -> dict[str, ContactBelief]:
        """CPFGrasp for every pose hypothesis ``T[k]`` of both objects (and every touch), in
        lock-step in one call."""
        beliefs = self.cpf.run_many(
            [getattr(ev, k) for k in OBJECTS],
            T_ee_obj=[T[k] for k in OBJECTS],
            generator=gen,
            check=False,
        )
        return dict(zip(OBJECTS, beliefs, strict=True))

    def _log_prior(
        self,
        xzt: dict[str, torch.Tensor],
        event: ContactEvent,
        like: torch.Tensor,
        pairwise: bool = False,
    ) -> torch.Tensor:
        """``log p(H_p) + log p(H_t)`` of the user's prior for every pair, ``(..., Np, Nt)``
        (each floored at -1e4), in ``like``'s dtype; ``pairwise``: pairs ``i``, ``(..., N)``."""
        lp = {
            k: self.prior.log_prob(xzt[k], {"event": event, "object": k})
            .detach()
            .to(like)
            .clamp(min=-1e4)
            for k in OBJECTS
        }
        if pairwise:
            return lp["poker"] + lp["tool"]
        return lp["poker"][..., :, None] + lp["tool"][..., None, :]

    def touch_score(
        self, touches: list[ContactEvent], xzt: dict[str, torch.Tensor]
    ) -> torch.Tensor:
        """The several-touch pose search's objective ``S`` (:mod:`scope_torch.pose_search`) of
        pose pairs on a sequence of touches: pair ``i`` is ``(xzt["poker"][..., i, :],
        xzt["tool"][..., i, :])``, both ``(*B, N, 3)`` in-hand ``(x, z, theta)``; returns ``(*B,
        N)``, lower is better, ``inf`` for an invalid grasp. The sum over the touches the
        search scores as hits of the joint contact loss (``ScopeConfig.search``'s model), plus
        ``eta_miss`` times the misses' free space and the prior term: what the search
        minimises and the chains sample ``exp(spread * S)`` of. E.g. the truth's score against
        the estimate's (``xzt=result.estimate_xzt()`` with a pair axis) says whether the
        objective or the search limits an estimate."""
        c = self.config
        if c.search is None:
            raise ValueError("touch_score needs ScopeConfig.search (the pose search's model)")
        if isinstance(touches, ContactEvent):
            touches = [touches]
        soft_ok = c.soft_touch != "refuse"
        self._check_touches(list(touches), soft_ok)
        touches = list(touches)
        event = touches[0]
        dtype = event.poker.wrench.dtype
        B = tuple(event.batch_shape)
        for k in OBJECTS:
            v = xzt.get(k) if isinstance(xzt, dict) else None
            if not isinstance(v, torch.Tensor) or v.dim() != len(B) + 2 or v.shape[-1] != 3:
                raise ValueError(f"xzt[{k!r}] must be a tensor of shape (*B, N, 3) with B = {B}")
            if tuple(v.shape[: len(B)]) != B or v.dtype != dtype:
                raise ValueError(
                    f"xzt[{k!r}] must have batch {B} and dtype {dtype}, got "
                    f"{tuple(v.shape)} {v.dtype}"
                )
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"xzt[{k!r}] contains NaN or inf")
        if xzt["poker"].shape != xzt["tool"].shape:
            raise ValueError("xzt['poker'] and xzt['tool'] must have the same shape")
        ev = self._stack_touches(touches)
        miss = torch.as_tensor(ev.miss, device=ev.poker.device).expand(ev.batch_shape)
        search = self._touch_roles(touches)["search"] if soft_ok else ~miss
        nominal = {
            k: torch.as_tensor(getattr(event, k).object.T_ee_obj_nominal).to(dtype) for k in OBJECTS
        }
        score = self._objective(ev, event, miss, search.to(dtype), nominal, None)
        with torch.no_grad():
            return score(xzt["poker"], xzt["tool"], pairwise=True)

    def _objective(
        self,
        ev: ContactEvent,
        event0: ContactEvent,
        miss: torch.Tensor,
        hit_w: torch.Tensor,
        nominal: dict[str, torch.Tensor],
        pen_set: PointClusters | None,
    ) -> Callable[..., torch.Tensor]:
        """The pose search's ``score(xp, xt, pairwise=False)``: every pair's summed joint
        contact loss over the touches that hit, the misses' free space, the optional prior
        term, and grasp validity (``inf`` where invalid)."""
        c, s = self.config, self.config.search
        B = tuple(event0.batch_shape)
        nb, K = len(B), ev.batch_shape[-1]
        hit = hit_w > 0
        any_miss = bool((~hit).any()) and c.eta_miss > 0
        if any_miss and pen_set is None:
            pen_set = self._penetration_clusters(event0.poker.object, nominal["poker"].dtype)

        jc = JointContact(
            ev,
            c.mu,
            c.n_f,
            s.gap_sigma,
            s.tangency_sigma,
            (s.force_sigma, s.lever_sigma),
            s.normals,
            dtype=nominal["poker"].dtype,
        )

        def score(xp: torch.Tensor, xt: torch.Tensor, pairwise: bool = False) -> torch.Tensor:
            N = xp.shape[-2]
            T = {
                "poker": geo.se2_to_matrix(xp) @ nominal["poker"],
                "tool": geo.se2_to_matrix(xt) @ nominal["tool"],
            }
            Tk = {k: T[k].unsqueeze(nb).expand(*B, K, N, 4, 4) for k in OBJECTS}
            j = jc(Tk["poker"], Tk["tool"], pairwise=pairwise)["L_J"]
            if s.robust is not None:
                j = s.robust * torch.log1p(j / s.robust)
            zero = torch.zeros((), dtype=j.dtype, device=j.device)
            h = hit[..., None] if pairwise else hit[..., None, None]
            S = torch.where(h, j, zero).sum(nb)
            if any_miss:
                S = S + c.eta_miss * self._free_space(ev, Tk, miss, pen_set, pairwise)
            if self.prior is not None and c.eta_prior:
                S = S - c.eta_prior * self._log_prior(
                    {"poker": xp, "tool": xt}, event0, S, pairwise
                )
            vp = self._valid("poker", event0.poker, xp)
            vt = self._valid("tool", event0.tool, xt)
            ok = vp & vt if pairwise else vp[..., :, None] & vt[..., None, :]
            return torch.where(ok, S, torch.full((), math.inf, dtype=S.dtype, device=S.device))

        return score

    def _search(
        self,
        score: Callable[..., torch.Tensor],
        event0: ContactEvent,
        nominal: dict[str, torch.Tensor],
        start: dict[str, torch.Tensor],
        gen: torch.Generator,
    ) -> Any:
        """The several-touch pose search (:mod:`scope_torch.pose_search`) from the kept pairs
        ``start``, on :meth:`_objective`'s ``score``."""
        c, s = self.config, self.config.search
        dtype = nominal["poker"].dtype
        dev = nominal["poker"].device
        box = {k: torch.tensor(c.init_box[k], dtype=dtype, device=dev) for k in OBJECTS}
        with torch.no_grad():  # a discrete search: no graph (and the fused cone fits)
            found = search_pairs(
                score,
                start,
                lambda k, m: self._sample_init(k, event0, gen, dtype, m),
                box,
                c.n_opp,
                s,
                gen,
            )
            chains = None
            if s.chain_steps > 0:
                chains = sample_chains(
                    lambda xp, xt: score(xp, xt, pairwise=True),
                    found.xzt,
                    found.score,
                    box,
                    c.n_opp,
                    s,
                    gen,
                )
        return found, chains

    def _free_space(
        self,
        ev: ContactEvent,
        T: dict[str, torch.Tensor],
        miss: torch.Tensor,
        pen_set: PointClusters | None,
        pairwise: bool = False,
    ) -> torch.Tensor:
        """Free space of the missed pokes: for every pair, the poker surface area (mm^2) inside
        the tool (SDF < 0) summed over the poses of each missed stroke and over the misses,
        ``(*B, N_opp, N_opp)``. ``ev`` has batch ``(*B, K)``, ``T[k]`` ``(*B, K, n, 4, 4)``;
        ``pairwise``: only the pairs ``(T["poker"][..., i], T["tool"][..., i])``, ``(*B, n)``."""
        path = ev.poker.path  # (*B, K, P, 4, 4) world hand poses along each stroke
        T_wt = ev.tool.T_world_ee[..., None, :, :]
        T_p, T_t = T["poker"], T["tool"]
        nb = path.dim() - 4  # the batch dims before the touch axis
        if miss.dim() == path.dim() - 3:  # per touch: every pose of its stroke
            miss = miss[..., None].expand(path.shape[:-2])
        # only the touches that some trial of the batch masks in: the others add nothing
        used = miss.reshape(-1, *miss.shape[nb:]).any(-1).any(0)  # (K,)
        if not bool(used.any()):
            shape = (*T_p.shape[:nb], T_p.shape[-3], *(() if pairwise else (T_t.shape[-3],)))
            return torch.zeros(shape, dtype=T_p.dtype, device=T_p.device)
        if not bool(used.all()):
            k = used.nonzero()[:, 0]
            path, T_wt, miss = (x.index_select(nb, k) for x in (path, T_wt, miss))
            T_p, T_t = T_p.index_select(nb, k), T_t.index_select(nb, k)
        T_wp = path[..., :, None, :, :] @ T_p[..., None, :, :, :]  # (*B, K, P, n, 4, 4)
        T_wt = T_wt @ T_t  # (*B, K, n, 4, 4)
        if pairwise:  # (*B, K, P, n, 4, 4)
            T_rel = geo.invert(T_wt)[..., None, :, :, :] @ T_wp
        else:  # poker frames in the tool's frame for every stroke pose and pair: (*B,K,P,np,nt,4,4)
            T_rel = geo.invert(T_wt)[..., None, None, :, :, :] @ T_wp[..., :, :, None, :, :]
        mask = (miss[..., None] if pairwise else miss[..., None, None]).expand(T_rel.shape[:-2])
        area, _ = penetration_term(T_rel, pen_set, None, ev.tool.object, 0.0, 0.0, mask)
        d = 2 if pairwise else 3
        return area.sum(-d).sum(-d)  # over the stroke poses, then over the touches


def _log_evidence(b: ContactBelief, c: ScopeConfig) -> torch.Tensor:
    """Profile log-likelihood of a pose hypothesis: ``-QP_min / 2`` with QP_min the best contact
    particle's whitened NNLS residual, i.e. how well pose H can explain its arm's wrench at all
    under the calibrated Gaussian noise (the contact weights alone are normalised per pose)."""
    return -0.5 * b.costs.amin(-1)


def _touch_belief(b: ContactBelief, t: int, dim: int) -> ContactBelief:
    """Touch ``t`` of a belief whose batch has the touch axis at ``dim``."""
    return b.map(lambda x: x.select(dim, t))


def _gather_belief(b: ContactBelief, idx: torch.Tensor) -> ContactBelief:
    """Select pose hypotheses ``idx (*B, k)`` from a belief of batch ``(*B, H)``."""

    def g(t: torch.Tensor) -> torch.Tensor:
        extra = t.dim() - idx.dim()
        ii = idx.reshape(*idx.shape, *([1] * extra)).expand(*idx.shape, *t.shape[idx.dim() :])
        return torch.gather(t, idx.dim() - 1, ii)

    return b.map(g)

"""Pose priors for SCOPE's initial particles: the paper's uniform box and a learned one.

A prior answers two questions about the in-hand pose ``[x, z, theta]_E`` (relative to the
nominal grasp) of one object, given what is known before the estimate starts (the *context*):

* ``sample(n, context, generator) -> (*B, n, 3)``: initial pose particles (grasp-valid);
* ``log_prob(xzt, context) -> (*B, n)``: their log-density (for an optional prior term in the
  pair score, ``ScopeConfig(eta_prior=...)``, and for training).

``context = {"event": ContactEvent (batch *B or single), "object": "poker" | "tool"}``: hand
poses, gripper widths, object identities and measured wrenches are all in the event; the ground
truth, if the event carries one, is never read by a prior.

:class:`UniformBoxPrior` is the paper's box with grasp validity; ``Scope(cfg,
UniformBoxPrior.from_config(cfg))`` reproduces ``Scope(cfg)`` bit for bit (same draws in the
same order). :class:`MDNPrior` is a small mixture density network conditioned on context
features; :func:`train_prior` fits it by maximum likelihood of simulated true poses
(``objective="nll"``) or without ground truth from SCOPE's own smooth losses
(``objective="self_supervised"``: a variational fit of ``exp(-J / T)`` restricted to the box).

What a learned prior can know. The simulator draws true poses uniformly in a box, so the pose
itself carries no pattern a prior could learn except (a) where the simulator's box is narrower
than SCOPE's (the poker's rotation: +-3 deg simulated, +-45 deg searched) and (b) what the
context says about it: the tool wrench's line of action and the other hand's position put the
contact point in the tool's hand frame, and the tool's surface must pass through it. That
leaves a two-parameter family of tool poses (slide and turn about the contact) that no prior
conditioned on one contact can resolve; a prior can only concentrate the particles on it.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from . import geometry as geo
from .grasp import grasp_valid_xzt, pick_valid
from .pose_prior import (
    OBJECTS,
    PosePrior,
    UniformBoxPrior,
    _check_n,
    _check_xzt,
    _default_box,
    _unpack_context,
)

__all__ = [
    "PosePrior",
    "UniformBoxPrior",
    "MDNConfig",
    "MDNPrior",
    "PriorDataset",
    "context_features",
    "true_xzt",
    "train_prior",
    "SelfSupervisedConfig",
    "self_supervised_loss",
    "evaluate_nll",
    "grasp_valid_xzt",
    "pick_valid",
    "save_prior",
    "load_prior",
    "OBJECTIVES",
]

OBJECTIVES = ("nll", "self_supervised")
_CKPT_FORMAT = "scope_torch.prior/1"


def true_xzt(event: Any, k: str) -> torch.Tensor:
    """``(*B, 3)`` the hand-plane part of the true pose of object ``k`` relative to its nominal
    grasp (the simulator's small out-of-plane calibration error is projected out)."""
    if event.truth is None:
        raise ValueError("the event has no ground truth (event.truth is None)")
    T = event.truth.T_ee_obj[k]
    nominal = torch.as_tensor(getattr(event, k).object.T_ee_obj_nominal).to(T)
    return geo.matrix_to_se2(T @ geo.invert(nominal))


# ------------------------------------------------------------------------------ interface
# ------------------------------------------------------------------------------ features
def _object_names() -> tuple[str, ...]:
    try:
        from .objects import known_objects

        return tuple(known_objects())
    except Exception:  # noqa: BLE001 - objects folder missing
        return ("poker", "wrench", "hex_key")


def _other(k: str) -> str:
    return "tool" if k == "poker" else "poker"


def _region_centroid(obj: Any) -> torch.Tensor:
    pts = torch.as_tensor(obj.surface_points).detach().to(torch.float64)
    region = getattr(obj, "contact_region", None)
    if region is not None and bool(torch.as_tensor(region).any()):
        pts = pts[torch.as_tensor(region).bool()]
    return pts.mean(0)


def context_features(event: Any, k: str, object_names: Iterable[str]) -> torch.Tensor:
    """``(*B, F)`` float64 features of what is known about object ``k`` before estimation.

    Role one-hot (2), object identity one-hot (``object_names`` + "other"), gripper width (in
    cm, minus 1), the own wrench in E (force direction 3, log force magnitude 1, moment / |f| in
    0.1 m units 3, the foot of the force's line of action ``f x m / |f|^2`` in 0.1 m 3), the
    other arm's force direction rotated into this E (3), and the other object's nominal contact
    region centre and the other hand's origin in this E (0.1 m, 3 + 3), and that centre
    projected onto the own line of action (0.1 m, 3). Never reads the truth.
    """
    names = tuple(object_names)
    m, o = getattr(event, k), getattr(event, _other(k))
    dt = torch.float64
    B = tuple(event.batch_shape)
    role = torch.zeros(*B, 2, dtype=dt)
    role[..., OBJECTS.index(k)] = 1.0
    ident = torch.zeros(*B, len(names) + 1, dtype=dt)
    name = getattr(m.object, "name", None)
    ident[..., names.index(name) if name in names else len(names)] = 1.0
    width = m.gripper_width.to(dt).reshape(*B, 1) * 100.0 - 1.0
    w = m.wrench.to(dt)
    f, tq = w[..., :3], w[..., 3:]
    fn = f.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    foot = torch.linalg.cross(f, tq, dim=-1) / fn.square()
    T_e = m.T_world_ee.to(dt)
    T_o = o.T_world_ee.to(dt)
    T_rel = geo.invert(T_e) @ T_o  # other hand in this E
    f_other = (T_rel[..., :3, :3] @ o.wrench[..., :3, None].to(dt))[..., 0]
    f_other = f_other / f_other.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    nom = torch.as_tensor(o.object.T_ee_obj_nominal).to(dt)
    c_other = geo.transform_points(T_rel @ nom, _region_centroid(o.object)[None])[..., 0, :]
    d = f / fn
    # the other object's contact region projected onto this arm's line of action: where the
    # contact is in E (up to the other object's own pose error)
    c_line = foot + ((c_other - foot) * d).sum(-1, keepdim=True) * d
    return torch.cat(
        (
            role,
            ident,
            width,
            f / fn,
            fn.log(),
            tq / fn / 0.1,
            foot / 0.1,
            f_other,
            c_other / 0.1,
            T_rel[..., :3, 3] / 0.1,
            c_line / 0.1,
        ),
        -1,
    )


# ------------------------------------------------------------------------------ learned prior
@dataclass
class MDNConfig:
    """Architecture and sampling options of :class:`MDNPrior`.

    Attributes:
        n_components: mixture components per object.
        hidden, layers: MLP width and depth.
        init_box: support of the prior per object (half-widths [x, z, theta]); the network
            works in coordinates scaled by it; samples outside it are rejected.
        object_names: identities with their own one-hot slot (others share one).
        min_std: smallest component standard deviation, in box-scaled units.
        uniform_mix: weight of the uniform box in the sampled (and scored) mixture, a guard
            against a confidently wrong network.
        grasp_tol, oversample, min_acceptance: grasp-validity filtering of the samples.
    """

    n_components: int = 6
    hidden: int = 64
    layers: int = 2
    init_box: dict[str, tuple[float, float, float]] = field(default_factory=_default_box)
    object_names: tuple[str, ...] = field(default_factory=_object_names)
    min_std: float = 0.01
    uniform_mix: float = 0.1
    grasp_tol: float = 0.001
    oversample: int = 8
    min_acceptance: float = 0.005

    def __post_init__(self) -> None:
        for name in ("n_components", "hidden", "layers", "oversample"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"MDNConfig.{name} must be an integer >= 1, got {v!r}")
        if not 0.0 <= self.uniform_mix < 1.0:
            raise ValueError(f"MDNConfig.uniform_mix must be in [0, 1), got {self.uniform_mix}")
        if not self.min_std > 0:
            raise ValueError(f"MDNConfig.min_std must be > 0, got {self.min_std}")
        self.init_box = {k: tuple(float(x) for x in self.init_box[k]) for k in OBJECTS}
        self.object_names = tuple(self.object_names)

    @property
    def n_features(self) -> int:
        return 2 + len(self.object_names) + 1 + 1 + 3 + 1 + 3 + 3 + 3 + 3 + 3 + 3

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, s: str) -> MDNConfig:
        d = json.loads(s)
        d["init_box"] = {k: tuple(v) for k, v in d["init_box"].items()}
        return cls(**d)


class MDNPrior(nn.Module, PosePrior):
    """A mixture density network ``p(xzt | context)``: per object a mixture of
    ``n_components`` axis-aligned Gaussians in box-scaled coordinates, with weights, means and
    standard deviations from an MLP of :func:`context_features` (standardised with the training
    set's statistics), mixed with ``uniform_mix`` of the uniform box; samples are filtered by
    the box and by grasp validity.

    ``MDNPrior(config, seed=0)`` initialises its weights from ``seed`` (without touching the
    global RNG). Parameters are float32 unless moved with ``.to(torch.float64)``.
    """

    def __init__(self, config: MDNConfig | None = None, seed: int | None = 0) -> None:
        nn.Module.__init__(self)
        self.config = config or MDNConfig()
        if not isinstance(self.config, MDNConfig):
            raise TypeError(f"config must be an MDNConfig, got {type(self.config).__name__}")
        c = self.config
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(int(seed))
            dims = [c.n_features] + [c.hidden] * c.layers
            mods: list[nn.Module] = []
            for a, b in zip(dims[:-1], dims[1:], strict=True):
                mods += [nn.Linear(a, b), nn.SiLU()]
            self.trunk = nn.Sequential(*mods)
            K = c.n_components
            self.head = nn.Linear(dims[-1], K * 10)
            with torch.no_grad():  # start wide: components spread over the box
                self.head.weight.mul_(0.1)
                self.head.bias.zero_()
                self.head.bias[K : 4 * K].uniform_(-0.7, 0.7)
                diag = self.head.bias[4 * K : 7 * K]
                diag.fill_(math.log(math.expm1(0.4)))  # softplus^-1(0.4)
        self.register_buffer("feat_mean", torch.zeros(c.n_features))
        self.register_buffer("feat_std", torch.ones(c.n_features))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    # -- network -----------------------------------------------------------------------------
    @property
    def _pdtype(self) -> torch.dtype:
        return self.head.weight.dtype

    @property
    def _pdevice(self) -> torch.device:
        return self.head.weight.device

    def fit_normaliser(self, features: torch.Tensor) -> None:
        """Set the feature standardisation from ``features (N, F)`` (training set)."""
        f = features.to(dtype=self.feat_mean.dtype, device=self.feat_mean.device)
        self.feat_mean.copy_(f.mean(0))
        self.feat_std.copy_(f.std(0).clamp(min=1e-3) if f.shape[0] > 1 else torch.ones_like(f[0]))
        self.fitted.fill_(True)

    def mixture(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``features (..., F)`` -> ``(log_pi (..., K), mu (..., K, 3), L (..., K, 3, 3))`` in
        box-scaled coordinates; ``L`` is the lower-triangular Cholesky factor of each
        component's covariance (diagonal >= ``min_std``)."""
        c = self.config
        if features.shape[-1] != c.n_features:
            raise ValueError(f"features must be (..., {c.n_features}), got {tuple(features.shape)}")
        x = (
            features.to(device=self._pdevice, dtype=self._pdtype) - self.feat_mean.to(self._pdtype)
        ) / (self.feat_std.to(self._pdtype))
        h = self.head(self.trunk(x))
        K = c.n_components
        log_pi = torch.log_softmax(h[..., :K], -1)
        mu = h[..., K : 4 * K].reshape(*h.shape[:-1], K, 3)
        diag = nn.functional.softplus(h[..., 4 * K : 7 * K].reshape(*h.shape[:-1], K, 3))
        off = h[..., 7 * K :].reshape(*h.shape[:-1], K, 3)
        z = torch.zeros_like(off[..., 0])
        L = torch.stack(
            (
                torch.stack((diag[..., 0] + c.min_std, z, z), -1),
                torch.stack((off[..., 0], diag[..., 1] + c.min_std, z), -1),
                torch.stack((off[..., 1], off[..., 2], diag[..., 2] + c.min_std), -1),
            ),
            -2,
        )
        return log_pi, mu, L

    def _half(self, k: str, like: torch.Tensor) -> torch.Tensor:
        return torch.tensor(self.config.init_box[k], dtype=like.dtype, device=like.device)

    def log_prob_features(self, xzt: torch.Tensor, features: torch.Tensor, k: str) -> torch.Tensor:
        """``log p(xzt (..., n, 3) | features (..., F))`` for object ``k``: ``(..., n)``,
        differentiable w.r.t. the network and ``xzt``."""
        log_pi, mu, L = self.mixture(features)
        half = self._half(k, mu)
        u = xzt.to(mu) / half  # (..., n, 3)
        eye = torch.eye(3, dtype=L.dtype, device=L.device).expand_as(L)
        Linv = torch.linalg.solve_triangular(L, eye, upper=False)  # (..., K, 3, 3)
        d = u[..., :, None, :] - mu[..., None, :, :]  # (..., n, K, 3)
        z = (Linv[..., None, :, :, :] @ d[..., None])[..., 0]
        logdet = torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)  # (..., K)
        comp = -0.5 * z.square().sum(-1) - logdet[..., None, :] - 1.5 * math.log(2 * math.pi)
        lp = torch.logsumexp(log_pi[..., None, :] + comp, -1) - half.log().sum()
        eps = self.config.uniform_mix
        if eps > 0:
            inside = (u.abs() <= 1).all(-1)
            lu = torch.where(inside, -torch.log(2 * half).sum(), torch.full_like(lp, -math.inf))
            lp = torch.logaddexp(lp + math.log1p(-eps), lu + math.log(eps))
        return lp

    # -- PosePrior ---------------------------------------------------------------------------
    def sample(self, n: int, context: dict[str, Any], generator: torch.Generator) -> torch.Tensor:
        event, k = _unpack_context(context)
        n = _check_n(n)
        m = getattr(event, k)
        dtype = m.wrench.dtype
        B = tuple(event.batch_shape)
        c = self.config
        M = n * c.oversample
        with torch.no_grad():
            feats = context_features(event, k, c.object_names)
            log_pi, mu, L = self.mixture(feats)
            log_pi, mu, L = (t.to(dtype=dtype, device="cpu") for t in (log_pi, mu, L))
            K = c.n_components
            comp = torch.multinomial(
                log_pi.exp().reshape(-1, K), M, replacement=True, generator=generator
            ).reshape(*B, M)
            eps = torch.randn(*B, M, 3, dtype=dtype, generator=generator)
            g = comp[..., None].expand(*B, M, 3)
            u = torch.gather(mu[..., None, :, :].expand(*B, M, K, 3), -2, g[..., None, :])[
                ..., 0, :
            ]
            gL = comp[..., None, None, None].expand(*B, M, 1, 3, 3)
            Ls = torch.gather(L[..., None, :, :, :].expand(*B, M, K, 3, 3), -3, gL)[..., 0, :, :]
            u = u + (Ls @ eps[..., None])[..., 0]
            if c.uniform_mix > 0:
                pick_u = torch.rand(*B, M, dtype=dtype, generator=generator) < c.uniform_mix
                box = 2 * torch.rand(*B, M, 3, dtype=dtype, generator=generator) - 1
                u = torch.where(pick_u[..., None], box, u)
            half = torch.tensor(c.init_box[k], dtype=dtype)
            cand = u * half
            valid = (u.abs() <= 1).all(-1) & grasp_valid_xzt(m, cand, c.grasp_tol)
            return pick_valid(cand, valid, n, generator, k, c.min_acceptance, c.grasp_tol)

    def log_prob(self, xzt: torch.Tensor, context: dict[str, Any]) -> torch.Tensor:
        event, k = _unpack_context(context)
        xzt = _check_xzt(xzt, tuple(event.batch_shape))
        feats = context_features(event, k, self.config.object_names)
        return self.log_prob_features(xzt, feats, k).to(xzt.dtype)

    def rsample_components(
        self, features: torch.Tensor, k: str, m: int, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised draws per component: ``(xzt (..., K, m, 3), log_pi (..., K))``."""
        log_pi, mu, L = self.mixture(features)
        eps = torch.randn(*mu.shape[:-1], m, 3, generator=generator, dtype=mu.dtype)
        eps = eps.to(mu.device)
        u = mu[..., None, :] + (L[..., None, :, :] @ eps[..., None])[..., 0]
        return u * self._half(k, u), log_pi


# ------------------------------------------------------------------------------ data
class PriorDataset:
    """Contact events with truth (simulated: the prior learns from true poses) and their
    per-object features and targets.

    ``PriorDataset.from_events(sim.sample_dual_arm_events(n, seed), path=...)`` (event i uses
    the random stream ``(seed, i)``, so different seeds are disjoint sets) writes them with
    :func:`scope_torch.io.save_events` and reads them back with ``load_events``
    (``PriorDataset.load(path)`` does the latter alone). Hold out by seed: train on one seed,
    validate and evaluate on others (``streams`` records what a dataset holds).
    """

    def __init__(self, events: Any, streams: list[tuple[int, int]] | None = None) -> None:
        from .events import ContactEvent

        if not isinstance(events, ContactEvent) or len(events.batch_shape) != 1:
            raise TypeError("PriorDataset needs a batched ContactEvent (one batch dimension)")
        self.events = events
        self.streams = [tuple(s) for s in (streams or [])]
        self._features: dict[tuple[str, tuple[str, ...]], torch.Tensor] = {}

    @classmethod
    def from_events(cls, events: Any, path: str | Path | None = None) -> PriorDataset:
        """The dataset of ``events`` (a batched ContactEvent, one batch dimension); with
        ``path`` they are written there (:func:`scope_torch.io.save_events`) and read back,
        their objects kept. ``streams`` is ``[(seed, n)]`` when ``events.info`` names the
        sampler's ``seed``, else empty.

        Raises TypeError (before writing anything) unless ``events`` is a batched ContactEvent.
        """
        from .events import ContactEvent
        from .io.npz import load_events, save_events

        if not isinstance(events, ContactEvent) or len(events.batch_shape) != 1:
            raise TypeError("PriorDataset needs a batched ContactEvent (one batch dimension)")
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            save_events(path, events)
            events = load_events(
                path, objects={"poker": events.poker.object, "tool": events.tool.object}
            )
        seed = events.info.get("seed")
        streams = [(int(seed), int(events.batch_shape[0]))] if seed is not None else []
        return cls(events, streams)

    @classmethod
    def load(cls, path: str | Path) -> PriorDataset:
        from .io.npz import load_events

        ev = load_events(path)
        seed = ev.info.get("seed")
        streams = [(int(seed), int(ev.batch_shape[0]))] if seed is not None else []
        return cls(ev, streams)

    def save(self, path: str | Path) -> None:
        from .io.npz import save_events

        save_events(path, self.events)

    def __len__(self) -> int:
        return int(self.events.batch_shape[0])

    @property
    def has_truth(self) -> bool:
        return self.events.truth is not None

    def features(self, k: str, object_names: Iterable[str]) -> torch.Tensor:
        key = (k, tuple(object_names))
        if key not in self._features:
            self._features[key] = context_features(self.events, k, key[1])
        return self._features[key]

    def targets(self, k: str) -> torch.Tensor:
        return true_xzt(self.events, k)


# ------------------------------------------------------------------------------ training
def _nll_loss(model: MDNPrior, data: PriorDataset, idx: torch.Tensor) -> torch.Tensor:
    loss = 0.0
    for k in OBJECTS:
        f = data.features(k, model.config.object_names)[idx]
        y = data.targets(k)[idx]
        lp = model.log_prob_features(y[:, None, :], f, k)[:, 0]
        loss = loss - lp.mean()
    return loss


@dataclass
class SelfSupervisedConfig:
    """Options of ``objective="self_supervised"``.

    The prior ``q`` is fitted to the Gibbs density ``exp(-J / temperature)`` of the smooth
    pair objective ``J`` of :mod:`scope_torch.refine` (penetration, contact consistency, force
    alignment, CPF evidence, grasp penalty) by minimising ``KL(q || p*)``: ``E_q[J] /
    temperature + E_q[log q]`` plus a penalty on samples outside the box. Contact particles are
    ``n_contacts`` fixed, evenly spaced surface samples per object (each object's contact region);
    the expectation is exact over the mixture components of both objects (``K^2`` pairs) and
    reparameterised within each (``samples`` draws).
    """

    temperature: float = 0.1
    samples: int = 1
    n_contacts: int = 32
    penetration_points: int = 128
    box_weight: float = 10.0
    refine: Any = None  # a RefineConfig for the objective's terms and weights (default: all terms)


def _ss_contacts(event: Any, n: int) -> dict[str, torch.Tensor]:
    idx = {}
    for k in OBJECTS:
        obj = getattr(event, k).object
        region = getattr(obj, "contact_region", None)
        pool = (
            torch.nonzero(torch.as_tensor(region).bool())[:, 0]
            if region is not None and bool(torch.as_tensor(region).any())
            else torch.arange(torch.as_tensor(obj.surface_points).shape[0])
        )
        sel = torch.linspace(0, len(pool) - 1, min(n, len(pool))).round().long()
        idx[k] = pool[sel]
    return idx


def _self_supervised_loss(
    model: MDNPrior,
    data: PriorDataset,
    idx: torch.Tensor,
    gen: torch.Generator,
    ss: SelfSupervisedConfig,
    scope_config: Any,
    events: Any,
) -> torch.Tensor:
    from .refine import PairContacts, RefineConfig, pair_objective

    rc = ss.refine or RefineConfig(terms=("penetration", "contact", "force", "cpf"))
    ev = events[idx]
    b = len(idx)
    K, m = model.config.n_components, ss.samples
    draws, log_pi = {}, {}
    for k in OBJECTS:
        f = data.features(k, model.config.object_names)[idx]
        x, lpi = model.rsample_components(f, k, m, gen)  # (b, K, m, 3), (b, K)
        # the geometry (SDFs, NNLS) runs where the events are; the network where it lives
        draws[k] = x.to(dtype=ev.poker.wrench.dtype, device=ev.poker.wrench.device)
        log_pi[k] = lpi.to(ev.poker.wrench.device)
    # all (poker component a, tool component c, sample s) pairs: (b, K*K*m)
    xp = draws["poker"][:, :, None].expand(b, K, K, m, 3).reshape(b, K * K * m, 3)
    xt = draws["tool"][:, None, :].expand(b, K, K, m, 3).reshape(b, K * K * m, 3)
    w = (log_pi["poker"][:, :, None] + log_pi["tool"][:, None, :]).exp()  # (b, K, K)
    w = (w[..., None] / m).expand(b, K, K, m).reshape(b, K * K * m)
    cidx = _ss_contacts(ev, ss.n_contacts)
    contacts = PairContacts.from_indices(
        ev, {k: cidx[k].expand(b, K * K * m, -1) for k in OBJECTS}, dtype=xp.dtype
    )
    pts = torch.as_tensor(ev.poker.object.surface_points)
    pts = pts[
        torch.linspace(0, pts.shape[0] - 1, min(ss.penetration_points, pts.shape[0])).round().long()
    ]
    # keep the poses inside the region the SDFs and the grasp penalty are meaningful in
    box_pen = 0.0
    safe = {}
    for k, x in (("poker", xp), ("tool", xt)):
        half = torch.tensor(model.config.init_box[k], dtype=x.dtype)
        u = x / half
        box_pen = box_pen + (u.abs() - 1).clamp(min=0).square().sum(-1)
        safe[k] = torch.maximum(torch.minimum(x, 2 * half), -2 * half)
    J, _ = pair_objective(ev, safe, contacts, scope_config, rc, pts)
    energy = (w.to(J) * (J / ss.temperature + ss.box_weight * box_pen)).sum(-1)
    ent = 0.0
    for k in OBJECTS:
        f = data.features(k, model.config.object_names)[idx]
        x = draws[k].reshape(b, K * m, 3).to(device=model._pdevice, dtype=model._pdtype)
        lq = model.log_prob_features(x, f, k).reshape(b, K, m).to(log_pi[k])
        ent = ent + (log_pi[k].exp() * lq.mean(-1)).sum(-1)
    return (energy + ent.to(energy)).mean()


def self_supervised_loss(
    model: MDNPrior,
    dataset: PriorDataset,
    idx: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    config: SelfSupervisedConfig | None = None,
    scope_config: Any = None,
) -> torch.Tensor:
    """The self-supervised objective (see :class:`SelfSupervisedConfig`) on events ``idx``
    (default: all) of ``dataset``; needs no ground truth. Differentiable w.r.t. the model."""
    from .scope import ScopeConfig

    idx = torch.arange(len(dataset)) if idx is None else torch.as_tensor(idx)
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    return _self_supervised_loss(
        model,
        dataset,
        idx,
        gen,
        config or SelfSupervisedConfig(),
        scope_config or ScopeConfig(),
        dataset.events,
    )


def train_prior(
    model: MDNPrior,
    dataset: PriorDataset,
    epochs: int = 100,
    lr: float = 3e-3,
    batch_size: int = 64,
    seed: int = 0,
    device: str | torch.device = "cpu",
    callbacks: Iterable[Callable[[dict[str, Any]], Any]] = (),
    checkpoint_path: str | Path | None = None,
    objective: str = "nll",
    val_dataset: PriorDataset | None = None,
    weight_decay: float = 1e-4,
    self_supervised: SelfSupervisedConfig | None = None,
    scope_config: Any = None,
    keep_best: bool = True,
) -> dict[str, Any]:
    """Fit ``model`` on ``dataset`` with Adam; returns the loss history.

    Args:
        objective: "nll" (negative log-likelihood of the true poses of both objects; needs the
            dataset's truth) or "self_supervised" (no truth: see :class:`SelfSupervisedConfig`).
        seed: seeds the batch order and the objective's draws (a private torch.Generator).
        device: where the network trains ("cpu", "cuda", ...); the model ends up there (the
            self-supervised objective's geometry runs on the dataset events' device).
        callbacks: callables receiving ``{"kind": "step", "step", "epoch", "loss"}`` after every
            optimiser step and ``{"kind": "epoch", "step", "epoch", "loss", "val_loss"}`` after
            every epoch (``val_loss``: the validation NLL, or None without a val set with truth).
        checkpoint_path: if given, :func:`save_prior` after every epoch (and of the kept model
            at the end).
        val_dataset: a held-out PriorDataset with truth: its NLL is tracked every epoch, and
            with ``keep_best`` the model ends with the weights of its best validation epoch
            (early stopping).
    Returns:
        ``{"train_loss": [per epoch], "val_loss": [...], "step_loss": [...], "steps", "epochs",
        "objective", "best_epoch", "elapsed_s"}``.
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r}; choose one of {OBJECTIVES}")
    if not isinstance(model, MDNPrior):
        raise TypeError(f"model must be an MDNPrior, got {type(model).__name__}")
    if not isinstance(dataset, PriorDataset):
        raise TypeError(f"dataset must be a PriorDataset, got {type(dataset).__name__}")
    for name, v in (("epochs", epochs), ("batch_size", batch_size)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    if not (math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be a finite number > 0, got {lr!r}")
    if objective == "nll" and not dataset.has_truth:
        raise ValueError("objective='nll' needs a dataset with ground truth")
    callbacks = list(callbacks)
    for cb in callbacks:
        if not callable(cb):
            raise TypeError(f"callbacks must be callables, got {type(cb).__name__}")
    device = torch.device(device)
    model.to(device)
    if not bool(model.fitted):
        model.fit_normaliser(
            torch.cat([dataset.features(k, model.config.object_names) for k in OBJECTS])
        )
    gen = torch.Generator().manual_seed(int(seed))
    opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)
    ss = self_supervised or SelfSupervisedConfig()
    if objective == "self_supervised":
        from .scope import ScopeConfig

        scope_config = scope_config or ScopeConfig()
    events = dataset.events
    n = len(dataset)
    hist: dict[str, Any] = {
        "train_loss": [],
        "val_loss": [],
        "step_loss": [],
        "objective": objective,
    }
    t0 = time.perf_counter()
    step = 0
    best = (math.inf, None, -1)
    for epoch in range(epochs):
        model.train()
        perm = torch.randperm(n, generator=gen)
        tot, cnt = 0.0, 0
        for s in range(0, n, batch_size):
            idx = perm[s : s + batch_size]
            if objective == "nll":
                loss = _nll_loss(model, dataset, idx)
            else:
                loss = _self_supervised_loss(model, dataset, idx, gen, ss, scope_config, events)
            if not bool(torch.isfinite(loss)):
                raise FloatingPointError(f"training loss is {float(loss)} at step {step}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            lv = float(loss.detach())
            hist["step_loss"].append(lv)
            tot += lv * len(idx)
            cnt += len(idx)
            for cb in callbacks:
                cb({"kind": "step", "step": step, "epoch": epoch, "loss": lv})
            step += 1
        train_loss = tot / cnt
        val = None
        if val_dataset is not None and val_dataset.has_truth:
            val = evaluate_nll(model, val_dataset)
        hist["train_loss"].append(train_loss)
        hist["val_loss"].append(val)
        if keep_best and val is not None and val < best[0]:
            best = (val, {k: v.detach().clone() for k, v in model.state_dict().items()}, epoch)
        for cb in callbacks:
            cb({"kind": "epoch", "step": step, "epoch": epoch, "loss": train_loss, "val_loss": val})
        if checkpoint_path is not None:
            save_prior(
                model,
                checkpoint_path,
                extra={"epoch": epoch, "objective": objective, "streams": dataset.streams},
            )
    if keep_best and best[1] is not None:
        model.load_state_dict(best[1])
        if checkpoint_path is not None:
            save_prior(
                model,
                checkpoint_path,
                extra={"epoch": best[2], "objective": objective, "streams": dataset.streams},
            )
    hist["best_epoch"] = best[2] if best[1] is not None else epochs - 1
    hist["steps"] = step
    hist["epochs"] = epochs
    hist["elapsed_s"] = time.perf_counter() - t0
    return hist


def evaluate_nll(model: MDNPrior, dataset: PriorDataset) -> float:
    """Mean over events of the NLL of both objects' true poses (nats)."""
    with torch.no_grad():
        was = model.training
        model.eval()
        v = float(_nll_loss(model, dataset, torch.arange(len(dataset))))
        model.train(was)
    return v


def save_prior(model: MDNPrior, path: str | Path, extra: dict[str, Any] | None = None) -> None:
    """Write ``{"format", "config" (JSON), "state_dict", "extra" (JSON)}`` with torch.save."""
    if not isinstance(model, MDNPrior):
        raise TypeError(f"save_prior needs an MDNPrior, got {type(model).__name__}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    torch.save(
        {
            "format": _CKPT_FORMAT,
            "config": model.config.to_json(),
            "state_dict": state,
            "extra": json.dumps(extra or {}, default=str),
        },
        path,
    )


def load_prior(path: str | Path, device: str | torch.device = "cpu") -> MDNPrior:
    """Read a checkpoint written by :func:`save_prior` (``prior.extra`` holds its extras)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"prior checkpoint not found: {path}")
    ck = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ck, dict) or ck.get("format") != _CKPT_FORMAT:
        raise ValueError(f"{path} is not a scope_torch prior checkpoint ({_CKPT_FORMAT})")
    model = MDNPrior(MDNConfig.from_json(ck["config"]), seed=None)
    dtype = next(iter(v for k, v in ck["state_dict"].items() if k.endswith("weight"))).dtype
    model.to(dtype)
    model.load_state_dict(ck["state_dict"])
    model.extra = json.loads(ck.get("extra") or "{}")
    model.eval()
    return model.to(device)

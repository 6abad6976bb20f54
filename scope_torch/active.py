"""Choosing the next touch: the expected information of each candidate poke about the poses.

SCOPE's belief after some touches is a weighted set of pose pairs ``theta_i = (H_poker,
H_tool)_i`` with weights ``w_i`` (:attr:`ScopeResult.poses`). A candidate poke ``c`` (a
commanded stroke of the poking hand, see :class:`scope_torch.sim.TouchRig`) would produce under
pair ``i`` an outcome that the geometry predicts exactly, up to sensor noise
(:func:`scope_torch.stroke.stroke_contact`, batched over candidates x pairs):

* ``h_ci``: hit or miss (the poker meets the tool along the stroke or not);
* for a hit, the unit-force wrench pair ``mu_ci`` (12,): the force direction of the push
  (the approach projected into the friction cone of the contact normal,
  :func:`~scope_torch.stroke.push_direction`) and its moments, felt by the tool arm at its
  hand and, opposite, by the poking arm at its hand, each in its own E frame. Units of force
  per newton: the estimator's fit is scale-free in the force magnitude (the NNLS weights are
  free), so only the wrench's shape carries pose information; the noise is the calibrated
  ``Sigma_m`` of the latest touch scaled by ``1 / F_nom^2`` (``F_nom`` the expected push).

The criterion ("info_gain") is the mutual information between the outcome and the pose pair
under the current belief, with the measured wrench ``y = mu_ci + e``, ``e ~ N(0, R)``:

    I_c = H_b(p_c) + p_c * I_c^hit,   p_c = sum_i w_i h_ci,
    I_c^hit = H(y) - H(y | i) = -E[log sum_j v_j N(y; mu_cj, R)] - 0.5 log det(2 pi e R)

with ``v`` the weights renormalised over the pairs that hit (a miss carries no wrench, so its
only information is the hit/miss split, the binary entropy ``H_b``). The Gaussian-mixture
entropy has no closed form; it is estimated by Monte Carlo with ``n_samples`` draws per pair
(common random numbers from ``seed``: the same seed, the same ranking). ``"info_gain_gauss"``
replaces ``I_c^hit`` by the Gaussian approximation ``0.5 log det(I + R^-1 Sigma_c)`` of the
predicted wrench spread ``Sigma_c`` (weighted covariance of ``mu_ci``): the same for a narrow
belief, an overestimate when the pairs form separated modes (then the mixture's entropy is below
the moment-matched Gaussian's). ``"random"`` is the baseline. Selection is greedy: one touch at
a time (information gain is adaptively submodular, so greedy is near-optimal).

Nothing here reads an event's truth or info; the candidates are commanded motions the robot
knows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from . import geometry as geo
from .point_index import derived_table

__all__ = [
    "POLICIES",
    "CandidateSet",
    "TouchPrediction",
    "predict_touches",
    "select_touch",
    "touch_scores",
]

POLICIES = ("info_gain", "info_gain_gauss", "info_gain_hit", "random")


@dataclass
class TouchPrediction:
    """Predicted outcomes of K candidates under the belief's n pose pairs (trial batch
    ``(...)``, none for one trial).

    hit ``(..., K, n)`` bool; wrench ``(..., K, n, 12)`` unit-force ``[tool E wrench; poker E
    wrench]`` (zero for a miss); weights ``(..., n)`` the pairs' normalised weights.
    """

    hit: torch.Tensor
    wrench: torch.Tensor
    weights: torch.Tensor


@dataclass
class CandidateSet:
    """Candidate pokes as tensors, for one trial or stacked over trials ``(*B)``.

    T_world_ee_path ``(*B, K, P, 4, 4)`` the commanded poking-hand poses of each stroke (world);
    T_world_ee_tool ``(*B, 4, 4)`` the holding hand's pose (or ``(*B, K, 4, 4)``, one per
    candidate); direction_ee ``(*B, K, 3)`` the approach in the holding hand's E frame. A
    :class:`scope_torch.sim.TouchRig`'s ``candidates`` have these fields;
    :meth:`stack` puts several trials' candidates (same K and P) into one batch.
    """

    T_world_ee_path: torch.Tensor
    T_world_ee_tool: torch.Tensor
    direction_ee: torch.Tensor

    @classmethod
    def stack(cls, candidates: list[Any]) -> CandidateSet:
        if not candidates:
            raise ValueError("CandidateSet.stack needs at least one candidate set")
        try:
            return cls(
                *(
                    torch.stack([getattr(c, f) for c in candidates])
                    for f in ("T_world_ee_path", "T_world_ee_tool", "direction_ee")
                )
            )
        except RuntimeError as e:
            raise ValueError(
                f"CandidateSet.stack: the trials' candidate sets differ in shape ({e})"
            ) from None


def _candidate_tensors(
    candidates: Any, batch: tuple[int, ...]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(path (*B, K, P, 4, 4), T_world_ee_tool (*B, K, 4, 4), direction_world (*B, K, 3))``."""
    try:
        path = candidates.T_world_ee_path
        T_wt = candidates.T_world_ee_tool
        d_e = candidates.direction_ee
    except AttributeError as e:
        raise TypeError(
            "candidates must provide T_world_ee_path (*B, K, P, 4, 4), T_world_ee_tool "
            f"(*B, [K,] 4, 4) and direction_ee (*B, K, 3) (a TouchRig's candidates): {e}"
        ) from None
    nb = len(batch)
    if (
        path.dim() != nb + 4
        or tuple(path.shape[:nb]) != batch
        or path.shape[-2:] != (4, 4)
        or path.shape[-3] < 2
    ):
        raise ValueError(
            f"candidates.T_world_ee_path must have shape (*B, K, P >= 2, 4, 4) with B = {batch} "
            f"(the result's trial batch), got {tuple(path.shape)}"
        )
    K = path.shape[nb]
    if K < 1:
        raise ValueError("candidates holds no candidate (K < 1)")
    if tuple(T_wt.shape) == (*batch, 4, 4):
        T_wt = T_wt[..., None, :, :].expand(*batch, K, 4, 4)
    if tuple(T_wt.shape) != (*batch, K, 4, 4) or tuple(d_e.shape) != (*batch, K, 3):
        raise ValueError(
            f"candidates: T_world_ee_tool must be {(*batch, 4, 4)} or {(*batch, K, 4, 4)} and "
            f"direction_ee {(*batch, K, 3)}, got {tuple(T_wt.shape)} and {tuple(d_e.shape)}"
        )
    d_w = (T_wt[..., :3, :3].to(d_e) @ d_e[..., None])[..., 0]
    return path, T_wt, d_w


def _batch(result: Any) -> tuple[int, ...]:
    if not getattr(result, "events", None):
        raise ValueError("select_touch needs a result that has seen at least one touch")
    return tuple(result.events[-1].batch_shape)


#: scores (nats) within this of the best candidate's are ties for :func:`select_touch`
TIE_NATS = 1e-6


def predict_touches(
    result: Any,
    candidates: Any,
    mu: float | None = None,
    poker_points: int | None = 150,
    tool_points: int | None = 300,
    substeps: int = 2,
    n_bisect: int = 6,
    dtype: torch.dtype = torch.float32,
) -> TouchPrediction:
    """What each candidate would do under each kept pose pair of ``result`` (one batched
    :func:`~scope_torch.stroke.stroke_contact` over trials x candidates x pairs).

    ``mu``: friction of the predicted push (default: the estimator's ``result.config.mu``).
    ``poker_points``, ``tool_points``: surface samples of each object tested along the strokes
    (evenly spread subsets; None: all). ``substeps``, ``n_bisect``: the stroke search (see
    stroke_contact). The stroke geometry runs in ``dtype`` (float32 by default: the SDF grids
    are float32), the wrenches in the result's dtype. How the defaults compare with the full
    search, in outcome and time: docs/multitouch.md, "The next touch: expected information".
    """
    from .stroke import push_direction, stroke_contact

    batch = _batch(result)
    event = result.events[-1]
    path, T_wt, d_w = _candidate_tensors(candidates, batch)
    dt = result.poses["tool"].xzt.dtype
    poker, tool = event.poker.object, event.tool.object
    T_po = result.poses["poker"].T_ee_obj  # (*B, n, 4, 4): pair i's poker pose
    T_to = result.poses["tool"].T_ee_obj
    w = result.poses["tool"].weights.to(dt)  # (*B, n) pair weights (shared by both objects)
    sc = stroke_contact(
        poker,
        tool,
        path[..., :, None, :, :, :].to(dtype),  # (*B, K, 1, P, 4, 4)
        T_po[..., None, :, :, :].to(dtype),  # (*B, 1, n, 4, 4)
        T_wt[..., :, None, :, :].to(dtype),  # (*B, K, 1, 4, 4)
        T_to[..., None, :, :, :].to(dtype),
        substeps=substeps,
        n_bisect=n_bisect,
        poker_points=_subset(poker.surface_points, poker_points, dtype),
        tool_points=_subset(tool.surface_points, tool_points, dtype),
        indexed_detail=True,
        reverse_margin=_reverse_margin(poker, tool, poker_points),
    )
    path, T_wt, d_w = path.to(dt), T_wt.to(dt), d_w.to(dt)
    sc.contact_point, sc.normal = sc.contact_point.to(dt), sc.normal.to(dt)
    sc.T_world_ee_stop = sc.T_world_ee_stop.to(dt)
    mu = float(result.config.mu if mu is None else mu)
    f_dir = push_direction(d_w[..., :, None, :].expand_as(sc.normal), sc.normal, mu)
    c_w = sc.contact_point  # (*B, K, n, 3), f_dir: the force on the tool
    # the tool arm feels +f at c, the poking arm -f at c, each in its E about E's origin: the
    # force at a frame at c with the world's axes, carried into each hand's E
    eye = torch.eye(3, dtype=dt, device=c_w.device)
    T_w_c = geo.make_transform(eye.expand(*c_w.shape[:-1], 3, 3), c_w)
    zero = torch.zeros_like(f_dir)
    T_tool = T_wt[..., :, None, :, :]
    w_tool = geo.transform_wrench(geo.invert(T_tool) @ T_w_c, torch.cat((f_dir, zero), -1))
    w_poker = geo.transform_wrench(
        geo.invert(sc.T_world_ee_stop) @ T_w_c, torch.cat((-f_dir, zero), -1)
    )
    wr = torch.cat((w_tool, w_poker), -1) * sc.hit[..., None].to(dt)
    return TouchPrediction(sc.hit, wr, w / w.sum(-1, keepdim=True))


def _reverse_margin(poker: Any, tool: Any, n: int | None) -> float:
    """A forward gap (m) above which the stroke search may skip the reverse test (see
    :func:`~scope_torch.stroke.stroke_contact`): the tested poker samples' coverage radius
    of the poker's surface (the farthest of its dense samples from the subset, plus the dense
    samples' own largest spacing) plus both SDFs' error bounds. Cached on the poker model."""

    def build() -> float:
        from scipy.spatial import cKDTree

        # nearest-neighbour queries (a k-d tree): no (N, N) distance matrix for a dense mesh
        full = torch.as_tensor(poker.surface_points).detach().to(torch.float64).cpu().numpy()
        sub = _subset(torch.from_numpy(full), n, torch.float64).numpy()
        spacing = cKDTree(full).query(full, k=2)[0][:, 1].max()  # nearest other sample
        return float(cKDTree(sub).query(full)[0].max()) + float(spacing)

    h = derived_table(poker, ("reverse_margin", n), build)
    return h + float(poker.sdf_error_bound) + float(tool.sdf_error_bound)


def _subset(points: torch.Tensor, n: int | None, dtype: torch.dtype) -> torch.Tensor:
    if n is not None and n < points.shape[0]:
        points = points[torch.linspace(0, points.shape[0] - 1, n).round().long()]
    return points.to(dtype)


def _noise(result: Any, force: float) -> torch.Tensor:
    """``R (..., 12, 12)``: the latest touch's Sigma_m of both arms per unit force."""
    ev = result.events[-1]
    a, b = ev.tool.wrench_cov, ev.poker.wrench_cov
    R = torch.zeros(*a.shape[:-2], 12, 12, dtype=a.dtype, device=a.device)
    R[..., :6, :6] = a
    R[..., 6:, 6:] = b
    return R / force**2


def _binary_entropy(p: torch.Tensor) -> torch.Tensor:
    q = p.clamp(1e-12, 1 - 1e-12)
    return torch.where((p > 0) & (p < 1), -(q * q.log() + (1 - q) * (1 - q).log()), 0.0 * p)


def _mixture_information(
    mu: torch.Tensor, v: torch.Tensor, R: torch.Tensor, n_samples: int, gen: torch.Generator
) -> torch.Tensor:
    """``I(y; i)`` for ``y = mu_i + e``, ``i ~ v``, ``e ~ N(0, R)``, per candidate.

    mu ``(..., n, d)``, v ``(..., n)`` (summing to 1, or all zero), R ``(d, d)`` or any shape
    broadcasting against ``(..., d, d)`` -> ``(...)``. Monte Carlo over ``n_samples`` noise
    draws per pair (the same draws for every candidate):
    ``I = sum_i v_i E_e[log N(y; mu_i, R) - log sum_j v_j N(y; mu_j, R)]`` with
    ``y = mu_i + e``; the normalising constants cancel. In whitened coordinates
    ``u = L^-1 y`` (``R = L L^T``) the noise is standard, so only ``L^-1 mu`` is needed.
    """
    d = mu.shape[-1]
    L = torch.linalg.cholesky(R)
    m = torch.linalg.solve_triangular(L[..., None, :, :], mu[..., None], upper=False)[..., 0]
    eps = torch.randn(n_samples, d, generator=gen, dtype=mu.dtype, device=mu.device)
    # with u = m_i + e: log N(u; m_i) - log N(u; m_j) = -0.5 |m_i - m_j|^2 - e.(m_i - m_j), so
    # log N(y; mu_i) - log sum_j v_j N(y; mu_j) = -logsumexp_j(-0.5 D_ij - E_is + E_js + log v_j)
    # with D_ij = |m_i - m_j|^2 and E_is = m_i . e_s: no (n, S, n, d) intermediate
    D = (m[..., :, None, :] - m[..., None, :, :]).square().sum(-1)  # (..., n, n)
    E = m @ eps.transpose(0, 1)  # (..., n, S)
    logv = torch.where(v > 0, v.clamp_min(1e-300).log(), torch.full_like(v, -math.inf))
    arg = (
        (-0.5 * D + logv[..., None, :])[..., :, None, :]  # (..., n, 1, n)
        - E[..., :, :, None]  # (..., n, S, 1)
        + E.transpose(-1, -2)[..., None, :, :]  # (..., 1, S, n)
    )
    per = -torch.logsumexp(arg, -1).mean(-1)  # (..., n)
    return (v * torch.where(v > 0, per, torch.zeros_like(per))).sum(-1)


def touch_scores(
    result: Any,
    candidates: Any,
    policy: str = "info_gain",
    seed: int | None = None,
    n_samples: int = 64,
    force: float = 5.0,
    prediction: TouchPrediction | None = None,
) -> torch.Tensor:
    """``(..., K)`` each candidate's score under ``policy`` (higher is better): the expected
    information (nats) for ``"info_gain"``/``"info_gain_gauss"``, uniform noise for
    ``"random"``; ``"info_gain_hit"`` counts only the hit's wrench information ``p_c *
    I_c^hit`` (not the hit/miss split), which prices a likely miss. ``force``: the expected
    push magnitude (N) that the unit-force wrenches are compared with the sensor noise at. A
    batched result (trials ``B``) takes candidates with the same leading ``B`` and scores every
    trial's candidates in one pass."""
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
    if not force > 0:
        raise ValueError(f"force must be > 0 (N), got {force!r}")
    if int(n_samples) < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples!r}")
    batch = _batch(result)
    path, _, _ = _candidate_tensors(candidates, batch)
    gen = torch.Generator().manual_seed(0 if seed is None else int(seed))
    if policy == "random":
        return torch.rand(path.shape[: len(batch) + 1], generator=gen, dtype=torch.float64)
    pr = predict_touches(result, candidates) if prediction is None else prediction
    hit = pr.hit.to(pr.wrench.dtype)  # (*B, K, n)
    w = pr.weights[..., None, :].expand_as(hit)
    p = (w * hit).sum(-1)  # (*B, K) P(hit) per candidate
    v = w * hit
    v = torch.where(p[..., None] > 0, v / p[..., None].clamp_min(1e-300), torch.zeros_like(v))
    R = _noise(result, force).to(pr.wrench)[..., None, :, :]  # (*B, 1, 12, 12)
    if policy in ("info_gain", "info_gain_hit"):
        i_hit = _mixture_information(pr.wrench, v, R, int(n_samples), gen)
    else:
        mean = (v[..., None] * pr.wrench).sum(-2, keepdim=True)
        dev = pr.wrench - mean
        cov = torch.einsum("...n,...ni,...nj->...ij", v, dev, dev)
        Li = torch.linalg.inv(torch.linalg.cholesky(R))
        M = Li @ cov @ Li.transpose(-1, -2)
        eye = torch.eye(M.shape[-1], dtype=M.dtype, device=M.device)
        i_hit = 0.5 * torch.linalg.slogdet(eye + M)[1]
    if policy == "info_gain_hit":  # only the wrench's information: a likely miss is priced
        return p * i_hit
    return _binary_entropy(p) + p * i_hit


def select_touch(
    result: Any,
    candidates: Any,
    policy: str = "info_gain",
    seed: int | None = None,
    return_scores: bool = False,
    **kw: Any,
) -> int | tuple[int, torch.Tensor]:
    """The index of the next touch among ``candidates`` (highest :func:`touch_scores`); with
    ``return_scores=True`` also every candidate's score ``(K,)``. Ties go to the lower index,
    and scores within :data:`TIE_NATS` of the best count as tied: many candidates can reach
    the belief's whole entropy (``log n`` nats, every pair told apart), and rounding (float32
    stroke geometry, the order of a sum) must not pick among them. For a batched result: a
    ``(B,)`` tensor of indices (and scores ``(B, K)``)."""
    s = touch_scores(result, candidates, policy=policy, seed=seed, **kw)
    best = s.amax(-1, keepdim=True)
    i = torch.argmax((s >= best - TIE_NATS).to(torch.uint8), -1)  # the first near-best
    i = int(i) if i.dim() == 0 else i
    return (i, s) if return_scores else i

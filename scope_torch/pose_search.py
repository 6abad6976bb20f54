"""Several touches: a batched search over pose pairs on the contact model of every touch.

After a few touches SCOPE's pose particle filter (N_opp = 10 per object, +-2.5 deg moves) often
keeps pairs that its per-touch score cannot tell from the truth, or sits in a wrong rotation
mode. The touches themselves say more than that score uses: at the true pose pair each touch
that hit has one point where both surfaces meet, tangent, and one friction-cone force there
explains both arms' wrenches (the joint contact model,
:func:`~scope_torch.contact_model.joint_contact`), and each miss's stroke went through free
space. This module searches the six in-hand coordinates ``(x, z, theta)`` of both objects for
the pairs that best explain all touches at once:

    S(H_p, H_t) = sum_{touches k that hit} L_J^(k)(H_p, H_t)
                  + eta_miss * free_space(misses; H_p, H_t)        [+ prior, validity]

with ``L_J`` whitened by each arm's ``Sigma_m`` plus a model-error floor
(:func:`~scope_torch.contact_model.model_error_cov`: the contact point of a pose pair is only as
exact as the surface sampling and the SE(2) model, while the poking arm's F/T sensor fixes the
force's line of action to a fraction of a millimetre).

The search is a cross-entropy method over the product of two candidate sets: each iteration
draws ``n`` hypotheses per object (the archive's best pairs, fresh prior draws, and Gaussian
moves of the archive's members whose width halves every ``half_life`` iterations), scores all
``n^2`` pairs of every trial in one tensor pass, and keeps the ``N_opp`` best pairs seen so far
(the archive). Invalid grasps (:func:`~scope_torch.grasp.grasp_valid`) are never kept. Every
tensor carries the trial batch; the only Python loop is over iterations.

The archive is the best few pairs, not the belief: a few touches leave directions along which
``S`` is nearly flat (the poker's turn about its tip sphere, a tool that slides along a face),
and the best pairs sit anywhere along them. :func:`sample_chains` then draws from the posterior
``p(H) ~ exp(spread * S(H))`` (uniform prior on the box, valid grasps only) with
differential-evolution Markov chains started at the archive (ter Braak 2006: a chain moves by
a multiple of the difference of two other chains, so the moves take the posterior's own shape,
ridges included; a share of plain random-walk moves lets the population widen), one object's
coordinates or both at a time. The posterior mean of the retained samples is the estimate: on
a flat direction it sits mid-ridge, where the expected error is smallest, instead of wherever
the best pair happened to land.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from .geometry import se2_weighted_mean

__all__ = ["PoseSearchConfig", "SearchResult", "search_pairs", "ChainResult", "sample_chains"]


@dataclass(frozen=True)
class PoseSearchConfig:
    """Parameters of the several-touch pose search (:mod:`scope_torch.pose_search`).

    Attributes:
        n: hypotheses per object per iteration; ``n^2`` pairs are scored. None (the default):
            ``keep + fresh + 6``, i.e. 24 at SCOPE's ``N_opp = 10`` (:meth:`size`).
        iterations: search iterations.
        fresh: of the ``n``, this many are fresh draws from the prior each iteration (global
            exploration: a wrong mode can be left).
        step: std of the first iteration's moves, as a fraction of ``ScopeConfig.init_box``.
        half_life: the move std halves every this many iterations.
        gap_sigma: L_J's gap scale (m).
        tangency_sigma: L_J's tangency scale (None: no tangency term).
        force_sigma, lever_sigma: the model-error floor added to Sigma_m
            (:func:`~scope_torch.contact_model.model_error_cov`): relative force error and lever-arm
            error (m).
        robust: None, or the scale ``c`` of a Cauchy loss on each touch's ``L_J``:
            ``c log(1 + L_J / c)`` (equal to ``L_J`` for small values, logarithmic beyond
            ``c``), so that one touch the model cannot explain does not outweigh the others.
        normals: the joint contact model's normal
            (:func:`~scope_torch.contact_model.joint_contact`):
            "tool" (default: the tool SDF's gradient) or "both" (the better of that and the
            poker's own normal, so that the poker's smooth tip or rod on the tool's edges and
            corners fits at the truth; its measured effect: docs/multitouch.md, "Edges").
        min_hits: SCOPE runs the search only for the trials with at least this many touches
            that hit; the others keep the filter's kept pairs.
        spread: the kept pairs' weights are ``exp(spread * S)`` (S is a sum of squared whitened
            residuals, so -0.5 is the Gaussian likelihood); the chains' target density too.
        chains: Markov chains per trial of the posterior stage (:func:`sample_chains`).
        chain_steps: steps of each chain; the first half is burn-in, the second half's samples
            give the posterior mean (the estimate) and spread. 0 turns the stage off.
        chain_move: std of a random-walk move, as a fraction of ``ScopeConfig.init_box``.
        chain_rw: share of the moves that are random-walk moves (the rest are
            differential-evolution moves).
    """

    n: int | None = None
    iterations: int = 15
    fresh: int = 8
    step: float = 0.3
    half_life: float = 8.0
    gap_sigma: float = 0.001
    tangency_sigma: float | None = 0.3
    force_sigma: float = 0.05
    lever_sigma: float = 0.002
    robust: float | None = None
    normals: str = "tool"
    min_hits: int = 1
    spread: float = -0.5
    chains: int = 12
    chain_steps: int = 400
    chain_move: float = 0.06
    chain_rw: float = 0.3

    def size(self, keep: int) -> int:
        """Hypotheses per object per iteration for an archive of ``keep`` pairs."""
        return self.n if self.n is not None else keep + self.fresh + 6

    def __post_init__(self) -> None:
        for name in ("n", "iterations", "min_hits"):
            v = getattr(self, name)
            if name == "n" and v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"PoseSearchConfig.{name} must be an integer >= 1, got {v!r}")
        for name, lo in (("chains", 3), ("chain_steps", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"PoseSearchConfig.{name} must be an integer >= {lo}, got {v!r}")
        f = self.fresh
        if isinstance(f, bool) or not isinstance(f, int) or f < 0:
            raise ValueError(f"PoseSearchConfig.fresh must be an integer >= 0, got {f!r}")
        if self.n is not None and f >= self.n:
            raise ValueError(f"PoseSearchConfig.fresh must be < n ({self.n}), got {f!r}")
        for name in (
            "step",
            "half_life",
            "gap_sigma",
            "force_sigma",
            "lever_sigma",
            "spread",
            "chain_move",
            "chain_rw",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"PoseSearchConfig.{name} must be a finite number, got {v!r}")
        for name, ok, what in (
            ("step", self.step > 0, "> 0"),
            ("half_life", self.half_life > 0, "> 0 (iterations)"),
            ("gap_sigma", self.gap_sigma > 0, "> 0 (metres)"),
            ("force_sigma", self.force_sigma >= 0, ">= 0"),
            ("lever_sigma", self.lever_sigma >= 0, ">= 0 (metres)"),
            ("spread", self.spread < 0, "< 0"),
            ("chain_move", self.chain_move > 0, "> 0"),
            ("chain_rw", 0 <= self.chain_rw <= 1, "in [0, 1]"),
        ):
            if not ok:
                raise ValueError(
                    f"PoseSearchConfig.{name} must be {what}, got {getattr(self, name)!r}"
                )
        if self.normals not in ("tool", "both"):
            raise ValueError(
                f"PoseSearchConfig.normals must be 'tool' or 'both', got {self.normals!r}"
            )
        rb = self.robust
        if rb is not None and (
            isinstance(rb, bool) or not isinstance(rb, (int, float)) or not rb > 0
        ):
            raise ValueError(f"PoseSearchConfig.robust must be None or > 0, got {rb!r}")
        ts = self.tangency_sigma
        if ts is not None and (
            isinstance(ts, bool) or not isinstance(ts, (int, float)) or not ts > 0
        ):
            raise ValueError(f"PoseSearchConfig.tangency_sigma must be None or > 0, got {ts!r}")


@dataclass
class SearchResult:
    """The archive after the search: ``xzt = {"poker", "tool"}: (*B, k, 3)`` of the ``k`` best
    pairs (pair ``i`` is ``(xzt["poker"][..., i, :], xzt["tool"][..., i, :])``), best first, and
    their scores ``score (*B, k)``; ``start_score (*B,)`` the best score of the first iteration
    (the starting hypotheses)."""

    xzt: dict[str, torch.Tensor]
    score: torch.Tensor
    start_score: torch.Tensor


@dataclass
class ChainResult:
    """The posterior stage's output (:func:`sample_chains`): ``mean`` and ``sd = {"poker",
    "tool"}: (*B, 3)``, the posterior mean (SE(2): the angle is the circular mean) and standard
    deviation of the retained samples; ``xzt = {"poker", "tool"}: (*B, keep, 3)`` ``keep``
    retained samples evenly spread over the chains and steps (equal weights) and ``score (*B,
    keep)`` their S; ``acceptance (*B,)`` the share of accepted moves."""

    mean: dict[str, torch.Tensor]
    sd: dict[str, torch.Tensor]
    xzt: dict[str, torch.Tensor]
    score: torch.Tensor
    acceptance: torch.Tensor


ScoreFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
DrawFn = Callable[[str, int], torch.Tensor]


def search_pairs(
    score: ScoreFn,
    start: dict[str, torch.Tensor],
    draw: DrawFn,
    box: dict[str, torch.Tensor],
    keep: int,
    config: PoseSearchConfig,
    generator: torch.Generator,
) -> SearchResult:
    """Cross-entropy search over pose pairs (see the module doc).

    Args:
        score: ``score(xp (*B, n, 3), xt (*B, n, 3)) -> (*B, n, n)``: every pair's score
            (lower is better; ``inf`` or a large value for invalid hypotheses).
        start: ``{"poker", "tool"}: (*B, m, 3)`` starting hypotheses (e.g. the filter's kept
            pairs, pair ``i`` = row ``i`` of both), ``m <= n - fresh``.
        draw: ``draw(k, m) -> (*B, m, 3)`` fresh draws of object ``k`` from the prior.
        box: ``{"poker", "tool"}: (3,)`` the prior box's half-widths: the moves' scale, and
            moved hypotheses are clipped to the box.
        keep: the archive's size (the pairs returned).
        config: the search's parameters. generator: all randomness.
    """
    c = config
    xp0, xt0 = start["poker"], start["tool"]
    B = tuple(xp0.shape[:-2])
    m = xp0.shape[-2]
    if xt0.shape != xp0.shape:
        raise ValueError(
            f"start['poker'] and start['tool'] must have the same shape, got {tuple(xp0.shape)} "
            f"and {tuple(xt0.shape)}"
        )
    n = c.size(keep)
    if m > n - c.fresh:
        raise ValueError(f"start has {m} pairs; the search holds at most n - fresh = {n - c.fresh}")
    if keep < 1 or keep > n - c.fresh:
        raise ValueError(f"keep must be in [1, n - fresh = {n - c.fresh}], got {keep}")
    dt, dev = xp0.dtype, xp0.device

    def fill(x0: torch.Tensor, k: str) -> torch.Tensor:
        return torch.cat((x0, draw(k, n - x0.shape[-2])), -2) if n > x0.shape[-2] else x0

    cand = {"poker": fill(xp0, "poker"), "tool": fill(xt0, "tool")}
    ar = torch.arange(n, device=dev)
    same = (ar[:, None] == ar[None, :]) & (ar[:, None] < keep)  # (n, n)
    arch_x: dict[str, torch.Tensor] | None = None
    arch_s: torch.Tensor | None = None
    start_score = None
    for it in range(c.iterations):
        S = score(cand["poker"], cand["tool"])  # (*B, n, n)
        if it == 0:
            start_score = S.reshape(*B, n * n).amin(-1)
        else:  # pairs (i, i), i < keep, are the archive's own: not new, so not kept twice
            S = torch.where(same, torch.full((), math.inf, dtype=S.dtype, device=S.device), S)
        flat = S.reshape(*B, n * n)
        m_new = min(2 * keep, n * n)  # slack for pairs that turn out to be repeats
        v, idx = flat.topk(m_new, dim=-1, largest=False, sorted=True)
        ip, jt = idx // n, idx % n
        new_x = {
            "poker": torch.gather(cand["poker"], -2, ip[..., None].expand(*B, m_new, 3)),
            "tool": torch.gather(cand["tool"], -2, jt[..., None].expand(*B, m_new, 3)),
        }
        if arch_s is not None:  # merge with the archive
            v = torch.cat((arch_s, v), -1)
            new_x = {k: torch.cat((arch_x[k], new_x[k]), -2) for k in cand}
        # a pair can be found again through another index (two archive pairs that share a
        # hypothesis recombine into one of them): keep each pair once, then the best `keep`
        v = torch.where(_repeated(new_x), torch.full((), math.inf, dtype=v.dtype, device=dev), v)
        arch_s, sel = v.topk(keep, dim=-1, largest=False, sorted=True)
        arch_x = {k: torch.gather(new_x[k], -2, sel[..., None].expand(*B, keep, 3)) for k in cand}
        if it == c.iterations - 1:
            break
        width = c.step * 0.5 ** (it / c.half_life)
        n_move = n - keep - c.fresh
        pick = torch.randint(keep, (*B, n_move), generator=generator, device=dev)
        nxt = {}
        for k in cand:
            base = torch.gather(arch_x[k], -2, pick[..., None].expand(*B, n_move, 3))
            eps = torch.randn(*B, n_move, 3, generator=generator, dtype=dt, device=dev)
            half = box[k].to(dtype=dt, device=dev)
            moved = torch.maximum(torch.minimum(base + width * half * eps, half), -half)
            parts = [arch_x[k], moved] + ([draw(k, c.fresh)] if c.fresh else [])
            nxt[k] = torch.cat(parts, -2)
        cand = nxt
    assert arch_x is not None and arch_s is not None and start_score is not None
    return SearchResult(xzt=arch_x, score=arch_s, start_score=start_score)


def _repeated(x: dict[str, torch.Tensor]) -> torch.Tensor:
    """``(*B, m)``: True where pair ``j`` equals an earlier pair ``i < j`` of the list."""
    p = torch.cat((x["poker"], x["tool"]), -1)  # (*B, m, 6)
    eq = (p[..., :, None, :] == p[..., None, :, :]).all(-1)  # (*B, m, m)
    m = p.shape[-2]
    earlier = torch.ones(m, m, dtype=torch.bool, device=p.device).tril(-1)  # [j, i]: i < j
    return (eq & earlier).any(-1)


def sample_chains(
    score_pairs: ScoreFn,
    start: dict[str, torch.Tensor],
    start_score: torch.Tensor,
    box: dict[str, torch.Tensor],
    keep: int,
    config: PoseSearchConfig,
    generator: torch.Generator,
) -> ChainResult:
    """Differential-evolution Markov chains on ``exp(spread * S)`` over pose pairs (see the
    module doc), batched over trials and chains.

    Args:
        score_pairs: ``score_pairs(xp (*B, m, 3), xt (*B, m, 3)) -> (*B, m)``: the score of each
            pair ``(xp[..., i, :], xt[..., i, :])`` (``inf`` for invalid hypotheses).
        start: ``{"poker", "tool"}: (*B, k, 3)`` pairs to start from (the search's archive);
            ``start_score (*B, k)`` their scores. The chains start at pairs drawn by
            ``exp(spread * S)`` among them.
        box: ``{"poker", "tool"}: (3,)`` the prior box's half-widths: hypotheses outside it
            have zero prior density, and the random-walk moves scale with it.
        keep: retained samples returned in ``xzt``.
        config: ``chains``, ``chain_steps`` (> 0), ``chain_move``, ``chain_rw``, ``spread``.
        generator: all randomness.
    """
    c = config
    xp0, xt0 = start["poker"], start["tool"]
    B = tuple(xp0.shape[:-2])
    M, steps = c.chains, c.chain_steps
    if steps < 1:
        raise ValueError("sample_chains needs config.chain_steps >= 1")
    if xt0.shape != xp0.shape or xp0.shape[-1:] != (3,):
        raise ValueError(
            "start['poker'] and start['tool'] must both have shape (*B, k, 3), got "
            f"{tuple(xp0.shape)} and {tuple(xt0.shape)}"
        )
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    if tuple(start_score.shape) != (*B, xp0.shape[-2]):
        raise ValueError(
            f"start_score must have shape {(*B, xp0.shape[-2])}, got {tuple(start_score.shape)}"
        )
    dt, dev = xp0.dtype, xp0.device
    half = torch.cat((box["poker"], box["tool"])).to(dtype=dt, device=dev)  # (6,)

    def rand(*shape: int) -> torch.Tensor:
        return torch.rand(*B, *shape, generator=generator, dtype=dt, device=dev)

    def pdf_score(z: torch.Tensor) -> torch.Tensor:
        S = score_pairs(z[..., :3], z[..., 3:])
        inside = (z.abs() <= half).all(-1)
        return torch.where(inside, S, torch.full((), math.inf, dtype=S.dtype, device=dev))

    # start: M pairs drawn from the archive by weight (the best pair is the likely start)
    logit = c.spread * start_score
    logit = torch.where(torch.isfinite(logit), logit, torch.full((), -1e30, dtype=dt, device=dev))
    gumbel = -torch.log(-torch.log(rand(M, logit.shape[-1]).clamp_min(1e-300)))
    pick = (logit[..., None, :] + gumbel).argmax(-1)  # (*B, M)
    z = torch.cat(
        (
            torch.gather(xp0, -2, pick[..., None].expand(*B, M, 3)),
            torch.gather(xt0, -2, pick[..., None].expand(*B, M, 3)),
        ),
        -1,
    )  # (*B, M, 6)
    cur = torch.gather(start_score, -1, pick)
    # the coordinates a move changes: the poker's, the tool's, or both (a third each)
    block = torch.tensor([[1, 1, 1, 0, 0, 0], [0, 0, 0, 1, 1, 1], [1] * 6], dtype=dt, device=dev)
    gamma_d = 2.38 / math.sqrt(6.0)  # ter Braak's 2.38 / sqrt(2 d)
    accepted = torch.zeros(B, dtype=dt, device=dev)
    burn = steps // 2
    retained: list[torch.Tensor] = []
    scores: list[torch.Tensor] = []
    for t in range(steps):
        # differential evolution: z_i + gamma (z_a - z_b) with a, b random orders of the
        # chains (a or b may be i, or a == b: a shorter or null move; every chain moves at
        # once, an approximation of ter Braak's one-at-a-time update that the tests check on
        # densities of known mean and spread); every 10th step gamma = 1 (mode jumps)
        a = rand(M).argsort(-1)
        b = rand(M).argsort(-1)
        za = torch.gather(z, -2, a[..., None].expand(*B, M, 6))
        zb = torch.gather(z, -2, b[..., None].expand(*B, M, 6))
        gamma = 1.0 if t % 10 == 9 else gamma_d
        jitter = 0.05 * c.chain_move * half
        eps = torch.randn(*B, M, 6, generator=generator, dtype=dt, device=dev)
        de = gamma * (za - zb) + jitter * eps
        rw = c.chain_move * half * torch.randn(*B, M, 6, generator=generator, dtype=dt, device=dev)
        step = torch.where(rand(M, 1) < c.chain_rw, rw, de)
        which = torch.randint(3, (*B, M), generator=generator, device=dev)
        prop = z + step * block[which]
        new = pdf_score(prop)
        log_u = torch.log(rand(M).clamp_min(1e-300))
        acc = (log_u < c.spread * (new - cur)) & torch.isfinite(new)
        z = torch.where(acc[..., None], prop, z)
        cur = torch.where(acc, new, cur)
        accepted = accepted + acc.to(dt).mean(-1)
        if t >= burn:
            retained.append(z)
            scores.append(cur)
    samples = torch.stack(retained, -3).flatten(-3, -2)  # (*B, R * M, 6), time-major
    sc = torch.stack(scores, -2).flatten(-2, -1)
    R = samples.shape[-2]
    w = torch.full((*B, R), 1.0 / R, dtype=dt, device=dev)
    mean, sd, xzt = {}, {}, {}
    idx = torch.linspace(R - 1, 0, keep, device=dev).round().long()  # the last sample first
    for k, sl in (("poker", slice(0, 3)), ("tool", slice(3, 6))):
        x = samples[..., sl]
        mean[k] = se2_weighted_mean(x, w)
        dth = torch.remainder(x[..., 2] - mean[k][..., None, 2] + math.pi, 2 * math.pi) - math.pi
        dev_k = torch.cat((x[..., :2] - mean[k][..., None, :2], dth[..., None]), -1)
        sd[k] = dev_k.square().mean(-2).sqrt()
        xzt[k] = x[..., idx, :]
    return ChainResult(mean=mean, sd=sd, xzt=xzt, score=sc[..., idx], acceptance=accepted / steps)

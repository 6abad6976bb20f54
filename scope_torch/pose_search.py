"""Several touches: a batched search over pose pairs on the contact model of every touch.

After a few touches SCOPE's pose particle filter (N_opp = 10 per object, +-2.5 deg moves) often
keeps pairs that its per-touch score cannot tell from the truth, or sits in a wrong rotation
mode. The touches themselves say more than that score uses: at the true pose pair each touch
that hit has one point where both surfaces meet, tangent, and one friction-cone force there
explains both arms' wrenches (the joint contact model, :func:`~scope_torch.losses.joint_contact`),
and each miss's stroke went through free space. This module searches the six in-hand
coordinates ``(x, z, theta)`` of both objects for the pairs that best explain all touches at
once:

    S(H_p, H_t) = sum_{touches k that hit} L_J^(k)(H_p, H_t)
                  + eta_miss * free_space(misses; H_p, H_t)        [+ prior, validity]

with ``L_J`` whitened by each arm's ``Sigma_m`` plus a model-error floor
(:func:`~scope_torch.losses.model_error_cov`: the contact point of a pose pair is only as exact
as the surface sampling and the SE(2) model, while the poking arm's F/T sensor fixes the force's
line of action to a fraction of a millimetre).

The search is a cross-entropy method over the product of two candidate sets: each iteration
draws ``n`` hypotheses per object (the archive's best pairs, fresh prior draws, and Gaussian
moves of the archive's members whose width halves every ``half_life`` iterations), scores all
``n^2`` pairs of every trial in one tensor pass, and keeps the ``N_opp`` best pairs seen so far
(the archive). Invalid grasps (:func:`~scope_torch.grasp.grasp_valid`) are never kept. Every
tensor carries the trial batch; the only Python loop is over iterations.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

__all__ = ["PoseSearchConfig", "SearchResult", "search_pairs"]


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
            (:func:`~scope_torch.losses.model_error_cov`): relative force error and lever-arm
            error (m).
        robust: None, or the scale ``c`` of a Cauchy loss on each touch's ``L_J``:
            ``c log(1 + L_J / c)`` (equal to ``L_J`` for small values, logarithmic beyond
            ``c``), so that one touch the model cannot explain does not outweigh the others.
        min_hits: SCOPE runs the search only for the trials with at least this many touches
            that hit; the others keep the filter's kept pairs.
        spread: the kept pairs' weights are ``exp(spread * S)`` (S is a sum of squared whitened
            residuals, so -0.5 is the Gaussian likelihood).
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
    min_hits: int = 1
    spread: float = -0.5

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
        f = self.fresh
        if isinstance(f, bool) or not isinstance(f, int) or f < 0:
            raise ValueError(f"PoseSearchConfig.fresh must be an integer >= 0, got {f!r}")
        if self.n is not None and f >= self.n:
            raise ValueError(f"PoseSearchConfig.fresh must be < n ({self.n}), got {f!r}")
        for name in ("step", "half_life", "gap_sigma", "force_sigma", "lever_sigma", "spread"):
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
        ):
            if not ok:
                raise ValueError(
                    f"PoseSearchConfig.{name} must be {what}, got {getattr(self, name)!r}"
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

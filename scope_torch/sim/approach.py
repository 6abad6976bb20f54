"""The samplers' planning loop: per event, a plan that proposes contacts until the arms reach one.

Both contact samplers (:mod:`.dual_arm`: the poking arm touches a held tool; :mod:`.poke`: one
arm presses a held object onto a fixed poker) place a touch the same way, in rounds over all
events of a call (:func:`run_plans`):

1. every unfinished plan (:class:`ContactPlan`, one event's own random stream) draws a batch of
   contact candidates and keeps the first ``ik_per_try`` that pass its geometric checks
   (:meth:`ContactPlan.first_passing`, in draw order, a chunk at a time);
2. the sampler solves inverse kinematics for the survivors of all plans at once (starts:
   :func:`~scope_torch.sim._common.ik_starts` from each plan's stream);
3. each plan keeps its first IK solution whose arms are clear (:func:`first_clear`: the
   whole-arm checks, batched over the plans, the next solution where one collides).

A plan that has a touch stops; the others try again, for at most ``max_tries`` rounds.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

import torch

from . import noise as nz
from ._common import SimulationError, event_generator, ik_starts

__all__ = [
    "ContactPlan",
    "check_batch",
    "first_clear",
    "run_plans",
    "summarize_stats",
]

#: candidates checked at once in :meth:`ContactPlan.first_passing`
CHECK_CHUNK = 16


class ContactPlan:
    """One event's sampling plan: its random stream ``gen`` (of ``(seed, index)``), statistics
    ``stats``, the number of ``tries`` and ``done`` (None until a touch is placed: then what
    the sampler builds the event from). Subclasses draw candidates in :meth:`propose` (None
    when nothing passed); ``ctx.cfg`` holds ``ik_per_try`` and ``ik_starts``."""

    def __init__(self, ctx: Any, seed: int, index: int):
        self.ctx = ctx
        self.index = index
        self.gen = event_generator(seed, index)
        self.stats: Counter = Counter()
        self.tries = 0
        self.done: Any = None

    def propose(self) -> dict[str, torch.Tensor] | None:
        raise NotImplementedError

    def first_passing(self, K: int, check: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
        """The first ``ik_per_try`` of ``K`` candidates that ``check`` passes: it runs on
        chunks of indices in draw order (``check(sel)`` returns the passing ones among
        ``sel``, in order) until enough have passed; counts ``contacts_drawn`` and
        ``contacts_geometric_ok``."""
        need = self.ctx.cfg.ik_per_try
        found: list[torch.Tensor] = []
        n_found = 0
        for start in range(0, K, CHECK_CHUNK):
            sel = torch.arange(start, min(start + CHECK_CHUNK, K))
            self.stats["contacts_drawn"] += len(sel)
            good = check(sel)
            self.stats["contacts_geometric_ok"] += len(good)
            found.append(good)
            n_found += len(good)
            if n_found >= need:
                break
        return torch.cat(found)[:need]

    def ik_starts(self, arm: Any, m: int) -> torch.Tensor:
        """``(m, S, 7)`` IK starts from this plan's stream (``S = ctx.cfg.ik_starts``)."""
        return ik_starts(arm, self.ctx.cfg.ik_starts, m, self.gen)


def first_clear(
    plans: Sequence[ContactPlan],
    rows: Sequence[tuple[int, int]],
    ok: Sequence[bool],
    report: Callable[[list[int]], dict[str, torch.Tensor]],
    done: Callable[[int], Any],
) -> None:
    """Give each plan its first IK solution whose arms are clear.

    ``rows[r] = (i, j)``: IK solution ``r`` is candidate ``j`` of plan ``plans[i]``, in order;
    ``ok[r]``: it was found. Each pass sends every plan's next solution to ``report(sel)``
    (``sel``: the rows, one per plan; returns ``{reason: (len(sel),) bool}``, a collision
    test each); a solution with a reason counts ``rejected_<first reason>`` and its plan's
    next one goes in the following pass, a clear one sets ``plans[i].done = done(r)``."""
    queue: dict[int, list[int]] = {}
    for r, good in enumerate(ok):
        if good:
            queue.setdefault(rows[r][0], []).append(r)
    while queue:
        sel = [v[0] for v in queue.values()]
        rep = report(sel)
        for k, r in enumerate(sel):
            i = rows[r][0]
            reasons = [name for name, b in rep.items() if bool(b[k])]
            if reasons:
                plans[i].stats[f"rejected_{reasons[0]}"] += 1
                queue[i].pop(0)
                if not queue[i]:
                    del queue[i]
            else:
                plans[i].done = done(r)
                del queue[i]


def run_plans(
    ctx: Any,
    plans: list[ContactPlan],
    solve_round: Callable[[Any, list, list], None],
    what: str,
    seed: int,
    hint: str = "",
) -> None:
    """Drive the plans for at most ``ctx.cfg.max_tries`` rounds.

    Each round, every unfinished plan proposes a batch of candidates (``plan.propose()``, None
    when it has nothing to try) and ``solve_round(ctx, plans, proposals)`` checks them all at
    once (IK is batched across events). Raises SimulationError (placing ``what``, for the
    first unfinished plan: its rejection counts and IK outcomes, then ``hint``) when a plan is
    still unfinished after the last round."""
    cfg = ctx.cfg
    for _ in range(cfg.max_tries):
        pending = [pl for pl in plans if pl.done is None]
        if not pending:
            break
        props = [pl.propose() for pl in pending]
        live = [(pl, pr) for pl, pr in zip(pending, props, strict=True) if pr is not None]
        if live:
            solve_round(ctx, [a for a, _ in live], [b for _, b in live])
    failed = [pl for pl in plans if pl.done is None]
    if failed:
        pl = failed[0]
        st = pl.stats
        reasons = {k: v for k, v in st.items() if k.startswith(("rejected", "ik_"))}
        raise SimulationError(
            f"could not place {what} for event {pl.index} (seed {seed}) after "
            f"max_tries={cfg.max_tries} tries of {cfg.contact_batch} contacts: "
            f"{st['contacts_geometric_ok']} of {st['contacts_drawn']} candidates passed the "
            f"geometric checks; rejections and IK outcomes: {reasons}{hint}"
        )


def check_batch(n: Any, first: Any, noise: Any) -> nz.SensorNoise:
    """Check a sampler call's ``n`` (events, >= 1) and ``first`` (>= 0); ``noise`` or the
    default :class:`~scope_torch.sim.SensorNoise`."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if isinstance(first, bool) or not isinstance(first, int) or first < 0:
        raise ValueError(f"first must be a non-negative integer, got {first!r}")
    if noise is None:
        noise = nz.SensorNoise()
    if not isinstance(noise, nz.SensorNoise):
        raise TypeError(f"noise must be a SensorNoise, got {type(noise).__name__}")
    return noise


def summarize_stats(infos: list[dict]) -> dict[str, Any]:
    """Totals of the per-event sampler statistics."""
    tot: Counter = Counter()
    for inf in infos:
        tot.update(inf.get("stats", {}))

    def rate(a, b):
        return float(a) / float(b) if b else None

    out = {
        "totals": dict(tot),
        "contact_geometric_acceptance": rate(tot["contacts_geometric_ok"], tot["contacts_drawn"]),
        "ik_success_tool": rate(
            tot["ik_tool_attempts"] - tot["ik_tool_failed"], tot["ik_tool_attempts"]
        ),
        "ik_success_poker": rate(
            tot["ik_poker_attempts"] - tot["ik_poker_failed"], tot["ik_poker_attempts"]
        ),
        "mean_tries": sum(inf.get("tries", 0) for inf in infos) / max(len(infos), 1),
    }
    for k in ("tool", "poker", "object"):
        if tot[f"grasp_drawn_{k}"]:
            out[f"grasp_acceptance_{k}"] = rate(tot[f"grasp_accepted_{k}"], tot[f"grasp_drawn_{k}"])
    return out

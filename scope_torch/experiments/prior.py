"""Experiment ``scope-torch eval prior``: SCOPE's initial pose particles from the uniform box vs
from a learned prior (:mod:`scope_torch.priors`, a checkpoint of ``scope-torch train-prior``)
on held-out simulated trials (the seed must not be one of the checkpoint's training streams).

JSON: ``uniform`` and ``learned`` rows (per-object ``trans_cm`` / ``rot_deg``, ``e_agg``,
``elapsed_s``), ``e_agg_ratio``, ``nll_truth`` (NLL of the true poses under both), the seed
and options.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import torch

from .. import metrics
from ..priors import OBJECTS, MDNPrior, PriorDataset, UniformBoxPrior, evaluate_nll, load_prior
from ..scope import Scope, ScopeConfig
from .common import (
    add_common,
    add_objects,
    add_scope_options,
    command,
    formatter,
    log,
    options,
    positive_int,
    sample_events,
)
from .scope_rows import COLUMNS, merge_rows, overrides, summary_row

__all__ = ["add_parser", "format", "merge", "run", "uniform_nll"]


def uniform_nll(prior: UniformBoxPrior, data: PriorDataset) -> float:
    """NLL of the true poses under the uniform box, ignoring the validity truncation."""
    del data  # the box's density is the same everywhere
    tot = 0.0
    for k in OBJECTS:
        tot += float(torch.log(2 * torch.tensor(prior.init_box[k], dtype=torch.float64)).sum())
    return tot


def run(
    checkpoint: str | Path | MDNPrior,
    trials: int = 10,
    seed: int = 10_000,
    n_opp: int = 5,
    quiet: bool = True,
    eta_prior: float = 0.0,
    tool: str = "wrench",
    poker: str = "poker",
    first: int = 0,
    **scope_overrides: Any,
) -> dict[str, Any]:
    """SCOPE from the uniform box vs from the learned prior on held-out simulated events.

    The events are ``sim.sample_dual_arm_events(trials, seed)``; a checkpoint whose training
    streams include ``seed`` is refused (not held out). Both runs use the same ScopeConfig
    (``n_opp``, ``eta_prior`` and ``scope_overrides``) and the same SCOPE seed. Returns
    ``{"uniform": row, "learned": row, "trials": n, "nll_truth": {...}, ...}`` with rows from
    :func:`~scope_torch.experiments.scope_rows.summary_row` (plus "elapsed_s").
    ``first``: the trials ``first .. first + trials - 1`` of the run (one chunk,
    :mod:`.cluster`): their events are those of the whole run, SCOPE's stream is seeded with
    ``seed + first``.
    """
    model = checkpoint if isinstance(checkpoint, MDNPrior) else load_prior(checkpoint)
    streams = [tuple(s) for s in getattr(model, "extra", {}).get("streams", [])]
    if any(int(s[0]) == int(seed) for s in streams):
        raise ValueError(
            f"evaluation seed {seed} is one of the prior's training streams {streams}: not held out"
        )
    model.eval()
    events = sample_events(trials, seed, tool, poker, quiet, first=first)
    cfg = ScopeConfig(n_opp=n_opp, eta_prior=eta_prior, **scope_overrides)
    out: dict[str, Any] = {"trials": int(trials), "seed": int(seed), "n_opp": int(n_opp)}
    for name, prior in (("uniform", None), ("learned", model)):
        t = time.perf_counter()
        res = Scope(cfg, prior=prior).run_batch(events, seed=seed + first)
        el = time.perf_counter() - t
        row = summary_row(metrics.pose_errors(res, events.truth), res.radius_of_gyration)
        row["elapsed_s"] = el
        row["trials"] = int(trials)
        out[name] = row
        log(quiet, f"{name}: E_agg {row['e_agg']:.3f} in {el:.1f} s")
    held = PriorDataset(events)
    out["nll_truth"] = {
        "uniform": uniform_nll(UniformBoxPrior(), held),
        "learned": evaluate_nll(model, held),
    }
    out["e_agg_ratio"] = out["learned"]["e_agg"] / max(out["uniform"]["e_agg"], 1e-12)
    out["options"] = options(
        checkpoint=checkpoint if not isinstance(checkpoint, MDNPrior) else None,
        eta_prior=eta_prior,
        tool=tool,
        poker=poker,
        overrides=dict(scope_overrides),
        threads=torch.get_num_threads(),
    )
    return out


def merge(done: list[tuple[int, int, dict[str, Any]]]) -> dict[str, Any]:
    """The chunks ``[(first, trials, result)]`` of one run as that run's result: the rows
    merged (:func:`~.scope_rows.merge_rows`), the learned prior's NLL (a mean over events) as
    the trial-weighted mean, the E_agg ratio recomputed."""
    out = dict(done[0][2])
    n = sum(k for _, k, _ in done)
    out["trials"] = n
    for name in ("uniform", "learned"):
        out[name] = merge_rows([(k, r[name]) for _, k, r in done])
    out["nll_truth"] = {
        "uniform": out["nll_truth"]["uniform"],
        "learned": sum(k * r["nll_truth"]["learned"] for _, k, r in done) / n,
    }
    out["e_agg_ratio"] = out["learned"]["e_agg"] / max(out["uniform"]["e_agg"], 1e-12)
    return out


def format(res: dict[str, Any]) -> str:  # noqa: A001 - the experiments' common interface
    """A small table: SCOPE from the uniform box vs from the learned prior."""
    head = (
        f"{'':10s}{'poker cm':>14s}{'poker deg':>14s}{'tool cm':>14s}{'tool deg':>14s}"
        f"{'E_agg':>8s}{'NLL':>8s}"
    )
    lines = [
        f"SCOPE initial particles: uniform box vs learned prior ({res['trials']} held-out trials, "
        f"seed {res.get('seed')}, N_opp {res.get('n_opp')})",
        head,
    ]
    for name in ("uniform", "learned"):
        r = res[name]
        cells = "".join(f"{r[c]['mean']:7.2f} +-{r[c]['std']:4.2f}" for c in COLUMNS)
        nll = res.get("nll_truth", {}).get(name, float("nan"))
        lines.append(f"{name:10s}{cells}{r['e_agg']:8.2f}{nll:8.2f}")
    e_l, e_u = res["learned"]["e_agg"], res["uniform"]["e_agg"]
    lines.append(
        f"E_agg learned {e_l:.2f} against uniform {e_u:.2f} (ratio {e_l / max(e_u, 1e-12):.3f}); "
        "NLL: of the true poses of both objects (nats; uniform ignores the validity truncation)"
    )
    return "\n".join(lines)


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``prior`` on an argparse ``subparsers``; returns its parser."""
    s = subparsers.add_parser(
        "prior",
        help="SCOPE from the uniform box vs from a learned prior (held-out trials)",
        description=__doc__,
        formatter_class=formatter(),
    )
    s.add_argument(
        "--checkpoint", required=True, help="the trained prior (from `scope-torch train-prior`)"
    )
    add_common(s, seed_default=10_000)
    add_objects(s)
    s.add_argument("--n-opp", type=positive_int, default=5, help="N_opp (pose particles)")
    add_scope_options(s, "n_os", "n_cs", "n_clp")
    s.add_argument(
        "--eta-prior", type=float, default=0.0, help="weight of the prior in the pair scores"
    )
    s.set_defaults(func=_cmd)
    return s


def _cmd(args: argparse.Namespace) -> int:
    kw = dict(
        checkpoint=args.checkpoint,
        trials=args.trials,
        seed=args.seed,
        n_opp=args.n_opp,
        quiet=args.quiet,
        eta_prior=args.eta_prior,
        tool=args.tool,
        poker=args.poker,
        **overrides(n_os=args.n_os, n_cs=args.n_cs, n_clp=args.n_clp),
    )
    return command(args, sys.modules[__name__], kw)

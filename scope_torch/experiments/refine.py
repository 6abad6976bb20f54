"""Experiment ``scope-torch eval refine``: SCOPE without and with gradient refinement
(:mod:`scope_torch.refine`) on the same simulated trials and the same seed.

JSON: ``base`` and ``refined`` rows (per-object ``trans_cm`` / ``rot_deg``, ``e_agg``,
``elapsed_s``), ``time_ratio`` (refined / base wall time), ``e_agg_ratio``, ``refine_s`` (the
refinement's wall time), the refinement objective before / after, the seed and options.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import torch

from .. import metrics
from ..refine import RefineConfig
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

__all__ = ["add_parser", "format", "merge", "run"]


def run(
    trials: int = 10,
    seed: int = 0,
    quiet: bool = True,
    refine_config: RefineConfig | None = None,
    tool: str = "wrench",
    poker: str = "poker",
    repeats: int = 1,
    first: int = 0,
    **scope_overrides: Any,
) -> dict[str, Any]:
    """SCOPE without and with refinement on the SAME simulated trials and the same seed.

    Returns ``{"base": row, "refined": row, "time_ratio": refined / base wall time,
    "trials": n, ...}`` with rows from :func:`~scope_torch.experiments.scope_rows.summary_row`
    (plus "elapsed_s"), and the mean objective of the refined pairs before / after refinement.
    ``repeats > 1`` runs both ``repeats`` times, interleaved, and keeps each one's fastest
    wall time (the results are identical; on a shared machine the minimum is the fair time).
    ``refine_s``: the wall time of the refinement (SCOPE's per-iteration ``refine_s`` history
    entries where it records them; else the refined wall time minus the base wall time of the
    same repeat, never below 0), fastest repeat.
    ``scope_overrides``: ScopeConfig fields of both runs. ``first``: the trials ``first ..
    first + trials - 1`` of the run (one chunk, :mod:`.cluster`): their events are those of the
    whole run, SCOPE's stream is seeded with ``seed + first``.
    """
    rc = refine_config or RefineConfig()
    if not isinstance(rc, RefineConfig):
        raise TypeError(f"refine_config must be a RefineConfig, got {type(rc).__name__}")
    events = sample_events(trials, seed, tool, poker, quiet, first=first)
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats must be an integer >= 1, got {repeats!r}")
    out: dict[str, Any] = {"trials": int(trials), "seed": int(seed), "repeats": repeats}
    runs = [
        ("base", ScopeConfig(**scope_overrides)),
        ("refined", ScopeConfig(refine=rc, **scope_overrides)),
    ] * repeats
    added: list[float] = []  # per repeat: refined wall time - base wall time
    for name, cfg in runs:
        t = time.perf_counter()
        res = Scope(cfg).run_batch(events, seed=seed + first)
        el = time.perf_counter() - t
        if name == "base":
            base_el = el
        else:  # the refinement's own wall time where SCOPE records it, else what it adds
            own = [float(h["refine_s"]) for h in res.history if "refine_s" in h]
            added.append(sum(own) if own else el - base_el)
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
        log(quiet, f"{name}: E_agg {row['e_agg']:.3f} in {el:.1f} s")
    out["time_ratio"] = out["refined"]["elapsed_s"] / max(out["base"]["elapsed_s"], 1e-12)
    out["refine_s"] = max(0.0, min(added))
    out["refine_s_per_trial"] = out["refine_s"] / max(int(trials), 1)
    out["e_agg_ratio"] = out["refined"]["e_agg"] / max(out["base"]["e_agg"], 1e-12)
    out["refine_config"] = {
        k: (list(v) if isinstance(v, tuple) else v) for k, v in rc.__dict__.items()
    }
    out["options"] = options(
        tool=tool, poker=poker, overrides=dict(scope_overrides), threads=torch.get_num_threads()
    )
    return out


def merge(done: list[tuple[int, int, dict[str, Any]]]) -> dict[str, Any]:
    """The chunks ``[(first, trials, result)]`` of one run as that run's result: the rows
    merged (:func:`~.scope_rows.merge_rows`: wall times summed), the refinement objective and
    share improved as trial-weighted means, ``refine_s`` summed, the ratios recomputed."""
    out = dict(done[0][2])
    ws = [k for _, k, _ in done]
    n = sum(ws)
    out["trials"] = n
    for name in ("base", "refined"):
        out[name] = merge_rows([(k, r[name]) for _, k, r in done])
    for key in ("refine_score_before", "refine_score_after", "refine_improved_fraction"):
        if key in out:
            out[key] = sum(k * r[key] for _, k, r in done) / n
    out["time_ratio"] = out["refined"]["elapsed_s"] / max(out["base"]["elapsed_s"], 1e-12)
    out["refine_s"] = sum(r["refine_s"] for _, _, r in done)
    out["refine_s_per_trial"] = out["refine_s"] / max(n, 1)
    out["e_agg_ratio"] = out["refined"]["e_agg"] / max(out["base"]["e_agg"], 1e-12)
    return out


def format(res: dict[str, Any]) -> str:  # noqa: A001 - the experiments' common interface
    """A small table: base vs refined rows, E_agg ratio and time ratio."""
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
        cells = "".join(f"{r[c]['mean']:7.2f} +-{r[c]['std']:4.2f}" for c in COLUMNS)
        lines.append(f"{name:10s}{cells}{r['e_agg']:8.2f}{r.get('elapsed_s', float('nan')):8.2f}")
    e_r, e_b = res["refined"]["e_agg"], res["base"]["e_agg"]
    lines.append(
        f"E_agg refined {e_r:.2f} against base {e_b:.2f} (ratio {e_r / max(e_b, 1e-12):.3f}); "
        f"wall time against base: ratio {res['time_ratio']:.2f}"
    )
    if "refine_s_per_trial" in res:
        lines.append(
            f"time the refinement adds: {res['refine_s']:.2f} s "
            f"({res['refine_s_per_trial']:.3f} s per trial)"
        )
    if "refine_score_before" in res:
        lines.append(
            f"refinement objective of the refined pairs: {res['refine_score_before']:.4g} -> "
            f"{res['refine_score_after']:.4g} ({100 * res['refine_improved_fraction']:.0f}% of "
            "pairs improved)"
        )
    return "\n".join(lines)


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``refine`` on an argparse ``subparsers``; returns its parser."""
    s = subparsers.add_parser(
        "refine",
        help="SCOPE without and with gradient refinement on the same trials",
        description=__doc__,
        formatter_class=formatter(),
    )
    add_common(s)
    add_objects(s)
    add_scope_options(s)
    s.add_argument(
        "--repeats",
        type=positive_int,
        default=1,
        help="run both this many times, interleaved; keep the fastest wall times",
    )
    s.set_defaults(func=_cmd)
    return s


def _cmd(args: argparse.Namespace) -> int:
    ov = overrides(n_os=args.n_os, n_cs=args.n_cs, n_clp=args.n_clp, n_opp=args.n_opp)
    kw = dict(
        trials=args.trials,
        seed=args.seed,
        quiet=args.quiet,
        tool=args.tool,
        poker=args.poker,
        repeats=args.repeats,
        **ov,
    )
    return command(args, sys.modules[__name__], kw)

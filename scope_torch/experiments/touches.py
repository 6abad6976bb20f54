"""Experiment ``scope-torch eval touches``: SCOPE with memory over several touches, each next
touch chosen by a policy (information gain or random), on the simulated touch rig.

Each trial is one :class:`~scope_torch.sim.TouchRig` (hidden true grasps uniform in the
paper's box, K commandable pokes). Touch 1 is the rig's standard first poke; every later touch
is the candidate the policy selects from the current belief (batched over the trials:
:func:`~scope_torch.active.select_touch`), and SCOPE continues from the previous result with
every touch so far (:meth:`~scope_torch.scope.Scope.run` with ``init=``), batched over the
trials. Every policy sees the same rigs and the same first touch (the rigs' touch streams are
restarted per policy).

JSON: ``{"experiment", "seed", "trials", "touches", "options", "policies": {policy:
{"per_touch": [{"k", "e_agg", "e_agg_sem", "poker"/"tool": {"trans_cm", "rot_deg",
"rot_deg_sem"}, "right_mode", "miss_rate", "touch_s", "select_s"}, ...], "e_agg_trials":
[[per-trial E_agg after each touch]]}}, "figures"}``. ``right_mode``: the share of trials whose
tool estimate is within 1 cm and 5 deg of the truth; ``touch_s``: SCOPE's wall time for that
touch's update per trial (batched run divided by the trials); ``select_s``: the selection's
per trial.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

import torch

from ..active import POLICIES, CandidateSet, select_touch
from ..events import stack_events
from ..metrics import pose_errors
from ..pose_search import PoseSearchConfig
from ..scope import Scope, ScopeConfig
from .common import (
    add_common,
    add_objects,
    formatter,
    log,
    options,
    positive_int,
    set_threads,
    write_json,
)

__all__ = ["add_parser", "format", "run", "RIGHT_MODE"]

#: a trial is in the right mode when its tool estimate is this close (m, rad)
RIGHT_MODE = (0.01, math.radians(5.0))


def _sem(x: torch.Tensor) -> float:
    return float(x.std() / math.sqrt(x.numel())) if x.numel() > 1 else 0.0


def _row(k: int, err: dict[str, Any], miss: torch.Tensor, touch_s: float, select_s: float):
    e = err["e_agg"].double()
    tool_ok = (err["tool"]["trans_cm"] < RIGHT_MODE[0] * 100) & (
        err["tool"]["rot_deg"] < math.degrees(RIGHT_MODE[1])
    )
    row: dict[str, Any] = {
        "k": k,
        "e_agg": float(e.mean()),
        "e_agg_sem": _sem(e),
        "right_mode": float(tool_ok.double().mean()),
        "miss_rate": float(miss.double().mean()),
        "touch_s": touch_s,
        "select_s": select_s,
    }
    for o in ("poker", "tool"):
        t, r = err[o]["trans_cm"].double(), err[o]["rot_deg"].double()
        row[o] = {
            "trans_cm": float(t.mean()),
            "trans_cm_sem": _sem(t),
            "rot_deg": float(r.mean()),
            "rot_deg_sem": _sem(r),
        }
    return row


def run_policy(
    rigs: list[Any],
    touches: int,
    policy: str,
    seed: int,
    config: ScopeConfig | None = None,
    quiet: bool = True,
) -> dict[str, Any]:
    """One policy on the given rigs (their touch streams restarted): rows per touch."""
    for rig in rigs:
        rig.restart()  # every policy gets the same first touch, forces and noise
    scope = Scope(config or ScopeConfig())
    gen = torch.Generator().manual_seed(int(seed))
    cands = CandidateSet.stack([rig.candidates for rig in rigs])
    rows, per_trial = [], []
    result, idx = None, None
    for k in range(1, touches + 1):
        t0 = time.perf_counter()
        select_s = 0.0
        if k > 1:
            idx = select_touch(result, cands, policy=policy, seed=seed * 1000 + k)
            select_s = (time.perf_counter() - t0) / len(rigs)
        ev = stack_events(
            [
                rig.touch(None if idx is None else int(i))
                for rig, i in zip(rigs, _seq(idx, rigs), strict=True)
            ]
        )
        t1 = time.perf_counter()
        result = scope.run(ev, init=result, generator=gen)
        touch_s = (time.perf_counter() - t1) / len(rigs)
        err = pose_errors(result, ev.truth)
        rows.append(_row(k, err, torch.as_tensor(ev.miss), touch_s, select_s))
        per_trial.append([float(x) for x in err["e_agg"]])
        log(quiet, f"{policy}: touch {k}: E_agg {rows[-1]['e_agg']:.2f}")
    return {"per_touch": rows, "e_agg_trials": [list(x) for x in zip(*per_trial, strict=True)]}


def _seq(idx: Any, rigs: list[Any]) -> list[Any]:
    return [None] * len(rigs) if idx is None else list(idx.tolist())


def run(
    trials: int = 10,
    touches: int = 3,
    policies: tuple[str, ...] = ("info_gain", "random"),
    seed: int = 0,
    tool: str = "wrench",
    poker: str = "poker",
    candidates: int = 24,
    plot_dir: str | Path | None = None,
    quiet: bool = True,
    config: ScopeConfig | None = None,
) -> dict[str, Any]:
    """The several-touch evaluation (see the module doc): trial ``b`` is the rig of seed
    ``seed + b``; the same rigs for every policy."""
    from ..sim import TouchRig

    for p in policies:
        if p not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {p!r}")
    if int(touches) < 1:
        raise ValueError(f"touches must be >= 1, got {touches}")
    t0 = time.perf_counter()
    rigs = [
        TouchRig(tool=tool, poker=poker, seed=seed + b, n_candidates=candidates)
        for b in range(trials)
    ]
    log(quiet, f"built {trials} touch rigs in {time.perf_counter() - t0:.1f} s")
    out: dict[str, Any] = {
        "experiment": "touches",
        "trials": int(trials),
        "touches": int(touches),
        "seed": int(seed),
        "options": options(
            tool=tool,
            poker=poker,
            candidates=candidates,
            policies=list(policies),
            plot_dir=plot_dir,
            search=(config or ScopeConfig()).search is not None,
            chain_steps=(
                (config or ScopeConfig()).search.chain_steps
                if (config or ScopeConfig()).search is not None
                else 0
            ),
            threads=torch.get_num_threads(),
            rig_build_s=(time.perf_counter() - t0) / trials,
        ),
        "policies": {p: run_policy(rigs, touches, p, seed, config, quiet) for p in policies},
        "figures": {},
    }
    if plot_dir is not None:
        from ..viz import plot_touches

        Path(plot_dir).mkdir(parents=True, exist_ok=True)
        out["figures"]["touches"] = str(plot_touches(out, Path(plot_dir) / "touches.png"))
    return out


def format(res: dict[str, Any]) -> str:  # noqa: A001 - the experiments' common interface
    """Per policy and touch: E_agg +- s.e., per-object errors, right mode, misses, times."""
    lines = [
        f"SCOPE over {res['touches']} touches on the touch rig ({res['trials']} trials, seed "
        f"{res['seed']}, {res['options']['candidates']} candidates); mean +- standard error"
    ]
    for p, r in res["policies"].items():
        lines.append(f"policy {p}:")
        lines.append(
            "  k   E_agg          poker cm / deg     tool cm / deg      right mode  misses  "
            "touch s  select s"
        )
        for row in r["per_touch"]:
            pk, tl = row["poker"], row["tool"]
            lines.append(
                f"  {row['k']}  {row['e_agg']:5.2f} +- {row['e_agg_sem']:4.2f}   "
                f"{pk['trans_cm']:5.2f} / {pk['rot_deg']:5.1f}     "
                f"{tl['trans_cm']:5.2f} / {tl['rot_deg']:5.1f}      {row['right_mode']:5.2f}"
                f"      {row['miss_rate']:4.2f}    {row['touch_s']:5.2f}    {row['select_s']:5.2f}"
            )
    lines += [f"figure ({k}): {v}" for k, v in res.get("figures", {}).items()]
    return "\n".join(lines)


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``touches`` on an argparse ``subparsers``; returns its parser."""
    s = subparsers.add_parser(
        "touches",
        help="SCOPE with memory over several touches, next touch by information gain or random",
        description=__doc__,
        formatter_class=formatter(),
    )
    add_common(s)
    add_objects(s)
    s.add_argument("--touches", type=positive_int, default=3, help="touches per trial (K)")
    s.add_argument(
        "--policy",
        default="info_gain,random",
        help=f"comma-separated policies among {', '.join(POLICIES)}",
    )
    s.add_argument("--candidates", type=positive_int, default=24, help="candidate pokes per rig")
    s.add_argument("--plot", default=None, help="folder for the E_agg-per-touch figure")
    s.add_argument(
        "--no-search",
        action="store_true",
        help="without the several-touch pose search (ScopeConfig(search=None)): the pose "
        "particle filter's kept pairs are the result",
    )
    s.add_argument(
        "--chain-steps",
        type=int,
        default=None,
        help="steps of the search's posterior chains (PoseSearchConfig.chain_steps; default "
        f"{PoseSearchConfig().chain_steps}; 0: the search's best pairs are the result)",
    )
    s.set_defaults(func=_cmd)
    return s


def _cmd(args: argparse.Namespace) -> int:
    from .common import CLIError

    policies = tuple(p.strip() for p in args.policy.split(",") if p.strip())
    bad = [p for p in policies if p not in POLICIES]
    if bad or not policies:
        raise CLIError(f"--policy: choose among {', '.join(POLICIES)}, got {args.policy!r}")
    if args.chain_steps is not None and args.chain_steps < 0:
        raise CLIError(f"--chain-steps must be >= 0, got {args.chain_steps}")
    if args.no_search and args.chain_steps is not None:
        raise CLIError("--chain-steps needs the search: drop --no-search")
    config = None
    if args.no_search:
        config = ScopeConfig(search=None)
    elif args.chain_steps is not None:
        config = ScopeConfig(search=PoseSearchConfig(chain_steps=args.chain_steps))
    set_threads(args.threads)
    res = run(
        args.trials,
        args.touches,
        policies,
        args.seed,
        tool=args.tool,
        poker=args.poker,
        candidates=args.candidates,
        plot_dir=args.plot,
        quiet=args.quiet,
        config=config,
    )
    print(format(res))
    write_json(args.json, res)
    return 0

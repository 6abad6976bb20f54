"""Command ``scope-torch demo``: one trial of SCOPE with memory on the simulated touch rig.

Touch 1 is the rig's standard first poke. Every later touch is planned from the current belief
(``--planner belief``, the default: :func:`~scope_torch.planning.plan_touches`, 24 pokes aimed
at the tool surface where the belief places it; ``--planner fixed``: the rig's 24 fixed pokes,
aimed at the nominal grasp) and chosen among those by information gain
(:func:`~scope_torch.active.select_touch`), as ``scope-torch eval touches`` does for one trial.
It touches until the stop rule (:func:`~scope_torch.planning.touch_done`: the tool's posterior
sd of x and z at most MM mm and of theta at most DEG deg, ``--stop-sd``; only the several-touch
search's posterior counts) or the budget ``--touches``.

Per touch it prints the chosen poke (tip or shaft, its target on the tool surface and its
approach direction, both in the tool hand's E frame), hit or miss, both objects' estimates and
errors against the rig's hidden truth, the contact point's error, and both objects' posterior
spread. ``--out`` gets ``touches.png`` (a row per touch: the kept pose pairs of both objects in
their hand planes, the truth, the touch's poke), ``convergence.png`` (the last update's SCOPE
iterations: weighted median error, 2.5-97.5 % weighted quantiles shaded) and ``result.json``:
``{"experiment": "demo", "seed", "options": {"tool", "poker", "touches", "planner",
"candidates", "stop_sd": [MM, DEG] or null, "threads"}, "truth": {"poker"/"tool": {"T_ee_obj"
(4x4), "xzt" [x m, z m, theta rad] relative to the nominal grasp}}, "touches": [{"k", "poke":
{"source": "first" | "planned" | "fixed", "candidate" (the index among the touch's
candidates; null for the first poke), "candidates" (K), "part": "tip" | "shaft",
"target_ee" (m), "direction_ee" (unit), "axis_ee", "shaft_offset", "standoff", "travel" (m),
"p_hit" (planned: the belief's predicted hit probability; else null)}, "miss", "estimate":
{"poker"/"tool": {"T_ee_obj", "xzt"}}, "errors": {"poker"/"tool": {"trans_cm", "rot_deg"},
"e_agg", "contact_mm" (null for a miss)}, "spread": {"poker"/"tool": {"x_mm", "z_mm",
"theta_deg"}, "source": "posterior" | "kept pairs"}, "done", "time_s": {"plan", "select",
"scope"}}, ...], "stop": {"after", "reason": "spread" | "budget"}, "figures", "result" (the
last result's ``to_dict()``)}``. The poke of touch k (k >= 2) was planned from touch k-1's
belief: its ``target_ee`` lies on the tool surface under touch k-1's tool estimate.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

from .._paths import known_objects
from .args import formatter, positive_int

__all__ = ["PLANNERS", "STOP_SD", "add_parser"]

PLANNERS = ("belief", "fixed")
#: the default stop rule: the tool's posterior sd of x and z (mm) and of theta (deg)
STOP_SD = (2.0, 1.5)
#: pokes per planning call (the rig's fixed candidates are as many)
K = 24


def _stop_sd(text: str) -> tuple[float, float] | None:
    """argparse type of ``--stop-sd``: ``MM,DEG`` (two numbers >= 0) or ``none``."""
    if text.strip().lower() in ("none", "off"):
        return None
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 2 or not all(math.isfinite(x) and x >= 0 for x in v):
        raise argparse.ArgumentTypeError(
            f"must be MM,DEG (two numbers >= 0) or 'none', got {text!r}"
        )
    return v  # type: ignore[return-value]


def _xzt_text(v: Any) -> str:
    x, z, t = (float(a) for a in v)
    return f"x {x * 100:+6.2f} cm  z {z * 100:+6.2f} cm  theta {math.degrees(t):+6.1f} deg"


def _vec(v: Any, scale: float = 1.0, fmt: str = "+.3f") -> str:
    return "(" + ", ".join(f"{float(a) * scale:{fmt}}" for a in v) + ")"


def _lst(t: Any) -> Any:
    return t.detach().to("cpu").double().tolist()


def _poke_record(cand: Any, source: str, index: int | None, n: int) -> dict[str, Any]:
    p_hit = getattr(cand, "p_hit", None)
    return {
        "source": source,
        "candidate": index,
        "candidates": n,
        "part": cand.part,
        "target_ee": _lst(cand.target_ee),
        "direction_ee": _lst(cand.direction_ee),
        "axis_ee": _lst(cand.axis_ee),
        "shaft_offset": float(cand.shaft_offset),
        "standoff": float(cand.standoff),
        "travel": float(cand.travel),
        "p_hit": None if p_hit is None else float(p_hit),
    }


def _cmd_demo(args: argparse.Namespace) -> int:
    stop = (
        "no stop rule"
        if args.stop_sd is None
        else (f"stop at tool sd {args.stop_sd[0]:g} mm / {args.stop_sd[1]:g} deg")
    )
    # the first line before any work (torch's import, the rig, the kernels' load, the objects)
    print(
        f"SCOPE demo: up to {args.touches} touches, tool={args.tool}, poker={args.poker}, "
        f"seed={args.seed}, planner {args.planner}, {stop}; building the touch rig ...",
        flush=True,
    )
    import torch

    from .. import metrics, sim
    from ..active import select_touch
    from ..geometry import matrix_to_se2
    from ..planning import PlanningError, plan_touches, posterior_spread, touch_done
    from ..scope import Scope, ScopeConfig

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rig = sim.TouchRig(tool=args.tool, poker=args.poker, seed=args.seed, n_candidates=K)
    t_sim = time.perf_counter() - t0
    cfg = ScopeConfig()
    scope = Scope(cfg)
    gen = torch.Generator().manual_seed(args.seed)
    kind = "planned from the belief" if args.planner == "belief" else "the rig's fixed ones"
    print(
        f"  rig built in {t_sim:.1f} s; N_clp {cfg.n_clp}, N_opp {cfg.n_opp}, N_cs {cfg.n_cs}, "
        f"N_os {cfg.n_os} per touch; {K} candidate pokes per touch "
        f"({kind})",
        flush=True,
    )
    truth: dict[str, Any] = {}
    for k in ("poker", "tool"):
        T = rig.truth.T_ee_obj[k].to(torch.float64)
        xzt = matrix_to_se2(T @ torch.linalg.inv(getattr(rig, k).T_ee_obj_nominal.double()))
        truth[k] = {"T_ee_obj": _lst(T), "xzt": _lst(xzt)}
        print(f"  {k:5s} true      {_xzt_text(xzt)}")
    results, chosen, aimed, records = [], [], [], []
    result, reason = None, "budget"
    for touch in range(1, args.touches + 1):
        t_plan = t_sel = 0.0
        note = ""
        if result is None:
            cand, source, index, n = rig.first, "first", None, 1
            what = "the standard first poke"
        else:
            seed_k = args.seed * 1000 + touch  # as eval touches seeds its planning and choice
            t0 = time.perf_counter()
            cands, source = rig.candidates, "fixed"
            if args.planner == "belief":
                try:
                    cands, source = plan_touches(result, k=K, seed=seed_k), "planned"
                except PlanningError as e:  # no realisable planned poke: the fixed ones
                    note = f" (planning failed: {e}; the rig's fixed pokes instead)"
            t_plan = time.perf_counter() - t0
            t0 = time.perf_counter()
            index = int(select_touch(result, cands, seed=seed_k))
            t_sel = time.perf_counter() - t0
            cand, n = cands[index], len(cands)
            how = f"planned in {t_plan:.2f} s, " if source == "planned" else ""
            what = (
                f"{source} {cand.part} poke {index} of {n} ({how}chosen by information gain in "
                f"{t_sel:.2f} s){note}"
            )
        event = rig.touch(index if source == "fixed" else cand)
        t0 = time.perf_counter()
        result = scope.run(event, init=result, generator=gen)
        t_run = time.perf_counter() - t0
        # the tool pose the poke was aimed at: the nominal grasp, or the belief it was planned from
        nominal = torch.zeros(3, dtype=torch.float64)
        aimed.append(nominal if source != "planned" else results[-1].estimate_xzt()["tool"])
        results.append(result)
        chosen.append(cand)
        miss = bool(event.miss)
        err = metrics.pose_errors(result, rig.truth.T_ee_obj)
        print(f"touch {touch}: {what}: {'MISS' if miss else 'contact'}")
        print(
            f"  poke: target {_vec(cand.target_ee, 1000, '+.1f')} mm, approach "
            f"{_vec(cand.direction_ee)} (tool hand's E frame); standoff "
            f"{1000 * float(cand.standoff):.0f} mm, travel {1000 * float(cand.travel):.0f} mm"
        )
        est, T_est = result.estimate_xzt(), result.estimate()
        for k in ("poker", "tool"):
            print(
                f"  {k:5s} estimate  {_xzt_text(est[k])}   error "
                f"{err[k]['trans_cm']:.2f} cm, {err[k]['rot_deg']:.2f} deg"
            )
        c_err = None
        if not miss:
            c_err = float((result.contact_point() - event.truth.contact_point).norm()) * 1000
            print(f"  contact point error {c_err:.1f} mm")
        sd = posterior_spread(result)
        post = result.posterior is not None and bool(result.posterior.used)
        spread: dict[str, Any] = {
            k: {
                "x_mm": 1000 * float(sd[k][0]),
                "z_mm": 1000 * float(sd[k][1]),
                "theta_deg": math.degrees(float(sd[k][2])),
            }
            for k in ("poker", "tool")
        }
        spread["source"] = "posterior" if post else "kept pairs"
        print(
            "  sd ("
            + spread["source"]
            + "): "
            + "; ".join(
                f"{k} x {s['x_mm']:.1f} mm, z {s['z_mm']:.1f} mm, theta {s['theta_deg']:.1f} deg"
                for k, s in ((k, spread[k]) for k in ("tool", "poker"))
            )
        )
        print(
            f"  E_agg {float(err['e_agg']):.2f} (paper, one touch, real robot: 3.20); SCOPE "
            f"{t_run:.2f} s over {len(result.events)} touch(es)",
            flush=True,
        )
        done = args.stop_sd is not None and bool(
            touch_done(result, args.stop_sd[0] * 1e-3, math.radians(args.stop_sd[1]))
        )
        records.append(
            {
                "k": touch,
                "poke": _poke_record(cand, source, index, n),
                "miss": miss,
                "estimate": {
                    k: {"T_ee_obj": _lst(T_est[k]), "xzt": _lst(est[k])} for k in ("poker", "tool")
                },
                "errors": {
                    **{k: {m: float(err[k][m]) for m in ("trans_cm", "rot_deg")} for k in truth},
                    "e_agg": float(err["e_agg"]),
                    "contact_mm": c_err,
                },
                "spread": spread,
                "done": done,
                "time_s": {"plan": t_plan, "select": t_sel, "scope": t_run},
            }
        )
        if done:
            reason = "spread"
            if touch < args.touches:
                print(
                    f"stop: the tool's posterior sd is within {args.stop_sd[0]:g} mm / "
                    f"{args.stop_sd[1]:g} deg after touch {touch}",
                    flush=True,
                )
            break
    print("  drawing the figures ...", flush=True)
    from .. import viz  # matplotlib: imported when the figures are drawn

    p1 = viz.plot_touch_sequence(
        results, rig.truth.T_ee_obj, chosen, out / "touches.png", aimed_at=aimed
    )
    p2 = viz.plot_convergence(results[-1], rig.truth, out / "convergence.png")
    doc = {
        "experiment": "demo",
        "seed": args.seed,
        "options": {
            "tool": args.tool,
            "poker": args.poker,
            "touches": args.touches,
            "planner": args.planner,
            "candidates": K,
            "stop_sd": None if args.stop_sd is None else list(args.stop_sd),
            "threads": torch.get_num_threads(),
        },
        "truth": truth,
        "touches": records,
        "stop": {"after": len(records), "reason": reason},
        "figures": {"touches": str(p1), "convergence": str(p2)},
        "result": results[-1].to_dict(),
    }
    (out / "result.json").write_text(json.dumps(doc, indent=1))
    print(f"  figures: {p1}, {p2}; result: {out / 'result.json'}")
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``demo`` on an argparse ``subparsers``; returns its parser."""
    s = subparsers.add_parser(
        "demo",
        help="touches with memory on the simulated touch rig, each next one planned from the "
        "belief and chosen by information",
        description=__doc__,
        formatter_class=formatter(),
    )
    names = known_objects()
    s.add_argument("--out", default="out/demo", help="folder for figures and result JSON")
    s.add_argument("--seed", type=int, default=0, help="random seed (the rig and the estimator)")
    s.add_argument("--tool", choices=names, default="wrench", help="the tool arm's held object")
    s.add_argument("--poker", choices=names, default="poker", help="the poking arm's held object")
    s.add_argument(
        "--touches",
        type=positive_int,
        default=6,
        help="the touch budget: the first poke, then planned ones (fewer with the stop rule)",
    )
    s.add_argument(
        "--planner",
        choices=PLANNERS,
        default="belief",
        help="candidates of every later touch: planned from the belief (plan_touches) or the "
        "rig's fixed ones (aimed at the nominal grasp)",
    )
    s.add_argument(
        "--stop-sd",
        type=_stop_sd,
        default=",".join(f"{v:g}" for v in STOP_SD),
        metavar="MM,DEG",
        help="stop once the tool's posterior sd of x and z is <= MM mm and of theta <= DEG deg "
        "(touch_done; only the search's posterior counts, not the filter's kept pairs), or at "
        "--touches; 'none': always --touches",
    )
    s.set_defaults(func=_cmd_demo)
    return s

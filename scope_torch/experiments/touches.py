"""Experiment ``scope-torch eval touches``: SCOPE with memory over several touches, each next
touch chosen by a policy (information gain, random, or the evaluation-only oracle) among the
pokes of a planner (planned from the belief, or the rig's fixed ones), on the simulated touch
rig.

Each trial is one :class:`~scope_torch.sim.TouchRig` (hidden true grasps uniform in the
paper's box). Touch 1 is the rig's standard first poke. Every later touch is chosen among
candidates: ``--planner belief`` (the default) plans ``--candidates`` pokes from the current
belief (:func:`~scope_torch.planning.plan_touches`, batched over the trials); ``--planner
fixed`` uses the rig's K fixed candidates (aimed at the nominal grasp). The policy selects one
(:func:`~scope_torch.active.select_touch`, batched over the trials), and SCOPE continues from
the previous result with every touch so far (:meth:`~scope_torch.scope.Scope.run` with
``init=``), batched over the trials. Every policy sees the same rigs and the same first touch
(the rigs' touch streams are restarted per policy).

``oracle`` (evaluation only: it reads the rig's truth; nothing in the estimator, selector or
planner does): each candidate's stroke is run against the true grasps (the rig's own stroke
search), and among the hits it takes the one with the highest ``2 [rim and interior] +
[interior] + min(d / 3 cm, 1)``: ``rim`` the true contact normal within 20 deg of the grasp
plane, ``interior`` the true contact at least 2 mm from the tool's nearest edge
(:func:`~scope_torch.planning.edge_distance`), ``d`` its distance from the earlier true
contacts on the tool; ties (and a candidate set without a hit) go to the lower index.

Stopping (``--stop-sd MM,DEG``): a trial stops after the first touch whose tool posterior
spread (:func:`~scope_torch.planning.touch_done`: the sd of x and z at most MM mm, of theta at
most DEG deg) is below the threshold, or at the budget ``--touches``; its estimate is then
frozen (its later touches are still run with the batch but not used). Touches-to-threshold:
per trial the first touch after which the tool is within 5 mm and 3 deg of the truth.

``--reseed R`` re-estimates each trial's recorded touches with R other estimator seeds, in
:meth:`~scope_torch.scope.Scope.run_sequence`'s order (one generator per seed, touch after
touch, batched over the trials), and reports per touch the median over trials of the range of
E_agg over the seeds and the mean online-minus-re-estimated E_agg.

JSON: ``{"experiment", "seed", "trials", "touches", "options", "policies": {policy:
{"per_touch": [{"k", "e_agg", "e_agg_sem", "poker"/"tool": {"trans_cm", "trans_cm_sem",
"rot_deg", "rot_deg_sem"}, "right_mode", "miss_rate", "edge_hit_rate", "within_threshold",
"sd_tool": {"x_mm", "z_mm", "theta_deg"}, "touch_s", "select_s", "plan_s"}, ...],
"e_agg_trials": [[per-trial E_agg after each touch]], "touches_to_threshold": {"per_trial"
(null: not reached), "median" (null: reached by fewer than half), "reached"}, "stop" (with
--stop-sd): {"sd_mm", "sd_deg", "touches_used" per trial, "mean_touches", "e_agg",
"e_agg_sem"}, "reseed" (with --reseed): {"seeds", "per_touch": [{"k", "median_range",
"online_minus_reseed", "online_minus_reseed_sem"}]}}}, "figures"}``. ``right_mode``: the share
of trials whose tool estimate is within 1 cm and 5 deg of the truth; ``edge_hit_rate``: the
share of the touch's trials that hit within 2 mm of an edge (true contact); ``touch_s``:
SCOPE's wall time for that touch's update per trial (batched run divided by the trials);
``select_s``: the selection's per trial; ``plan_s``: the planning call's per trial (batched).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import torch

from ..active import POLICIES, CandidateSet, select_touch
from ..events import stack_events
from ..metrics import pose_errors
from ..planning import edge_distance, plan_touches, posterior_spread, touch_done
from ..pose_search import PoseSearchConfig
from ..scope import Scope, ScopeConfig
from .cluster import check_chunkable
from .common import (
    add_common,
    add_objects,
    command,
    formatter,
    log,
    options,
    positive_int,
)

__all__ = [
    "EVAL_POLICIES",
    "PLANNERS",
    "RIGHT_MODE",
    "THRESHOLD",
    "add_parser",
    "format",
    "oracle_choice",
    "run",
]

#: a trial is in the right mode when its tool estimate is this close (m, rad)
RIGHT_MODE = (0.01, math.radians(5.0))
#: touches-to-threshold: the tool within this (m, rad)
THRESHOLD = (0.005, math.radians(3.0))
#: the selector's policies and the evaluation-only oracle
EVAL_POLICIES = (*POLICIES, "oracle")
PLANNERS = ("belief", "fixed")
#: the oracle's and the edge-hit statistic's geometry: rim (normal within this of the grasp
#: plane) and interior (the true contact this far from an edge, m)
ORACLE_RIM = math.radians(20.0)
EDGE_MARGIN = 0.002


def _sem(x: torch.Tensor) -> float:
    return float(x.std() / math.sqrt(x.numel())) if x.numel() > 1 else 0.0


def _row(
    k: int,
    err: dict[str, Any],
    miss: torch.Tensor,
    touch_s: float,
    select_s: float,
    plan_s: float = 0.0,
    edge: torch.Tensor | None = None,
    sd_tool: torch.Tensor | None = None,
):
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
        "edge_hit_rate": float(edge.double().mean()) if edge is not None else 0.0,
        "within_threshold": float(_within(err).double().mean()),
        "touch_s": touch_s,
        "select_s": select_s,
        "plan_s": plan_s,
    }
    if sd_tool is not None:
        m = sd_tool.double().reshape(-1, 3).mean(0)
        row["sd_tool"] = {
            "x_mm": float(m[0] * 1e3),
            "z_mm": float(m[1] * 1e3),
            "theta_deg": math.degrees(float(m[2])),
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


def _within(err: dict[str, Any]) -> torch.Tensor:
    return (err["tool"]["trans_cm"] <= THRESHOLD[0] * 100) & (
        err["tool"]["rot_deg"] <= math.degrees(THRESHOLD[1])
    )


def _true_geometry(rigs: list[Any], ev: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per trial of a stacked touch (evaluation only: the rig's record of the truth): whether
    it hit, the true contact on the tool (object frame) and whether it lies at an edge."""
    infos = ev.info.get("events") if isinstance(ev.info.get("events"), list) else None
    hit = ~torch.as_tensor(ev.miss).reshape(-1)
    if infos is None:  # one shared info: every trial recorded the same keys at the top
        infos = [ev.info] * len(rigs)
    pts = torch.tensor(
        [i.get("contact_point_tool", [math.nan] * 3) for i in infos], dtype=torch.float64
    )
    tool = rigs[0].tool
    e = edge_distance(tool).to(torch.float64)
    j = torch.cdist(pts.nan_to_num(1e3), tool.surface_points.to(torch.float64)).argmin(-1)
    edge = hit & (e[j] < EDGE_MARGIN)
    return hit, pts, edge


def oracle_choice(rigs: list[Any], cands: list[Any], prev: list[list[torch.Tensor]]) -> list[int]:
    """The oracle's choice per trial (evaluation only; the rule in the module doc): the
    candidates' strokes against the true grasps, batched over trials x candidates."""
    from ..stroke import stroke_contact

    path = torch.stack([c.T_world_ee_path for c in cands])  # (B, K, P, 4, 4)
    T_po = torch.stack([r.truth.T_ee_obj["poker"] for r in rigs])[:, None]
    T_to = torch.stack([r.truth.T_ee_obj["tool"] for r in rigs])[:, None]
    T_wt = torch.stack([r.T_world_ee_tool for r in rigs])[:, None]
    tool = rigs[0].tool
    sc = stroke_contact(rigs[0].poker, tool, path, T_po, T_wt, T_to, substeps=2, n_bisect=8)
    # the contact normal in the tool's object frame, and the grasp plane's normal (y of E)
    R_wo = (T_wt @ T_to)[..., :3, :3]
    n_o = (R_wo.transpose(-1, -2) @ sc.normal[..., None])[..., 0]
    y_o = T_to[..., :3, :3].transpose(-1, -2)[..., :, 1]  # E's y in the object frame
    rim = (n_o * y_o).sum(-1).abs() <= math.sin(ORACLE_RIM)
    e = edge_distance(tool).to(torch.float64)
    j = torch.cdist(sc.contact_tool, tool.surface_points.to(torch.float64)).argmin(-1)
    interior = e[j] >= EDGE_MARGIN
    K = path.shape[1]
    d = torch.full((len(rigs), K), 0.03, dtype=torch.float64)
    for b, p in enumerate(prev):  # the trials' earlier contacts (a few per trial)
        if p:
            d[b] = torch.cdist(sc.contact_tool[b], torch.stack(p)).amin(-1).clamp(max=0.03)
    score = 2.0 * (rim & interior) + 1.0 * interior + d / 0.03
    score = torch.where(sc.hit, score, torch.full_like(score, -1.0))
    return [int(i) for i in score.argmax(-1)]


def run_policy(
    rigs: list[Any],
    touches: int,
    policy: str,
    seed: int,
    config: ScopeConfig | None = None,
    quiet: bool = True,
    planner: str = "belief",
    candidates: int = 24,
    stop_sd: tuple[float, float] | None = None,
    reseed: int = 0,
) -> dict[str, Any]:
    """One policy on the given rigs (their touch streams restarted): rows per touch."""
    for rig in rigs:
        rig.restart()  # every policy gets the same first touch, forces and noise
    scope = Scope(config or ScopeConfig())
    gen = torch.Generator().manual_seed(int(seed))
    fixed = [rig.candidates for rig in rigs]
    rows, per_trial, within, events = [], [], [], []
    prev: list[list[torch.Tensor]] = [[] for _ in rigs]
    B = len(rigs)
    stopped = torch.zeros(B, dtype=torch.bool)
    used = torch.full((B,), touches, dtype=torch.long)
    e_stop = torch.zeros(B, dtype=torch.float64)
    result = None
    for k in range(1, touches + 1):
        select_s = plan_s = 0.0
        chosen: list[Any] = [None] * B
        if k > 1:
            t0 = time.perf_counter()
            if planner == "belief":
                cands = plan_touches(result, k=candidates, seed=seed * 1000 + k)
            else:
                cands = fixed
            plan_s = (time.perf_counter() - t0) / B
            t0 = time.perf_counter()
            if policy == "oracle":
                idx = oracle_choice(rigs, cands, prev)
            else:
                idx = select_touch(
                    result, CandidateSet.stack(cands), policy=policy, seed=seed * 1000 + k
                ).tolist()
            select_s = (time.perf_counter() - t0) / B
            chosen = [
                c[int(i)] if planner == "belief" else int(i)
                for c, i in zip(cands, idx, strict=True)
            ]
        ev = stack_events([rig.touch(c) for rig, c in zip(rigs, chosen, strict=True)])
        events.append(ev)
        t1 = time.perf_counter()
        result = scope.run(ev, init=result, generator=gen)
        touch_s = (time.perf_counter() - t1) / B
        err = pose_errors(result, ev.truth)
        hit, pts, edge = _true_geometry(rigs, ev)
        for b in torch.nonzero(hit)[:, 0].tolist():
            prev[b].append(pts[b])
        sd_tool = posterior_spread(result)["tool"]
        rows.append(
            _row(k, err, torch.as_tensor(ev.miss), touch_s, select_s, plan_s, edge, sd_tool)
        )
        e_k = err["e_agg"].double().reshape(-1)
        per_trial.append([float(x) for x in e_k])
        within.append(_within(err).reshape(-1))
        if stop_sd is not None:
            done = touch_done(result, stop_sd[0] * 1e-3, math.radians(stop_sd[1]), touches)
            new = done.reshape(-1) & ~stopped
            used[new] = k
            e_stop[new] = e_k[new]
            stopped |= new
        log(quiet, f"{policy}: touch {k}: E_agg {rows[-1]['e_agg']:.2f}")
    W = torch.stack(within, 1)  # (B, touches)
    first = torch.where(W.any(1), W.to(torch.uint8).argmax(1) + 1, torch.zeros(B, dtype=torch.long))
    ttt = [int(x) if x > 0 else None for x in first.tolist()]
    reached = sorted(x for x in ttt if x is not None)
    med = None
    if 2 * len(reached) >= B and reached:
        # the median over all trials, the unreached ones counting as beyond the budget
        allv = sorted([x for x in reached] + [touches + 1] * (B - len(reached)))
        med = float(allv[(B - 1) // 2]) if B % 2 else 0.5 * (allv[B // 2 - 1] + allv[B // 2])
    out: dict[str, Any] = {
        "per_touch": rows,
        "e_agg_trials": [list(x) for x in zip(*per_trial, strict=True)],
        "touches_to_threshold": {"per_trial": ttt, "median": med, "reached": len(reached) / B},
    }
    if stop_sd is not None:
        out["stop"] = {
            "sd_mm": stop_sd[0],
            "sd_deg": stop_sd[1],
            "touches_used": used.tolist(),
            "mean_touches": float(used.double().mean()),
            "e_agg": float(e_stop.mean()),
            "e_agg_sem": _sem(e_stop),
        }
    if reseed:
        out["reseed"] = _reseed(scope, events, per_trial, int(reseed), seed)
    return out


def _reseed(
    scope: Scope, events: list[Any], online: list[list[float]], R: int, seed: int
) -> dict[str, Any]:
    """The recorded touches re-estimated with R other seeds (run_sequence's order: one
    generator per seed, one update per touch, batched over the trials)."""
    E = []
    for r in range(R):
        g = torch.Generator().manual_seed(int(seed) * 7919 + 1 + r)
        res, per = None, []
        for ev in events:  # the touches in order, as run_sequence runs them
            res = scope.run(ev, init=res, generator=g)
            per.append(pose_errors(res, ev.truth)["e_agg"].double().reshape(-1))
        E.append(torch.stack(per, 0))  # (touches, B)
    E = torch.stack(E, 0)  # (R, touches, B)
    on = torch.tensor(online, dtype=torch.float64)  # (touches, B)
    rng = E.amax(0) - E.amin(0)
    diff = on - E.mean(0)
    rows = [
        {
            "k": k + 1,
            "median_range": float(rng[k].median()),
            "online_minus_reseed": float(diff[k].mean()),
            "online_minus_reseed_sem": _sem(diff[k]),
        }
        for k in range(E.shape[1])
    ]
    return {"seeds": R, "per_touch": rows}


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
    planner: str = "belief",
    stop_sd: tuple[float, float] | None = None,
    reseed: int = 0,
) -> dict[str, Any]:
    """The several-touch evaluation (see the module doc): trial ``b`` is the rig of seed
    ``seed + b``; the same rigs for every policy."""
    from ..sim.touch_rig import build_touch_rigs

    for p in policies:
        if p not in EVAL_POLICIES:
            raise ValueError(f"policy must be one of {EVAL_POLICIES}, got {p!r}")
    if planner not in PLANNERS:
        raise ValueError(f"planner must be one of {PLANNERS}, got {planner!r}")
    if int(touches) < 1:
        raise ValueError(f"touches must be >= 1, got {touches}")
    if int(reseed) < 0:
        raise ValueError(f"reseed must be >= 0, got {reseed}")
    if stop_sd is not None and not (len(stop_sd) == 2 and min(stop_sd) >= 0):
        raise ValueError(f"stop_sd must be (mm >= 0, deg >= 0), got {stop_sd!r}")
    t0 = time.perf_counter()
    rigs = build_touch_rigs(
        range(seed, seed + trials), tool, poker, quiet=quiet, n_candidates=candidates
    )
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
            planner=planner,
            stop_sd=list(stop_sd) if stop_sd is not None else None,
            reseed=int(reseed),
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
        "policies": {
            p: run_policy(
                rigs, touches, p, seed, config, quiet, planner, candidates, stop_sd, reseed
            )
            for p in policies
        },
        "figures": {},
    }
    if plot_dir is not None:
        from ..viz import plot_touches

        Path(plot_dir).mkdir(parents=True, exist_ok=True)
        out["figures"]["touches"] = str(plot_touches(out, Path(plot_dir) / "touches.png"))
    return out


def format(res: dict[str, Any]) -> str:  # noqa: A001 - the experiments' common interface
    """Per policy and touch: E_agg +- s.e., per-object errors, right mode, misses, edge hits,
    the tool's spread, times; touches-to-threshold, the stop rule and the reseeding."""
    o = res["options"]
    lines = [
        f"SCOPE over {res['touches']} touches on the touch rig ({res['trials']} trials, seed "
        f"{res['seed']}, {o['candidates']} candidates, planner {o.get('planner', 'fixed')}); "
        "mean +- standard error"
    ]
    for p, r in res["policies"].items():
        lines.append(f"policy {p}:")
        lines.append(
            "  k   E_agg          poker cm / deg     tool cm / deg      right mode  misses  edges  "
            "tool sd mm/mm/deg   touch s  select s  plan s"
        )
        for row in r["per_touch"]:
            pk, tl = row["poker"], row["tool"]
            sd = row.get("sd_tool", {"x_mm": 0.0, "z_mm": 0.0, "theta_deg": 0.0})
            lines.append(
                f"  {row['k']}  {row['e_agg']:5.2f} +- {row['e_agg_sem']:4.2f}   "
                f"{pk['trans_cm']:5.2f} / {pk['rot_deg']:5.1f}     "
                f"{tl['trans_cm']:5.2f} / {tl['rot_deg']:5.1f}      {row['right_mode']:4.2f}"
                f"        {row['miss_rate']:4.2f}   {row.get('edge_hit_rate', 0.0):4.2f}   "
                f"{sd['x_mm']:4.1f}/{sd['z_mm']:4.1f}/{sd['theta_deg']:4.1f}      "
                f"{row['touch_s']:5.2f}    {row['select_s']:5.2f}    {row.get('plan_s', 0.0):5.2f}"
            )
        t = r.get("touches_to_threshold")
        if t is not None:
            med = "not reached by half" if t["median"] is None else f"{t['median']:g}"
            lines.append(
                f"  touches to 5 mm / 3 deg: median {med}, reached by {100 * t['reached']:.0f}%"
            )
        if "stop" in r:
            st = r["stop"]
            lines.append(
                f"  stop at tool sd {st['sd_mm']:g} mm / {st['sd_deg']:g} deg: "
                f"{st['mean_touches']:.2f} touches, E_agg {st['e_agg']:.2f} +- "
                f"{st['e_agg_sem']:.2f}"
            )
        if "reseed" in r:
            rs = r["reseed"]
            lines.append(f"  reseeded x {rs['seeds']}: k  median range  online - reseeded")
            for row in rs["per_touch"]:
                lines.append(
                    f"    {row['k']}  {row['median_range']:5.2f}   "
                    f"{row['online_minus_reseed']:+5.2f} +- {row['online_minus_reseed_sem']:4.2f}"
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
    s.add_argument("--touches", type=positive_int, default=3, help="touches per trial (the budget)")
    s.add_argument(
        "--policy",
        default="info_gain,random",
        help=f"comma-separated policies among {', '.join(EVAL_POLICIES)} (oracle: evaluation "
        "only, reads the rig's truth)",
    )
    s.add_argument(
        "--planner",
        choices=PLANNERS,
        default="belief",
        help="candidates of every later touch: planned from the belief (plan_touches) or the "
        "rig's fixed ones (aimed at the nominal grasp)",
    )
    s.add_argument(
        "--candidates", type=positive_int, default=24, help="candidate pokes per touch (K)"
    )
    s.add_argument(
        "--stop-sd",
        default=None,
        help="MM,DEG: a trial stops once the tool's posterior sd of x and z is <= MM mm and of "
        "theta <= DEG deg (or at --touches)",
    )
    s.add_argument(
        "--reseed",
        type=int,
        default=0,
        help="re-estimate each trial's touches with R other estimator seeds (run_sequence's "
        "order) and report the spread of E_agg",
    )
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
    bad = [p for p in policies if p not in EVAL_POLICIES]
    if bad or not policies:
        raise CLIError(f"--policy: choose among {', '.join(EVAL_POLICIES)}, got {args.policy!r}")
    stop_sd = None
    if args.stop_sd is not None:
        try:
            stop_sd = tuple(float(x) for x in args.stop_sd.split(","))
        except ValueError:
            stop_sd = ()
        if len(stop_sd) != 2 or min(stop_sd) < 0:
            raise CLIError(f"--stop-sd must be MM,DEG (two numbers >= 0), got {args.stop_sd!r}")
    if args.reseed < 0:
        raise CLIError(f"--reseed must be >= 0, got {args.reseed}")
    if args.chain_steps is not None and args.chain_steps < 0:
        raise CLIError(f"--chain-steps must be >= 0, got {args.chain_steps}")
    if args.no_search and args.chain_steps is not None:
        raise CLIError("--chain-steps needs the search: drop --no-search")
    config = None
    if args.no_search:
        config = ScopeConfig(search=None)
    elif args.chain_steps is not None:
        config = ScopeConfig(search=PoseSearchConfig(chain_steps=args.chain_steps))
    check_chunkable(args, plot=args.plot, reseed=args.reseed)  # --ray / --chunk: .cluster
    kw = dict(
        trials=args.trials,
        touches=args.touches,
        policies=policies,
        seed=args.seed,
        tool=args.tool,
        poker=args.poker,
        candidates=args.candidates,
        plot_dir=args.plot,
        quiet=args.quiet,
        config=config,
        planner=args.planner,
        stop_sd=stop_sd,
        reseed=args.reseed,
    )
    return command(args, sys.modules[__name__], kw)

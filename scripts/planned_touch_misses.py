"""Why planned touches miss (evaluation only: reads the rigs' truth).

Runs ``scope-torch eval touches``'s loop (``experiments.touches.run_policy``, the same rigs,
seeds and calls as ``scope-torch eval touches --trials N --touches T --seed S --policy P
--planner belief``) and records, per trial and touch, what the executed poke did against the
true grasps, and for each planned poke why it hit or missed:

* ``line``: the chosen poke's line (its direction and hand rotation) from 8 cm before its
  target to 8 cm past it, run against the true grasps (``stroke.line_contact``, 1 mm steps):
  ``line_hit`` and ``d_true`` (m past the target where the true tool is first met);
* a miss is then ``aim`` (the line never meets the true tool: the target is off it by more
  than the stroke covers sideways), ``travel`` (the true tool is met past the commanded
  travel), ``before`` (met before the commanded start) or ``sensing`` (the stroke met the true
  tool but the force test did not detect it);
* ``target_sdf``: the aimed point (the belief mean's tool surface) in the true tool's SDF (m);
* per planning call: the share of the K candidates whose commanded stroke hits the truth, and
  whose long line does; the planner's realisable count and repeats.

Usage::

    PYTHONPATH=. python scripts/planned_touch_misses.py --trials 20 --touches 2 --seed 38000 \
        --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys

import torch

from scope_torch import geometry as geo
from scope_torch.experiments import touches as tx
from scope_torch.planning import TouchCandidates
from scope_torch.sim.touch_rig import TouchRig, build_touch_rigs
from scope_torch.stroke import line_contact

LONG = 0.08


def _line(rig: TouchRig, c: TouchCandidates) -> dict[str, torch.Tensor]:
    """The candidates' (batched ``c``) long lines against the rig's truth."""
    path = c.T_world_ee_path.to(torch.float64)
    if path.dim() == 3:
        path = path[None]
        standoff = c.standoff.reshape(1)
    else:
        standoff = c.standoff
    d = path[:, -1, :3, 3] - path[:, 0, :3, 3]
    d = d / d.norm(dim=-1, keepdim=True)
    T0 = path[:, 0].clone()
    T0[:, :3, 3] += standoff.to(torch.float64)[:, None] * d  # the pose at the target
    A, E = T0.clone(), T0.clone()
    A[:, :3, 3] -= LONG * d
    E[:, :3, 3] += LONG * d
    t = rig.truth.T_ee_obj
    sc = line_contact(
        rig.poker,
        rig.tool,
        A,
        E,
        t["poker"],
        rig.T_world_ee_tool,
        t["tool"],
        step=0.001,
        n_bisect=10,
    )
    return {"hit": sc.hit, "d": -LONG + sc.s.to(torch.float64) * 2 * LONG, "gap": sc.distance}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--touches", type=int, default=2)
    ap.add_argument("--seed", type=int, default=38000)
    ap.add_argument("--policy", default="info_gain")
    ap.add_argument("--candidates", type=int, default=24)
    ap.add_argument("--json", required=True)
    ap.add_argument(
        "--plan-options",
        default="{}",
        help="PlanConfig fields for every planning call, a JSON object (e.g. a variant)",
    )
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    plan_opts = {
        k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(a.plan_options).items()
    }
    rigs = build_touch_rigs(
        range(a.seed, a.seed + a.trials), "wrench", "poker", quiet=True, n_candidates=a.candidates
    )
    by_id = {id(r): b for b, r in enumerate(rigs)}
    records: list[dict] = []
    calls: list[dict] = []
    orig_touch = TouchRig.touch
    orig_plan = tx.plan_touches

    def touch(self, i=None):
        ev = orig_touch(self, i)
        b = by_id.get(id(self))
        rec = {
            "trial": b,
            "touch": int(ev.info["touch"]) + 1,
            "miss": bool(torch.as_tensor(ev.miss).reshape(-1)[0]),
            "geom_miss": bool(ev.info["miss"]),
            "contact_at_start": bool(ev.info["contact_at_start"]),
            "gripper_overlap": bool(ev.info.get("gripper_overlap", False)),
        }
        if isinstance(i, TouchCandidates):
            ln = _line(self, i)
            t = self.truth.T_ee_obj["tool"]
            x_o = geo.transform_points(geo.invert(t), i.target_ee[None].to(torch.float64))
            sd, _ = self.tool.sdf(x_o.to(self.tool.surface_points.dtype), compute_grad=False)
            rec.update(
                part=i.part,
                standoff=float(i.standoff),
                travel=float(i.travel),
                p_hit=float(i.p_hit),
                realisable=int(i.info.get("realisable", -1)),
                repeated=int(i.info.get("repeated", -1)),
                line_hit=bool(ln["hit"][0]),
                d_true=float(ln["d"][0]) if bool(ln["hit"][0]) else None,
                line_gap=float(ln["gap"][0]),
                target_sdf=float(sd.reshape(-1)[0]),
            )
            if not rec["geom_miss"]:
                why = "sensing" if rec["miss"] else "hit"
            elif not rec["line_hit"]:
                why = "aim"
            elif rec["d_true"] > rec["travel"]:
                why = "travel"
            elif rec["d_true"] < -rec["standoff"]:
                why = "before"
            else:
                why = "other"
            rec["why"] = why
        records.append(rec)
        return ev

    def plan(result, k=24, seed=None, **kw):
        cands = orig_plan(result, k=k, seed=seed, **{**plan_opts, **kw})
        for b, c in enumerate(cands):
            ln = _line(rigs[b], c)
            executed = []
            for j in range(len(c)):  # evaluation only: the truth's stroke per candidate
                from scope_torch.stroke import stroke_contact

                t = rigs[b].truth.T_ee_obj
                sc = stroke_contact(
                    rigs[b].poker,
                    rigs[b].tool,
                    c.T_world_ee_path[j][None],
                    t["poker"],
                    rigs[b].T_world_ee_tool,
                    t["tool"],
                )
                executed.append(bool(sc.hit[0]))
            travel_ok = ln["hit"] & (ln["d"] <= c.travel) & (ln["d"] >= -c.standoff)
            calls.append(
                {
                    "trial": b,
                    "touch": len(result.events) + 1,
                    "stroke_hits": sum(executed) / len(c),
                    "line_hits": float(ln["hit"].double().mean()),
                    "line_hits_within_stroke": float(travel_ok.double().mean()),
                    "realisable": int(c.info.get("realisable", -1)),
                    "repeated": int(c.info.get("repeated", -1)),
                    "p_hit_mean": float(c.p_hit.mean()),
                }
            )
        return cands

    TouchRig.touch = touch
    tx.plan_touches = plan
    try:
        out = tx.run_policy(rigs, a.touches, a.policy, a.seed, None, True, "belief", a.candidates)
    finally:
        TouchRig.touch = orig_touch
        tx.plan_touches = orig_plan
    # per touch: the miss reasons of the planned pokes
    summary = {}
    for k in range(2, a.touches + 1):
        rk = [r for r in records if r["touch"] == k and "why" in r]
        whys = {}
        for r in rk:
            whys[r["why"]] = whys.get(r["why"], 0) + 1
        ck = [c for c in calls if c["touch"] == k]
        summary[k] = {
            "misses": sum(r["miss"] for r in rk),
            "n": len(rk),
            "why": whys,
            "stroke_hits_mean": sum(c["stroke_hits"] for c in ck) / max(len(ck), 1),
            "line_hits_mean": sum(c["line_hits"] for c in ck) / max(len(ck), 1),
            "realisable_mean": sum(c["realisable"] for c in ck) / max(len(ck), 1),
        }
    res = {
        "seed": a.seed,
        "trials": a.trials,
        "touches": a.touches,
        "policy": a.policy,
        "plan_options": plan_opts,
        "run": out,
        "records": records,
        "calls": calls,
        "summary": summary,
    }
    with open(a.json, "w") as f:
        json.dump(res, f, indent=1)
    for k, s in summary.items():
        e = out["per_touch"][k - 1]
        print(
            f"touch {k}: misses {s['misses']}/{s['n']} why {s['why']}; candidates' strokes hit "
            f"the truth {s['stroke_hits_mean']:.2f}, lines {s['line_hits_mean']:.2f}; "
            f"realisable {s['realisable_mean']:.1f}; E_agg {e['e_agg']:.2f} +- {e['e_agg_sem']:.2f}"
        )
    print("E_agg after touch 1:", round(out["per_touch"][0]["e_agg"], 2), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Record several-touch sequences once, then re-estimate them with other estimator settings.

Evaluation code (it reads the rigs' truth). ``record`` builds ``--rigs`` touch rigs, runs the
shipped estimator online over ``--touches`` touches (the rig's first poke, then info_gain among
the rig's fixed candidates, batched over the rigs) and saves the touch events with torch.save.
``run`` re-estimates those same touches online (``Scope.run(event, init=previous)`` per
touch) with the given pose-search chain settings and estimator seed, and writes E_agg per
touch and rig, the posterior spread and the time per update as JSON. Paired comparisons of
settings on the same touches (docs/multitouch.md, "Many short chains") come from two ``run``s.

    .venv/bin/python scripts/reestimate_touches.py record --rigs 40 --seed 37000 --out ev.pt
    .venv/bin/python scripts/reestimate_touches.py run --events ev.pt --chains 48 --steps 100 \\
        --seed 1 --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import torch

import scope_torch as st
from scope_torch.active import CandidateSet, select_touch
from scope_torch.events import stack_events
from scope_torch.metrics import pose_errors
from scope_torch.pose_search import PoseSearchConfig


def record(a: argparse.Namespace) -> None:
    from scope_torch.sim.touch_rig import build_touch_rigs

    rigs = build_touch_rigs(range(a.seed, a.seed + a.rigs), "wrench", "poker")
    sc, gen = st.Scope(), torch.Generator().manual_seed(a.seed)
    cands = CandidateSet.stack([r.candidates for r in rigs])
    events, result, idx = [], None, None
    for k in range(1, a.touches + 1):
        if k > 1:
            idx = select_touch(result, cands, policy="info_gain", seed=a.seed * 1000 + k)
        seq = [None] * a.rigs if idx is None else [int(i) for i in idx.tolist()]
        ev = stack_events([r.touch(i) for r, i in zip(rigs, seq, strict=True)])
        events.append(ev)
        result = sc.run(ev, init=result, generator=gen)
        e = float(pose_errors(result, ev.truth)["e_agg"].double().mean())
        print(f"touch {k}: E_agg {e:.2f}", file=sys.stderr, flush=True)
    torch.save(events, a.out)


def run(a: argparse.Namespace) -> None:
    events = torch.load(a.events, weights_only=False)
    search = PoseSearchConfig(chains=a.chains, chain_steps=a.steps)
    sc, gen = st.Scope(st.ScopeConfig(search=search)), torch.Generator().manual_seed(a.seed)
    out = {"chains": a.chains, "steps": a.steps, "seed": a.seed, "e_agg": [], "t": []}
    out["sd_tool"] = []
    res = None
    for k, ev in enumerate(events):
        t = time.perf_counter()
        res = sc.run(ev, init=res, generator=gen)
        out["t"].append(time.perf_counter() - t)
        out["e_agg"].append(pose_errors(res, ev.truth)["e_agg"].double().tolist())
        if res.posterior is not None:
            out["sd_tool"].append(res.posterior.sd["tool"].double().tolist())
        m = sum(out["e_agg"][-1]) / len(out["e_agg"][-1])
        print(f"touch {k + 1}: E_agg {m:.2f} ({out['t'][-1]:.1f} s)", file=sys.stderr, flush=True)
    with open(a.json, "w") as f:
        json.dump(out, f)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("--rigs", type=int, default=40)
    r.add_argument("--seed", type=int, default=37000)
    r.add_argument("--touches", type=int, default=6)
    r.add_argument("--out", required=True)
    u = sub.add_parser("run")
    u.add_argument("--events", required=True)
    u.add_argument("--chains", type=int, default=12)
    u.add_argument("--steps", type=int, default=400)
    u.add_argument("--seed", type=int, default=1)
    u.add_argument("--json", required=True)
    a = ap.parse_args()
    torch.set_num_threads(1)
    (record if a.cmd == "record" else run)(a)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

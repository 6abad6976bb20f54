"""What stops the several-touch estimate from converging (issue 23, docs/multitouch.md).

Evaluation code: it reads the rigs' truth. For ``--rigs`` fresh touch rigs it records one
online run of ``--touches`` touches (the rig's first poke, then info_gain among the rig's fixed
candidates, batched over the rigs as ``scope-torch eval touches`` does), then measures, at
``--at`` touches (default 3 and 6):

* the inference's Monte Carlo error: the same touches re-estimated with ``--reseeds`` other
  estimator seeds (``Scope.run_sequence``), per rig the range of E_agg over the seeds;
* online against ``run_sequence``: the online E_agg against the reseeds' mean;
* the objective's limit against the search's: the summed score ``S`` (joint contact of every
  hit, the misses' free space) at the true pose pair against ``S`` at the estimate and the
  posterior samples' median; ``truth_rank``: the share of samples that score better than
  the truth;
* per touch, ``L_J`` at the truth, with the touch's kind (tip or shaft contact; an edge: the
  tool's mesh normals within 1.5 mm of the true contact spread over more than 30 deg).

    .venv/bin/python scripts/diagnose_convergence.py --rigs 20 --seed 33000 --json out.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np
import torch

import scope_torch as st
from scope_torch.active import CandidateSet, select_touch
from scope_torch.contact_model import joint_contact
from scope_torch.events import stack_events
from scope_torch.metrics import pose_errors
from scope_torch.pose_search import PoseSearchConfig


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def summed_score(sc: st.Scope, events, T_p: torch.Tensor, T_t: torch.Tensor):
    """``(S (B, N), joint_contact's terms per touch (B, K, N))`` of the pairs
    ``(T_p[:, i], T_t[:, i])``."""
    c, s = sc.config, sc.config.search
    ev = sc._stack_touches(events)
    K, (B, N) = len(events), T_p.shape[:2]
    Tk = {
        "poker": T_p.unsqueeze(1).expand(B, K, N, 4, 4),
        "tool": T_t.unsqueeze(1).expand(B, K, N, 4, 4),
    }
    jc = joint_contact(
        ev,
        Tk["poker"],
        Tk["tool"],
        c.mu,
        c.n_f,
        s.gap_sigma,
        s.tangency_sigma,
        (s.force_sigma, s.lever_sigma),
        pairwise=True,
        normals=s.normals,
    )
    j = jc["L_J"]
    miss = torch.as_tensor(ev.miss).expand(B, K)
    S = torch.where(~miss[..., None], j, torch.zeros_like(j)).sum(1)
    if bool(miss.any()):
        pen = sc._penetration_clusters(events[0].poker.object, T_p.dtype)
        S = S + c.eta_miss * sc._free_space(ev, Tk, miss, pen, pairwise=True)
    return S, jc


def edge_hit(mesh, point_obj: np.ndarray, radius: float = 0.0015, spread_deg: float = 30.0):
    """Whether the tool mesh's faces within ``radius`` of the point (object frame) have
    normals more than ``spread_deg`` apart (an edge or corner)."""
    import trimesh

    tri = mesh.triangles
    cp = trimesh.triangles.closest_point(tri, np.repeat(point_obj[None], len(tri), 0))
    n = mesh.face_normals[np.linalg.norm(cp - point_obj, axis=1) < radius]
    return len(n) > 1 and float((n @ n.T).min()) < math.cos(math.radians(spread_deg))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rigs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=33000)
    ap.add_argument("--touches", type=int, default=6)
    ap.add_argument("--at", default="3,6")
    ap.add_argument("--reseeds", type=int, default=4)
    ap.add_argument("--tool", default="wrench")
    ap.add_argument("--json", default=None)
    ap.add_argument("--normals", default="tool", help="PoseSearchConfig.normals")
    ap.add_argument("--chains", type=int, default=None, help="PoseSearchConfig.chains")
    ap.add_argument("--chain-steps", type=int, default=None, help="PoseSearchConfig.chain_steps")
    a = ap.parse_args()
    at = [int(x) for x in a.at.split(",")]
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    rigs = [st.sim.TouchRig(tool=a.tool, poker="poker", seed=a.seed + b) for b in range(a.rigs)]
    log(f"built {a.rigs} rigs in {time.perf_counter() - t0:.0f} s")
    kw = {"normals": a.normals}
    if a.chains is not None:
        kw["chains"] = a.chains
    if a.chain_steps is not None:
        kw["chain_steps"] = a.chain_steps
    sc = st.Scope(st.ScopeConfig(search=PoseSearchConfig(**kw)))
    gen = torch.Generator().manual_seed(a.seed)
    cands = CandidateSet.stack([r.candidates for r in rigs])
    events, online, misses, result, idx = [], [], [], None, None
    for k in range(1, a.touches + 1):
        if k > 1:
            idx = select_touch(result, cands, policy="info_gain", seed=a.seed * 1000 + k)
        seq = [None] * a.rigs if idx is None else [int(i) for i in idx.tolist()]
        ev = stack_events([r.touch(i) for r, i in zip(rigs, seq, strict=True)])
        events.append(ev)
        result = sc.run(ev, init=result, generator=gen)
        online.append(pose_errors(result, ev.truth)["e_agg"].double())
        misses.append(torch.as_tensor(ev.miss).expand(a.rigs).tolist())
        log(
            f"online touch {k}: E_agg {float(online[-1].mean()):.2f} "
            f"({time.perf_counter() - t0:.0f} s)"
        )
    truth = events[0].truth.T_ee_obj
    out = {
        "search": kw,
        "rigs": a.rigs,
        "seed": a.seed,
        "tool": a.tool,
        "touches": a.touches,
        "online_e_agg": [x.tolist() for x in online],
        "misses": misses,
        "at": {},
    }
    mesh = rigs[0].tool.mesh if hasattr(rigs[0].tool, "mesh") else None
    for k in at if a.reseeds > 0 else []:
        evs = events[:k]
        res = []
        for r in range(a.reseeds):
            rr = sc.run_sequence(evs, seed=10_000 + 97 * r)
            res.append(rr)
            log(
                f"reseed {r} at {k}: E_agg "
                f"{float(pose_errors(rr, evs[-1].truth)['e_agg'].mean()):.2f}"
            )
        e = torch.stack([pose_errors(rr, evs[-1].truth)["e_agg"].double() for rr in res])  # (R, B)
        rng = e.max(0).values - e.min(0).values
        est = res[0].estimate()
        S_true, j_true = summed_score(sc, evs, truth["poker"][:, None], truth["tool"][:, None])
        j_true = {x: v for x, v in j_true.items()}
        S_est, _ = summed_score(sc, evs, est["poker"][:, None], est["tool"][:, None])
        S_smp, _ = summed_score(
            sc, evs, res[0].poses["poker"].T_ee_obj, res[0].poses["tool"].T_ee_obj
        )
        rank = (S_smp < S_true).double().mean(-1)
        touches = []
        for kk, ev in enumerate(evs):
            for b in range(a.rigs):
                info = {x: v for x, v in ev.info.items() if x != "events"}
                info.update(ev.info["events"][b] if "events" in ev.info else {})
                if bool(torch.as_tensor(ev.miss)[b]):
                    continue
                edge = None
                if mesh is not None:
                    edge = bool(edge_hit(mesh, np.asarray(info["contact_point_tool"])))
                touches.append(
                    {
                        "rig": b,
                        "touch": kk + 1,
                        **{
                            f"{x}_truth": float(j_true[x][b, kk, 0])
                            for x in ("L_J", "qp_tool", "qp_poker", "gap", "tangency")
                        },
                        "part": info.get("part"),
                        "force_N": info.get("force_N"),
                        "edge": edge,
                    }
                )
        out["at"][k] = {
            "e_agg_reseeds": e.tolist(),
            "median_range": float(rng.median()),
            "mean_e_agg_reseeds": float(e.mean()),
            "online_mean": float(online[k - 1].mean()),
            "online_minus_reseeds": float((online[k - 1] - e.mean(0)).mean()),
            "online_minus_reseeds_sem": float(
                (online[k - 1] - e.mean(0)).std() / math.sqrt(a.rigs)
            ),
            "S_truth": S_true[:, 0].tolist(),
            "S_estimate": S_est[:, 0].tolist(),
            "S_samples_median": S_smp.median(-1).values.tolist(),
            "truth_rank": rank.tolist(),
            "truth_worse_than_estimate": int((S_true[:, 0] > S_est[:, 0]).sum()),
            "touches": touches,
        }
        log(
            f"at {k}: median range {float(rng.median()):.2f}, truth worse than estimate in "
            f"{out['at'][k]['truth_worse_than_estimate']}/{a.rigs}"
        )
    out["elapsed_s"] = time.perf_counter() - t0
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    print(
        json.dumps(
            {
                k: {
                    x: v[x]
                    for x in (
                        "median_range",
                        "mean_e_agg_reseeds",
                        "online_mean",
                        "online_minus_reseeds",
                        "truth_worse_than_estimate",
                    )
                }
                for k, v in out["at"].items()
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

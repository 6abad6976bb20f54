"""L_J at the true pose pair for every hit of the touch rigs' candidates, under the joint
contact model's two normal choices (``normals="tool"`` and ``"both"``), by the kind of contact
(docs/multitouch.md, "Edges"). Evaluation code: it reads the rigs' truth.

    .venv/bin/python scripts/contact_model_at_truth.py --rigs 20 --seed 33000
"""

from __future__ import annotations

import argparse
import json
import math

import torch

from scope_torch.contact_model import joint_contact
from scope_torch.pose_search import PoseSearchConfig
from scope_torch.sim.touch_rig import build_touch_rigs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rigs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=33000)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    torch.set_num_threads(1)
    s = PoseSearchConfig()
    rows = []
    for rig in build_touch_rigs(range(a.seed, a.seed + a.rigs)):
        for i in [None, *range(len(rig.candidates))]:
            ev = rig.touch(i)
            if ev.miss:
                continue
            T = ev.truth.T_ee_obj
            args = (ev, T["poker"][None], T["tool"][None], 0.4, 8, s.gap_sigma, s.tangency_sigma)
            args = (*args, (s.force_sigma, s.lever_sigma))
            lj = {
                nm: float(joint_contact(*args, pairwise=True, normals=nm)["L_J"])
                for nm in ("tool", "both")
            }
            # the simulated contact's normal (the physics') against the tool SDF's gradient
            ct = torch.tensor(ev.info["contact_point_tool"], dtype=torch.float64)
            _, g = rig.tool.sdf(ct[None])
            T_wt = ev.tool.T_world_ee @ T["tool"]
            n_sdf = T_wt[:3, :3] @ (g[0] / g[0].norm())
            n_w = torch.tensor(ev.info["contact_normal"], dtype=torch.float64)
            off = math.degrees(math.acos(max(-1.0, min(1.0, float(n_w @ n_sdf)))))
            rows.append(
                {
                    "seed": rig.seed,
                    "candidate": i,
                    "part": ev.info["part"],
                    "normal_off_deg": off,
                    **{f"L_J_{k}": v for k, v in lj.items()},
                }
            )
    out = {"rigs": a.rigs, "seed": a.seed, "hits": rows}
    for label, sel in (
        ("all", lambda r: True),
        ("edge (normal > 10 deg off the tool's)", lambda r: r["normal_off_deg"] > 10),
        ("face", lambda r: r["normal_off_deg"] <= 10),
        ("tip", lambda r: r["part"] == "tip"),
        ("shaft", lambda r: r["part"] == "shaft"),
    ):
        rr = [r for r in rows if sel(r)]
        if not rr:
            continue
        line = f"{label}: {len(rr)} hits"
        for k in ("tool", "both"):
            v = torch.tensor([r[f"L_J_{k}"] for r in rr])
            line += (
                f"; {k}: median {float(v.median()):.2f}, > 10 in {int((v > 10).sum())}, "
                f"max {float(v.max()):.1f}"
            )
        print(line)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

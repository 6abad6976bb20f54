"""Paired comparison of two ``planned_touch_misses.py`` runs on the same rigs (evaluation
only): per touch the misses (share, standard error, paired difference) and E_agg (mean,
standard error, paired difference), the planned misses' reasons, and the true poker's
overlaps with the holding hand's hardware.

Usage: ``python scripts/compare_touch_runs.py BEFORE.json AFTER.json``
"""

from __future__ import annotations

import json
import math
import sys


def _ms(x: list[float]) -> tuple[float, float]:
    n = len(x)
    m = sum(x) / n
    sd = math.sqrt(sum((v - m) ** 2 for v in x) / (n - 1)) if n > 1 else 0.0
    return m, sd / math.sqrt(n)


def main(argv: list[str]) -> int:
    runs = [json.load(open(p)) for p in argv[:2]]
    T = min(r["touches"] for r in runs)
    n = runs[0]["trials"]
    for k in range(1, T + 1):
        miss, e, why, ov = [], [], [], []
        for r in runs:
            rec = {x["trial"]: x for x in r["records"] if x["touch"] == k}
            miss.append([float(rec[b]["miss"]) for b in range(n)])
            e.append([t[k - 1] for t in r["run"]["e_agg_trials"]])
            w: dict[str, int] = {}
            for x in rec.values():
                if "why" in x and x["why"] != "hit":
                    w[x["why"]] = w.get(x["why"], 0) + 1
            why.append(w)
            ov.append(sum(x.get("gripper_overlap", False) for x in rec.values()))
        dm = [a - b for a, b in zip(miss[1], miss[0], strict=True)]
        de = [a - b for a, b in zip(e[1], e[0], strict=True)]
        line = [f"touch {k}:"]
        for i, name in enumerate(("before", "after")):
            m, s = _ms(miss[i])
            em, es = _ms(e[i])
            line.append(
                f"{name} misses {100 * m:.1f} +- {100 * s:.1f} % {why[i]} overlap {ov[i]}, "
                f"E_agg {em:.2f} +- {es:.2f};"
            )
        m, s = _ms(dm)
        em, es = _ms(de)
        line.append(
            f"after - before: misses {100 * m:+.1f} +- {100 * s:.1f} pp, "
            f"E_agg {em:+.2f} +- {es:.2f}"
        )
        print(" ".join(line))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

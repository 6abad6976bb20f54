"""Command ``scope-torch demo``: one trial of SCOPE with memory on the simulated touch rig: the
standard first poke, then each next touch chosen by information gain; per touch the chosen poke,
the estimates, errors and timing. Figures (the pose particles in each hand plane per touch, the
convergence of the last touch) and the result JSON go to ``--out``."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .._paths import known_objects
from .args import formatter, positive_int

if TYPE_CHECKING:
    import torch

__all__ = ["add_parser"]


def _fmt_xzt(v: torch.Tensor) -> str:
    import torch

    x, z, t = (float(a) for a in v)
    return f"x {x * 100:+6.2f} cm  z {z * 100:+6.2f} cm  theta {torch.rad2deg(torch.tensor(t)):+6.1f} deg"  # noqa: E501


def _cmd_demo(args: argparse.Namespace) -> int:
    # the first line before any work (torch's import, the rig, the kernels' load, the objects)
    print(
        f"SCOPE demo: {args.touches} touches, tool={args.tool}, poker={args.poker}, "
        f"seed={args.seed}; building the touch rig ...",
        flush=True,
    )
    import torch

    from .. import metrics, sim
    from ..active import select_touch
    from ..geometry import matrix_to_se2
    from ..scope import Scope, ScopeConfig

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rig = sim.TouchRig(tool=args.tool, poker=args.poker, seed=args.seed)
    t_sim = time.perf_counter() - t0
    cfg = ScopeConfig()
    scope = Scope(cfg)
    gen = torch.Generator().manual_seed(args.seed)
    print(
        f"  {len(rig.candidates)} candidate pokes (rig built in {t_sim:.1f} s); N_clp "
        f"{cfg.n_clp}, N_opp {cfg.n_opp}, N_cs {cfg.n_cs}, N_os {cfg.n_os} per touch",
        flush=True,
    )
    for k in ("poker", "tool"):
        true = matrix_to_se2(
            rig.truth.T_ee_obj[k]
            @ torch.linalg.inv(getattr(rig, k).T_ee_obj_nominal.to(torch.float64))
        )
        print(f"  {k:5s} true      {_fmt_xzt(true)}")
    results, chosen, result = [], [], None
    for touch in range(1, args.touches + 1):
        t0 = time.perf_counter()
        i = None if result is None else select_touch(result, rig.candidates, seed=args.seed)
        t_sel = time.perf_counter() - t0
        event = rig.touch(i)
        t0 = time.perf_counter()
        result = scope.run(event, init=result, generator=gen)
        t_run = time.perf_counter() - t0
        results.append(result)
        chosen.append(None if i is None else rig.candidates[i])
        err = metrics.pose_errors(result, rig.truth.T_ee_obj)
        what = (
            "the standard first poke"
            if i is None
            else (f"candidate {i} ({rig.candidates[i].part}, by info_gain in {t_sel:.2f} s)")
        )
        print(f"touch {touch}: {what}: {'MISS' if event.miss else 'contact'}")
        est = result.estimate_xzt()
        for k in ("poker", "tool"):
            print(
                f"  {k:5s} estimate  {_fmt_xzt(est[k])}   error "
                f"{err[k]['trans_cm']:.2f} cm, {err[k]['rot_deg']:.2f} deg"
            )
        if not event.miss:
            c_err = float((result.contact_point() - event.truth.contact_point).norm()) * 1000
            print(f"  contact point error {c_err:.1f} mm")
        print(
            f"  E_agg {float(err['e_agg']):.2f} (paper, one touch, real robot: 3.20); SCOPE "
            f"{t_run:.2f} s over {len(result.events)} touch(es)",
            flush=True,
        )
    print("  drawing the figures ...", flush=True)
    from .. import viz  # matplotlib: imported when the figures are drawn

    p1 = viz.plot_touch_sequence(results, rig.truth.T_ee_obj, chosen, out / "touches.png")
    last = results[-1]
    from ..events import GroundTruth

    truth = GroundTruth(rig.truth.T_ee_obj, event.truth.contact_point, event.truth.contact_force)
    p2 = viz.plot_convergence(last, truth, out / "convergence.png")
    (out / "result.json").write_text(json.dumps(last.to_dict(), indent=1))
    print(f"  figures: {p1}, {p2}; result: {out / 'result.json'}")
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``demo`` on an argparse ``subparsers``; returns its parser."""
    s = subparsers.add_parser(
        "demo",
        help="three touches with memory on the simulated touch rig (the next one by information)",
        description=__doc__,
        formatter_class=formatter(),
    )
    names = known_objects()
    s.add_argument("--out", default="out/demo", help="folder for figures and result JSON")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--tool", choices=names, default="wrench", help="the tool arm's held object")
    s.add_argument("--poker", choices=names, default="poker", help="the poking arm's held object")
    s.add_argument(
        "--touches",
        type=positive_int,
        default=3,
        help="touches, each after the first chosen by information gain",
    )
    s.set_defaults(func=_cmd_demo)
    return s

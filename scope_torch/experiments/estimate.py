"""``scope-torch estimate``: SCOPE on a recording (a bag + the authors' scope.yaml) or on one of
our ``.npz`` event files; prints the estimate and optionally saves JSON and figures. No ground
truth is needed (and none is read by the estimator).

The JSON (``--json``): ``estimate`` (``{"poker", "tool"}``: 4x4 T_ee_obj) and ``estimate_xzt``
(``[x, z, theta]`` in each hand's x-z plane) of the final estimate, the last touch's;
``contact_point`` (world, the last touch's); ``seed`` (touch i runs with seed + i);
``options`` (the command's other options); ``scope_config``; ``touches``, one entry per touch
(SCOPE's summary of that touch, its index and the event's info); ``source``."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import torch

__all__ = ["add_parser", "main"]


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    s = subparsers.add_parser(
        "estimate",
        help="run SCOPE on a recorded bag (--bag, --config) or an event file (--events)",
        description=__doc__,
    )
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument("--bag", help="ROS1 .bag file or ROS2 bag folder (needs the ros extra)")
    src.add_argument("--events", help="an .npz event file (scope_torch.io.save_events)")
    s.add_argument("--config", help="the authors' scope.yaml layout (required with --bag)")
    s.add_argument("--tool", help="our object name or mesh for the held tool (arm_1)")
    s.add_argument("--poker", help="our object name or mesh for the poker (arm_2)")
    s.add_argument("--reduce", choices=("mean", "start"), default="mean")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--n-os", type=int, default=None, help="SCOPE pose iterations")
    s.add_argument("--n-cs", type=int, default=None, help="CPF steps per iteration")
    s.add_argument("--json", help="write the estimate(s) here")
    s.add_argument("--plot", help="folder for posterior figures")
    s.set_defaults(func=main)
    return s


def _events(args: argparse.Namespace) -> list[Any]:
    objects = {k: v for k, v in (("tool", args.tool), ("poker", args.poker)) if v}
    if args.bag:
        if not args.config:
            raise ValueError("--bag needs --config (the scope.yaml that names topics and windows)")
        from ..io import read_scope_bag

        ev = read_scope_bag(args.bag, args.config, objects=objects or None, reduce=args.reduce)
        return ev if isinstance(ev, list) else [ev]
    from ..io.npz import load_events
    from ..objects import load_object

    ev = load_events(args.events, objects={k: load_object(v) for k, v in objects.items()})
    if ev.batch_shape:
        return [ev[i] for i in range(ev.batch_shape[0])]
    return [ev]


def _fmt(v: torch.Tensor) -> str:
    x, z, t = (float(a) for a in v)
    return f"x {x * 100:+6.2f} cm  z {z * 100:+6.2f} cm  theta {torch.rad2deg(torch.tensor(t)):+6.1f} deg"  # noqa: E501


def main(args: argparse.Namespace) -> int:
    from ..scope import Scope, ScopeConfig

    for name in ("n_os", "n_cs"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {v}")
    if args.events and args.config:
        raise ValueError("--config is for --bag; an event file carries everything itself")
    events = _events(args)
    if not events:
        raise ValueError(f"{args.bag or args.events}: no touches to estimate from")
    kw = {k: getattr(args, k) for k in ("n_os", "n_cs") if getattr(args, k) is not None}
    scope = Scope(ScopeConfig(**kw))
    src = args.bag or args.events
    print(f"SCOPE estimate: {src}, {len(events)} touch(es), seed {args.seed}")
    out: list[dict[str, Any]] = []
    result = None
    for i, ev in enumerate(events):
        t0 = time.perf_counter()
        # several touches: each run starts from the previous posterior (memory over touches)
        result = scope.run(ev, seed=args.seed + i, init=result)
        dt = time.perf_counter() - t0
        est = result.estimate_xzt()
        c = result.contact_point()
        print(f"  touch {i}: SCOPE {dt:.2f} s")
        for k in ("poker", "tool"):
            print(f"    {k:5s} in-hand pose (vs nominal grasp)  {_fmt(est[k])}")
        print(f"    contact point (world) {[round(float(v), 4) for v in c]} m")
        d = result.to_dict()
        d.pop("history", None)
        d["touch"] = i
        d["info"] = ev.info
        out.append(d)
        if args.plot:
            from .. import viz

            folder = Path(args.plot)
            folder.mkdir(parents=True, exist_ok=True)
            p = viz.plot_posterior(result, ev, folder / f"posterior_{i}.png")
            print(f"    figure: {p}")
    if args.json:
        last = out[-1]
        doc = {
            "source": src,
            # the final estimate: the last touch's (each touch starts from the previous posterior)
            "estimate": last["estimate"],
            "estimate_xzt": last["estimate_xzt"],
            "contact_point": last["contact_point"],
            "seed": args.seed,  # touch i ran with seed + i
            "options": {k: v for k, v in vars(args).items() if k not in ("func", "cmd", "seed")},
            "scope_config": last["config"],
            "touches": out,
        }
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, default=str))
        print(f"  estimate: {args.json}")
    return 0

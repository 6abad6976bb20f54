"""Experiment ``scope-torch eval cpfgrasp``: the paper's CPFGrasp experiment on the simulator.

Known grasp, fixed poker on an FT sensor (:func:`scope_torch.sim.sample_poke_events`); the
error is the distance from the weighted-mean (and the best) contact particle to the true
contact. JSON: ``mean_error_mm`` (and std, median, best particle, per trial), the paper's
figure, the seed and options.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import torch

from .. import sim
from ..cpf import CPFConfig, CPFGrasp
from ..objects import known_objects
from .common import (
    add_common,
    add_device,
    figure_command,
    formatter,
    generator,
    on_device,
    options,
    positive_int,
)

__all__ = ["CONSISTENT_COST", "PAPER_CPFGRASP_MM", "add_parser", "format", "merge", "run"]

#: the paper's CPFGrasp result on the real robot: mean and std of the error, mm
PAPER_CPFGRASP_MM = (4.36, 0.8)
#: a CPFGrasp trial whose best particle's whitened QP cost exceeds this found no contact that
#: explains the wrench: at the true contact the cost is ~chi^2 with 6 - 3 = 3 degrees of
#: freedom, whose 99.9% quantile this is
CONSISTENT_COST = 16.27


def run(
    trials: int = 10,
    seed: int = 0,
    obj: str = "hex_key",
    config: Any = None,
    noise: Any = None,
    plot_dir: str | Path | None = None,
    device: Any = None,
    first: int = 0,
) -> dict[str, Any]:
    """The paper's CPFGrasp experiment on the simulator: known grasp, fixed poker on an FT
    sensor; error = distance from the weighted-mean (and the best) particle to the truth.

    ``first``: the trials ``first .. first + trials - 1`` of the run (one chunk,
    :mod:`.cluster`): their events are those of the whole run, the filter's stream is seeded
    with ``seed + first``; ``inconsistent_trials`` are indices into the chunk."""
    cfg = config or CPFConfig()
    events = sim.sample_poke_events(trials, seed=seed, obj=obj, noise=noise, first=first)
    meas, T_true = events.measurement, events.truth.T_ee_obj
    truth_pt = events.truth.contact_point
    if device is not None and torch.device(device).type != "cpu":
        meas, T_true, truth_pt = meas.to(device=device), T_true.to(device), truth_pt.to(device)
    cpf = CPFGrasp(CPFConfig(**{**cfg.__dict__, "record_history": plot_dir is not None}))
    t0 = time.perf_counter()
    gen = generator(seed + first)
    bel = on_device(lambda: cpf.run(meas, T_ee_obj=T_true, generator=gen), device)
    elapsed = time.perf_counter() - t0
    mean_err = (bel.mean_point() - truth_pt).norm(dim=-1).cpu() * 1000
    best_err = (bel.best_point() - truth_pt).norm(dim=-1).cpu() * 1000
    spread = bel.spread().cpu() * 1000
    best_cost = bel.costs.detach().amin(-1).cpu()
    bad = [int(i) for i in torch.nonzero(best_cost > CONSISTENT_COST).reshape(-1)]
    good = torch.tensor([i not in bad for i in range(trials)])
    out = {
        "object": obj,
        "trials": trials,
        "seed": seed,
        "mean_error_mm": float(mean_err.mean()),
        "std_error_mm": float(mean_err.std()) if trials > 1 else 0.0,
        "median_error_mm": float(mean_err.median()),
        "best_particle_error_mm": float(best_err.mean()),
        "spread_mm": float(spread.mean()),
        "inconsistent_trials": bad,
        "consistent_cost_threshold": CONSISTENT_COST,
        "mean_error_mm_consistent": float(mean_err[good].mean()) if bool(good.any()) else None,
        "per_trial": [
            {
                "mean_error_mm": float(a),
                "best_error_mm": float(b),
                "spread_mm": float(s),
                "best_cost": float(c),
            }
            for a, b, s, c in zip(mean_err, best_err, spread, best_cost, strict=True)
        ],
        "paper": {"mean_error_mm": PAPER_CPFGRASP_MM[0], "std_error_mm": PAPER_CPFGRASP_MM[1]},
        "elapsed_s": elapsed,
        "threads": torch.get_num_threads(),
        "config": dict(cfg.__dict__),
        "options": options(
            object=obj,
            noise=None if noise is None else repr(noise),
            device=str(device or "cpu"),
            plot_dir=plot_dir,
        ),
    }
    if plot_dir is not None:
        from ..viz import plot_cpfgrasp  # matplotlib: only when figures are asked for

        Path(plot_dir).mkdir(parents=True, exist_ok=True)
        out["figure"] = str(
            plot_cpfgrasp(
                bel, events[0].measurement.object, events.truth, Path(plot_dir) / "cpfgrasp.png"
            )
        )
    return out


def merge(done: list[tuple[int, int, dict[str, Any]]]) -> dict[str, Any]:
    """The chunks ``[(first, trials, result)]`` of one run (:func:`run` with ``first=``) as
    that run's result: per-trial rows concatenated, the statistics over all of them,
    ``inconsistent_trials`` as indices of the run, ``elapsed_s`` summed."""
    out = dict(done[0][2])
    per = [p for _, _, r in done for p in r["per_trial"]]
    n = len(per)
    mean_err = torch.tensor([p["mean_error_mm"] for p in per], dtype=torch.float64)
    bad_pos, bad, at = [], [], 0  # inconsistent trials: rows of `per`, trials of the run
    for a, k, r in done:
        bad_pos += [at + i for i in r["inconsistent_trials"]]
        bad += [a + i for i in r["inconsistent_trials"]]
        at += k
    good = torch.tensor([i not in bad_pos for i in range(n)])
    out.update(
        trials=n,
        mean_error_mm=float(mean_err.mean()),
        std_error_mm=float(mean_err.std()) if n > 1 else 0.0,
        median_error_mm=float(mean_err.median()),
        best_particle_error_mm=float(
            torch.tensor([p["best_error_mm"] for p in per], dtype=torch.float64).mean()
        ),
        spread_mm=float(torch.tensor([p["spread_mm"] for p in per], dtype=torch.float64).mean()),
        inconsistent_trials=bad,
        mean_error_mm_consistent=float(mean_err[good].mean()) if bool(good.any()) else None,
        per_trial=per,
        elapsed_s=sum(r["elapsed_s"] for _, _, r in done),
    )
    return out


def format(res: dict[str, Any]) -> str:  # noqa: A001 - the experiments' common interface
    """The result of :func:`run` as text."""
    p = res["paper"]
    lines = [
        f"CPFGrasp on the simulator ({res['object']}, {res['trials']} trials, seed {res['seed']})",
        f"{'':22s}{'mean (mm)':>10s}{'std (mm)':>10s}",
        f"{'scope_torch, mean':22s}{res['mean_error_mm']:10.2f}{res['std_error_mm']:10.2f}",
        f"{'scope_torch, median':22s}{res.get('median_error_mm', float('nan')):10.2f}",
        f"{'scope_torch, best':22s}{res['best_particle_error_mm']:10.2f}",
        f"{'paper (real robot)':22s}{p['mean_error_mm']:10.2f}{p['std_error_mm']:10.2f}",
        f"particle spread (ambiguity) {res['spread_mm']:.2f} mm; time {res['elapsed_s']:.3f} s "
        f"for all trials ({res.get('threads', '?')} thread(s))",
    ]
    bad = res.get("inconsistent_trials") or []
    if bad:
        lines.append(
            f"trials {bad}: the best particle's QP cost is above {res['consistent_cost_threshold']}"
            " (chi^2, 3 dof, 99.9%): the filter found no contact that explains the wrench; "
            f"mean error without them {res['mean_error_mm_consistent']:.2f} mm"
        )
    if "figure" in res:
        lines.append(f"figure: {res['figure']}")
    return "\n".join(lines)


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``cpfgrasp`` on an argparse ``subparsers``; returns its parser."""
    s = subparsers.add_parser(
        "cpfgrasp",
        help="CPFGrasp: contact on a held object, known grasp (the paper's first table)",
        description=__doc__,
        formatter_class=formatter(),
    )
    add_common(s)
    add_device(s)
    s.add_argument("--object", choices=known_objects(), default="hex_key", help="held object")
    s.add_argument(
        "--n-clp", type=positive_int, default=None, help="contact particles (CPFConfig default)"
    )
    s.add_argument(
        "--n-cs", type=positive_int, default=None, help="filter steps (CPFConfig default)"
    )
    s.add_argument("--plot", default=None, help="folder for the figure")
    s.set_defaults(func=_cmd)
    return s


def _cmd(args: argparse.Namespace) -> int:
    kw = {}
    if args.n_cs is not None:
        kw["n_steps"] = args.n_cs
    if args.n_clp is not None:
        kw["n_particles"] = args.n_clp
    return figure_command(args, sys.modules[__name__], obj=args.object, config=CPFConfig(**kw))

"""Evaluation on the simulated rig: ``scope-torch eval {cpfgrasp,ablation,sweep}``.

Every evaluation samples its trials once (same seeds for every row), runs the estimator batched
over the trials, and reports rows in the paper's layout next to the paper's own figures. The
simulator is not the paper's robot: the paper's rows are there for orientation, not as a target
that the simulator reproduces.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path
from typing import Any

import torch

from . import metrics
from .losses import LOSS_NAMES

__all__ = [
    "PAPER_ABLATION",
    "PAPER_SWEEP",
    "PAPER_CPFGRASP_MM",
    "eval_cpfgrasp",
    "summary_row",
    "eval_scope_rows",
    "eval_ablation",
    "eval_sweep",
    "add_commands",
]

PAPER_CPFGRASP_MM = (4.36, 0.8)
_SHORT = {"penetration": "L_P", "contact": "L_C", "force": "L_F"}
# the paper's ablation table: losses -> (poker trans, poker rot, tool trans, tool rot) means, E_agg
PAPER_ABLATION: dict[tuple[str, ...], tuple[float, float, float, float, float]] = {
    ("penetration",): (0.71, 26.68, 1.88, 25.57, 7.27),
    ("contact",): (0.70, 12.03, 0.80, 14.32, 3.85),
    ("force",): (0.88, 21.13, 1.78, 6.64, 5.18),
    ("penetration", "contact"): (0.93, 12.83, 0.94, 11.11, 4.02),
    ("contact", "force"): (0.95, 11.76, 0.85, 7.82, 3.56),
    ("penetration", "force"): (0.91, 22.64, 1.79, 7.37, 5.42),
    ("penetration", "contact", "force"): (1.03, 4.94, 1.16, 6.44, 3.20),
}
PAPER_SWEEP: dict[tuple[int, int], tuple[float, float, float, float, float]] = {
    (10, 5): (0.92, 15.08, 1.61, 15.57, 5.27),
    (10, 10): (0.90, 8.74, 1.03, 18.75, 4.37),
    (20, 5): (0.92, 11.08, 1.00, 12.22, 4.00),
    (20, 10): (1.03, 4.94, 1.16, 6.44, 3.20),
}


def _generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed))


# ------------------------------------------------------------------------------ CPFGrasp
def eval_cpfgrasp(
    trials: int = 10,
    seed: int = 0,
    obj: str = "hex_key",
    config: Any = None,
    noise: Any = None,
    plot_dir: str | Path | None = None,
) -> dict[str, Any]:
    """The paper's CPFGrasp experiment on the simulator: known grasp, fixed poker on an FT
    sensor; error = distance from the weighted-mean (and the best) particle to the truth."""
    from . import sim
    from .cpf import CPFConfig, CPFGrasp

    cfg = config or CPFConfig()
    events = sim.sample_poke_events(trials, seed=seed, obj=obj, noise=noise)
    cpf = CPFGrasp(CPFConfig(**{**cfg.__dict__, "record_history": plot_dir is not None}))
    t0 = time.perf_counter()
    bel = cpf.run(events.measurement, T_ee_obj=events.truth.T_ee_obj, generator=_generator(seed))
    elapsed = time.perf_counter() - t0
    truth = events.truth.contact_point
    mean_err = (bel.mean_point() - truth).norm(dim=-1) * 1000
    best_err = (bel.best_point() - truth).norm(dim=-1) * 1000
    spread = bel.spread() * 1000
    out = {
        "object": obj,
        "trials": trials,
        "seed": seed,
        "mean_error_mm": float(mean_err.mean()),
        "std_error_mm": float(mean_err.std()) if trials > 1 else 0.0,
        "best_particle_error_mm": float(best_err.mean()),
        "spread_mm": float(spread.mean()),
        "per_trial": [
            {"mean_error_mm": float(a), "best_error_mm": float(b), "spread_mm": float(s)}
            for a, b, s in zip(mean_err, best_err, spread, strict=True)
        ],
        "paper": {"mean_error_mm": PAPER_CPFGRASP_MM[0], "std_error_mm": PAPER_CPFGRASP_MM[1]},
        "elapsed_s": elapsed,
        "config": dict(cfg.__dict__),
    }
    if plot_dir is not None:
        from .viz import plot_cpfgrasp

        Path(plot_dir).mkdir(parents=True, exist_ok=True)
        out["figure"] = str(
            plot_cpfgrasp(
                bel, events[0].measurement.object, events.truth, Path(plot_dir) / "cpfgrasp.png"
            )
        )
    return out


def format_cpfgrasp(res: dict[str, Any]) -> str:
    p = res["paper"]
    lines = [
        f"CPFGrasp on the simulator ({res['object']}, {res['trials']} trials, seed {res['seed']})",
        f"{'':22s}{'mean (mm)':>10s}{'std (mm)':>10s}",
        f"{'scope_torch, mean':22s}{res['mean_error_mm']:10.2f}{res['std_error_mm']:10.2f}",
        f"{'scope_torch, best':22s}{res['best_particle_error_mm']:10.2f}",
        f"{'paper (real robot)':22s}{p['mean_error_mm']:10.2f}{p['std_error_mm']:10.2f}",
        f"particle spread (ambiguity) {res['spread_mm']:.2f} mm; time {res['elapsed_s']:.3f} s "
        "for all trials",
    ]
    return "\n".join(lines)


# ------------------------------------------------------------------------------ SCOPE rows
def summary_row(errs: dict[str, Any], rg: dict[str, float]) -> dict[str, Any]:
    """One table row from batched :func:`metrics.pose_errors`: mean/std per column, E_agg of
    the means (as the paper's rows), and the per-trial E_agg."""
    row: dict[str, Any] = {}
    for k in ("poker", "tool"):
        for m in ("trans_cm", "rot_deg"):
            v = torch.as_tensor(errs[k][m], dtype=torch.float64).reshape(-1)
            row[f"{k}_{m}"] = {
                "mean": float(v.mean()),
                "std": float(v.std()) if v.numel() > 1 else 0.0,
            }
    row["e_agg"] = float(
        metrics.e_agg(
            {k: row[f"{k}_trans_cm"]["mean"] for k in ("poker", "tool")},
            {k: row[f"{k}_rot_deg"]["mean"] for k in ("poker", "tool")},
            rg,
        )
    )
    row["e_agg_per_trial"] = torch.as_tensor(errs["e_agg"]).reshape(-1).tolist()
    return row


def eval_scope_rows(
    events: Any, configs: list[Any], seed: int = 0, quiet: bool = True, refine: bool = False
) -> list[dict[str, Any]]:
    """Run SCOPE batched over the trials of ``events`` once per config; one row per config."""
    from .progress import progress
    from .scope import Scope

    rows = []
    for cfg in progress(configs, desc="configs", quiet=quiet):
        t0 = time.perf_counter()
        res = Scope(cfg).run_batch(events, seed=seed)
        el = time.perf_counter() - t0
        errs = metrics.pose_errors(res, events.truth)
        row = summary_row(errs, res.radius_of_gyration)
        row["elapsed_s"] = el
        row["trials"] = int(events.batch_shape[0])
        rows.append(row)
    return rows


def _sample(trials: int, seed: int, tool: str, poker: str, quiet: bool) -> Any:
    from . import sim

    t0 = time.perf_counter()
    ev = sim.sample_dual_arm_events(trials, seed=seed, tool=tool, poker=poker)
    if not quiet:
        import sys

        print(f"sampled {trials} events in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return ev


def eval_ablation(
    trials: int = 10,
    seed: int = 0,
    tool: str = "wrench",
    poker: str = "poker",
    quiet: bool = True,
    **overrides: Any,
) -> list[dict[str, Any]]:
    """The paper's ablation: the seven combinations of L_P, L_C, L_F on the same trials."""
    from .scope import ScopeConfig

    combos = [c for r in (1, 2, 3) for c in itertools.combinations(LOSS_NAMES, r)]
    order = [c for c in PAPER_ABLATION if c in combos]
    events = _sample(trials, seed, tool, poker, quiet)
    rows = eval_scope_rows(events, [ScopeConfig(losses=c, **overrides) for c in order], seed, quiet)
    for c, row in zip(order, rows, strict=True):
        row["losses"] = [_SHORT[x] for x in c]
        row["paper"] = dict(
            zip(
                ("poker_trans_cm", "poker_rot_deg", "tool_trans_cm", "tool_rot_deg", "e_agg"),
                PAPER_ABLATION[c],
                strict=True,
            )
        )
    return rows


def eval_sweep(
    trials: int = 10,
    seed: int = 0,
    n_clp: tuple[int, ...] = (10, 20),
    n_opp: tuple[int, ...] = (5, 10),
    tool: str = "wrench",
    poker: str = "poker",
    quiet: bool = True,
    **overrides: Any,
) -> list[dict[str, Any]]:
    """The paper's hyperparameter sweep over N_clp x N_opp (any grid) on the same trials."""
    from .scope import ScopeConfig

    grid = list(itertools.product(n_clp, n_opp))
    events = _sample(trials, seed, tool, poker, quiet)
    rows = eval_scope_rows(
        events, [ScopeConfig(n_clp=a, n_opp=b, **overrides) for a, b in grid], seed, quiet
    )
    for (a, b), row in zip(grid, rows, strict=True):
        row["n_clp"], row["n_opp"] = a, b
        if (a, b) in PAPER_SWEEP:
            row["paper"] = dict(
                zip(
                    ("poker_trans_cm", "poker_rot_deg", "tool_trans_cm", "tool_rot_deg", "e_agg"),
                    PAPER_SWEEP[(a, b)],
                    strict=True,
                )
            )
    return rows


def format_rows(rows: list[dict[str, Any]], label: Any) -> str:
    head = (
        f"{'':22s}{'poker cm':>14s}{'poker deg':>14s}{'tool cm':>14s}{'tool deg':>14s}{'E_agg':>8s}"
    )
    lines = [head]
    for r in rows:
        name = label(r)
        cells = "".join(
            f"{r[c]['mean']:7.2f} +-{r[c]['std']:4.2f}"
            for c in ("poker_trans_cm", "poker_rot_deg", "tool_trans_cm", "tool_rot_deg")
        )
        lines.append(f"{name:22s}{cells}{r['e_agg']:8.2f}")
        if "paper" in r:
            p = r["paper"]
            cells = "".join(
                f"{p[c]:7.2f}       "
                for c in ("poker_trans_cm", "poker_rot_deg", "tool_trans_cm", "tool_rot_deg")
            )
            lines.append(f"{'  paper':22s}{cells}{p['e_agg']:8.2f}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------ CLI
def _write_json(path: str | None, obj: Any) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(obj, indent=1))


def _cmd_eval(args: argparse.Namespace) -> int:
    quiet = args.quiet
    if args.what == "cpfgrasp":
        res = eval_cpfgrasp(args.trials, args.seed, obj=args.object, plot_dir=args.plot)
        print(format_cpfgrasp(res))
        _write_json(args.json, res)
    elif args.what == "ablation":
        rows = eval_ablation(args.trials, args.seed, quiet=quiet)
        print(
            f"SCOPE ablation on the simulator ({args.trials} trials, seed {args.seed}); "
            "mean +- std; the paper's real-robot row below each"
        )
        print(format_rows(rows, lambda r: ", ".join(r["losses"])))
        _write_json(args.json, rows)
    elif args.what == "sweep":
        n_clp = tuple(int(v) for v in args.n_clp.split(","))
        n_opp = tuple(int(v) for v in args.n_opp.split(","))
        rows = eval_sweep(args.trials, args.seed, n_clp, n_opp, quiet=quiet)
        print(f"SCOPE sweep on the simulator ({args.trials} trials, seed {args.seed})")
        print(format_rows(rows, lambda r: f"N_clp {r['n_clp']}, N_opp {r['n_opp']}"))
        _write_json(args.json, rows)
    else:  # pragma: no cover - argparse restricts choices
        raise ValueError(f"unknown evaluation {args.what!r}")
    return 0


def add_commands(sub: Any) -> None:
    s = sub.add_parser("eval", help="evaluations on the simulated rig (tables beside the paper)")
    s.add_argument("what", choices=["cpfgrasp", "ablation", "sweep"])
    s.add_argument("--trials", type=int, default=10)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--json", default=None, help="write the result rows to this JSON file")
    s.add_argument("--plot", default=None, help="folder for figures (cpfgrasp)")
    s.add_argument("--object", default="hex_key", help="held object for cpfgrasp")
    s.add_argument("--n-clp", default="10,20", help="sweep: comma-separated N_clp values")
    s.add_argument("--n-opp", default="5,10", help="sweep: comma-separated N_opp values")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_eval)

#!/usr/bin/env python
"""Reproduce the paper's experiments on the simulated rig and write docs/results.md.

Runs, on the same simulated trials for every row of a table:

1. the CPFGrasp experiment (hex key, known grasp)              -> docs/figures/cpfgrasp.png
2. the SCOPE ablation over L_P, L_C, L_F (the full row is the paper's main experiment)
                                        -> docs/figures/ablation.png, results.png, pose_samples.png
3. the N_clp x N_opp sweep: the paper's 2 x 2 grid, extended up to N_clp 80 and N_opp 40
                                        -> docs/figures/sweep.png, sweep_saturation.png
4. the speed benchmark against the authors' per-particle cvxpy solves
                                        -> docs/figures/bench_scaling.png

and writes docs/results.md with every table in the paper's layout beside the paper's numbers.
The raw results go to out/reproduce/*.json.

    python scripts/reproduce_paper.py [--trials 10] [--seed 0] [--threads 1] [--quick]
        [--sweep-trials N] [--no-extended] [--bench-quick] [--no-bench] [--docs docs]

``--quick`` is a smoke run (3 trials, N_os 2, N_cs 5, quick bench); its results.md says so.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from scope_torch.experiments import ablation, bench, cpfgrasp, sweep  # noqa: E402
from scope_torch.experiments.common import set_threads  # noqa: E402
from scope_torch.experiments.scope_rows import COLUMNS, PAPER_SWEEP, extended_grid  # noqa: E402

FIG = "figures"


def _log(msg: str) -> None:
    print(f"[reproduce {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _f(x: float, nd: int = 2) -> str:
    return f"{x:.{nd}f}"


def _row_cells(r: dict[str, Any]) -> list[str]:
    out = []
    for c in COLUMNS:
        out += [_f(r[c]["mean"]), _f(r[c]["std"])]
    return [*out, _f(r["e_agg"])]


def _paper_cells(r: dict[str, Any]) -> list[str]:
    p, s = r["paper"], r.get("paper_std", {})
    out = []
    for c in COLUMNS:
        out += [_f(p[c]), _f(s[c]) if c in s else ""]
    return [*out, _f(p["e_agg"])]


def _table(rows: list[dict[str, Any]], keys: list[tuple[str, Any]]) -> str:
    """Markdown table in the paper's layout: key columns, then mean/std of the four error
    columns and E_agg; each of our rows followed by the paper's where it has one."""
    head = [k for k, _ in keys] + [
        "",
        "H_p trans (cm) mean",
        "std",
        "H_p rot (deg) mean",
        "std",
        "H_t trans (cm) mean",
        "std",
        "H_t rot (deg) mean",
        "std",
        "E_agg",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        ks = [str(fn(r)) for _, fn in keys]
        lines.append("| " + " | ".join([*ks, "**scope_torch (sim)**", *_row_cells(r)]) + " |")
        if "paper" in r:
            blank = [""] * len(keys)
            lines.append("| " + " | ".join([*blank, "paper (robot)", *_paper_cells(r)]) + " |")
    return "\n".join(lines)


def _identical(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return a["e_agg_per_trial"] == b["e_agg_per_trial"]


def penetration_diagnostic(trials: int, seed: int, ov: dict[str, Any]) -> dict[str, Any]:
    """N_PP (penetrated poker area, mm^2) of every scored pose pair of a full SCOPE run on the
    ablation's trials (the run itself is only read)."""
    from scope_torch import sim
    from scope_torch.scope import Scope, ScopeConfig

    events = sim.sample_dual_arm_events(trials, seed=seed)
    scope = Scope(ScopeConfig(**ov))
    seen: list[torch.Tensor] = []
    inner = scope._pair_losses

    def spy(*a: Any, **kw: Any) -> Any:
        out = inner(*a, **kw)
        seen.append(out["n_pp"].detach().reshape(-1))
        return out

    scope._pair_losses = spy
    scope.run_batch(events, seed=seed)
    n_pp = torch.cat(seen)
    c = scope.config
    return {
        "pairs": int(n_pp.numel()),
        "poker_area_mm2": float(events.poker.object.mesh.area) * 1e6,
        "max_n_pp": float(n_pp.max()),
        "frac_any": float((n_pp > 0).double().mean()),
        "frac_over_eps": float((n_pp > c.eps_pp).double().mean()),
        "eps_pp": c.eps_pp,
        "threshold_mm": c.penetration_threshold * 1e3,
    }


def _ablation_notes(rows: list[dict[str, Any]], pen: dict[str, Any] | None) -> list[str]:
    by = {tuple(r["losses"]): r for r in rows}
    notes = []
    if pen is not None:
        notes.append(
            f"**L_P in physical units.** N_PP is the poker surface area (mm^2) with tool SDF "
            f"below {pen['threshold_mm']:.1f} mm, eps_PP = {pen['eps_pp']:.0f} mm^2 (the "
            "authors' 144 points at their 3.0 points per mm^2; see 'L_P' below). Over all "
            f"{pen['pairs']:,} pose pairs scored in a full run on these trials, N_PP reached "
            f"{pen['max_n_pp']:.0f} mm^2 (of the poker's {pen['poker_area_mm2']:.0f}); some "
            f"area was near or inside the tool in {100 * pen['frac_any']:.1f}% of the pairs and "
            f"L_P fired (N_PP > eps_PP) in {100 * pen['frac_over_eps']:.1f}%."
        )
    pairs = [
        (("L_C",), ("L_P", "L_C")),
        (("L_F",), ("L_P", "L_F")),
        (("L_C", "L_F"), ("L_P", "L_C", "L_F")),
    ]
    same = [(a, b) for a, b in pairs if a in by and b in by and _identical(by[a], by[b])]
    if same:
        txt = "; ".join(f"{', '.join(b)} = {', '.join(a)}" for a, b in same)
        notes.append(
            f"Hence adding L_P changes no trial's result ({txt}: identical per-trial errors), "
            "and the L_P row alone is SCOPE with a constant score: the kept pairs are the first "
            "N_opp in index order, so that row shows what the prior box, the grasp-validity "
            "filter and the pose noise alone give."
        )
    best = min(rows, key=lambda r: r["e_agg"])
    notes.append(
        f"Lowest E_agg on these trials: {', '.join(best['losses'])} ({best['e_agg']:.2f})."
    )
    return notes


def _bench_md(b: dict[str, Any], fig: str | None) -> str:
    c = b["config"]
    L = []
    load = b.get("loadavg")
    L.append(
        f"Machine: {b['cpu_model']}, torch {b['torch_version']}, **{b['threads']} thread(s)**, "
        f"device {b['device']}"
        + (f", load average at start {load}" if load else "")
        + ". Times are medians of repeated runs after a warm-up."
    )
    L.append("")
    L.append("| quantity | value |")
    L.append("|---|---|")
    for k, v in b["nnls_per_s"].items():
        L.append(
            f"| {k} problems/s (one batch of {b['nnls_batch'][k]:,}) | "
            + ", ".join(f"{d}: {x:,.0f}" for d, x in v.items())
            + " |"
        )
    s = b["nnls_call_s"]
    L.append(
        f"| one cone_nnls_from_frame call of {s['problems']} problems | "
        f"float32 {1e3 * s['float32']:.3f} ms, float64 {1e3 * s['float64']:.3f} ms |"
    )
    L.append(
        f"| one CPFGrasp step ({c['n_opp']} hypotheses x {c['n_clp']} particles) | "
        f"{1e3 * b['cpfgrasp_step_s']:.2f} ms |"
    )
    ts = b.get("scope_trial_times_s") or [b["scope_trial_s"]]
    L.append(
        f"| **one SCOPE trial** (N_clp {c['n_clp']}, N_opp {c['n_opp']}, N_cs {c['n_cs']}, "
        f"N_os {c['n_os']}) | **{1e3 * b['scope_trial_s']:.0f} ms** (median of {len(ts)}; "
        f"range {1e3 * min(ts):.0f}-{1e3 * max(ts):.0f} ms) |"
    )
    if "scope_trial_eager_s" in b:
        te = b.get("scope_trial_eager_times_s") or [b["scope_trial_eager_s"]]
        L.append(
            f"| one SCOPE trial, eager path (`SCOPE_TORCH_FAST=0`) | "
            f"{1e3 * b['scope_trial_eager_s']:.0f} ms (range {1e3 * min(te):.0f}-"
            f"{1e3 * max(te):.0f} ms): the fast path is {b['fast_speedup']:.1f}x faster, same "
            f"particles: {b['fast_same_particles']} |"
        )
    fi = b.get("fast") or {}
    if fi:
        L.append(
            f"| fast path: first call of the process "
            f"({'a load of the cached build' if fi.get('cached') else 'a compile'}) | "
            f"{fi.get('first_call_s', float('nan')):.2f} s; kernels on "
            f"{fi.get('kernel_threads')} thread(s), eager ops on {b.get('eager_threads')} |"
        )
    if "scope_first_call_s" in b:
        L.append(
            f"| first SCOPE call of the process (tables, SDF grids) | "
            f"{b['scope_first_call_s']:.2f} s |"
        )
    L.append(
        f"| {b['batched_trials']} trials batched (`run_batch`) | {b['batched_s']:.1f} s = "
        f"{b['batched_trials_per_s']:.2f} trials/s |"
    )
    if "chunked" in b:
        ch = b["chunked"]
        L.append(
            f"| the same {b['batched_trials']} trials in `run_batch` calls of {ch['chunk']} | "
            f"{ch['s']:.1f} s = {ch['trials_per_s']:.2f} trials/s |"
        )
    if "scope_trial_float32_s" in b:
        L.append(f"| one SCOPE trial in float32 | {1e3 * b['scope_trial_float32_s']:.0f} ms |")
    sw = b.get("kernel_thread_sweep")
    if sw:
        for n, t, q in zip(sw["threads"], sw["trial_s"], sw["batch_trials_per_s"], strict=True):
            L.append(
                f"| kernel threads {n}{' (default)' if n == sw['default'] else ''} | one trial "
                f"{1e3 * t:.0f} ms, {sw['batch']} trials batched {q:.1f} trials/s |"
            )
    tc = b.get("touches")
    if tc:
        L.append(
            "| several touches on one rig: update k | "
            + ", ".join(
                f"k={k + 1}: {1e3 * u:.0f} ms ({q:.2f} x k trials)"
                for k, (u, q) in enumerate(
                    zip(tc["update_s"], tc["update_over_k_trials"], strict=True)
                )
            )
            + " |"
        )
        L.append(
            f"| next-touch selection over {tc['candidates']} candidates | "
            + ", ".join(
                f"{1e3 * x:.0f} ms ({q:.2f} x a trial)"
                for x, q in zip(tc["select_s"], tc["select_over_trial"], strict=True)
            )
            + " |"
        )
    ref = b.get("reference")
    if ref:
        a = ref["agreement"]
        L.append(
            f"| the authors' way: one cvxpy solve ({ref['solver']}, rebuilt per particle) | "
            f"median {1e3 * ref['median_solve_s']:.2f} ms, mean "
            f"{1e3 * ref['mean_solve_s']:.2f} ms ({ref['sampled_solves']} of the trial's QPs) |"
        )
        L.append(f"| solves per trial | {ref['solves_per_trial']:,} ({ref['solves_formula']}) |")
        L.append(
            f"| **reference trial** (median solve x solves) | **{b['reference_trial_s']:.0f} s** "
            f"({b['reference_trial_s'] / 60:.1f} min; from the mean "
            f"{ref['trial_s_from_mean']:.0f} s) |"
        )
        L.append(f"| **speed-up, one trial** | **{b['speedup']:.0f}x** |")
        L.append(f"| **speed-up, batched trials** | **{b['speedup_batched']:.0f}x** |")
        if "speedup_chunked" in b:
            L.append(
                f"| speed-up, trials in calls of {b['chunked']['chunk']} | "
                f"{b['speedup_chunked']:.0f}x |"
            )
        L.append(f"| speed-up, one float32 trial | {b['speedup_float32']:.0f}x |")
        L.append(
            f"| cvxpy vs ours, cost on the sampled QPs | {a['within_1e-3']}/{a['n']} within "
            f"1e-3 relative; median abs. rel. diff {a['median_abs_rel_diff']:.1e}, max "
            f"{a['max_abs_rel_diff']:.1e} |"
        )
    sc = b.get("scaling")
    if sc:
        L += [
            "",
            "Scaling of one trial (seconds; CPFGrasp and pair-loss parts measured inside "
            "the same runs):",
            "",
        ]
        for key in ("n_opp", "n_clp"):
            sw = sc[key]
            fixed = ", ".join(f"{k.replace('n_', 'N_')} {v}" for k, v in sw["fixed"].items())
            name = key.replace("n_", "N_")
            L.append(f"| {name} ({fixed}) | trial (s) | CPFGrasp (s) | pair losses (s) |")
            L.append("|---|---|---|---|")
            for v, t, a, p in zip(
                sw["values"], sw["total_s"], sw["cpf_s"], sw["pair_s"], strict=True
            ):
                L.append(f"| {v} | {t:.3f} | {a:.3f} | {p:.3f} |")
            e = sw["exponent"]
            eu = sw.get("exponent_upper") or {}
            L.append(
                f"| **fitted exponent** | {e['total_s']:.2f} | {e['cpf_s']:.2f} | "
                f"{e['pair_s']:.2f} |"
            )
            if eu:
                L.append(
                    f"| exponent, upper half | {eu['total_s']:.2f} | {eu['cpf_s']:.2f} | "
                    f"{eu['pair_s']:.2f} |"
                )
            L.append("")
        d = sc.get("dominant_at_paper_point")
        if d:
            fr = d["fractions"]
            L.append(
                f"At the paper's point (N_opp {c['n_opp']}, N_clp {c['n_clp']}) CPFGrasp "
                f"takes {100 * fr['cpf_s']:.0f}% of a trial, the pair losses "
                f"{100 * fr['pair_s']:.0f}%, the rest {100 * fr['other_s']:.0f}%."
            )
    if fig:
        L += ["", f"![bench scaling]({fig})"]
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument(
        "--sweep-trials",
        type=int,
        default=None,
        help="trials for the (extended) sweep (default: --trials)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--threads", type=int, default=None, help="torch threads (default: torch's default)"
    )
    ap.add_argument("--quick", action="store_true", help="smoke run: 3 trials, N_os 2, N_cs 5")
    ap.add_argument("--no-extended", action="store_true", help="only the paper's 2 x 2 sweep")
    ap.add_argument("--bench-quick", action="store_true", help="bench with its quick sizes")
    ap.add_argument("--bench-trials", type=int, default=None, help="batched trials in bench")
    ap.add_argument("--no-bench", action="store_true")
    ap.add_argument("--docs", default=str(REPO / "docs"))
    ap.add_argument("--json-dir", default=str(REPO / "out" / "reproduce"))
    ap.add_argument(
        "--speed-from",
        default=None,
        help="replace only the Speed section of results.md, from this `scope-torch bench "
        "--json` file (no runs)",
    )
    ap.add_argument(
        "--render-only",
        action="store_true",
        help="re-render results.md and the table/scaling figures from --json-dir (no runs)",
    )
    args = ap.parse_args(argv)
    if args.speed_from:
        return replace_speed_section(Path(args.speed_from), Path(args.docs))
    if args.render_only:
        return render(Path(args.json_dir), Path(args.docs))

    threads = set_threads(args.threads)
    trials = 3 if args.quick else args.trials
    sweep_trials = args.sweep_trials or trials
    ov = {"n_os": 2, "n_cs": 5} if args.quick else {}
    docs = Path(args.docs)
    figdir = docs / FIG
    figdir.mkdir(parents=True, exist_ok=True)
    jdir = Path(args.json_dir)
    jdir.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg() if hasattr(os, "getloadavg") else None
    t_all = time.perf_counter()
    timing: dict[str, float] = {}

    _log(f"CPFGrasp, {trials} trials")
    t0 = time.perf_counter()
    cpf = cpfgrasp.run(trials, args.seed, plot_dir=figdir)
    timing["cpfgrasp"] = time.perf_counter() - t0
    (jdir / "cpfgrasp.json").write_text(json.dumps(cpf, indent=1))

    _log(f"ablation, {trials} trials x 7 rows")
    t0 = time.perf_counter()
    res = ablation.run(trials, args.seed, quiet=False, plot_dir=figdir, **ov)
    abl, figs = res["rows"], dict(res["figures"])
    _log(f"ablation with the paper's protocol (truth at the nominal grasp), {trials} trials")
    abl_nom = ablation.run(trials, args.seed, quiet=False, truth="nominal", **ov)["rows"]
    (jdir / "ablation_nominal.json").write_text(json.dumps(abl_nom, indent=1))
    _log("penetration diagnostic (N_PP of every scored pair)")
    pen = penetration_diagnostic(trials, args.seed, ov)
    timing["ablation"] = time.perf_counter() - t0
    (jdir / "ablation.json").write_text(json.dumps(abl, indent=1))
    (jdir / "penetration.json").write_text(json.dumps(pen, indent=1))

    grid = list(PAPER_SWEEP) if args.no_extended else extended_grid()
    _log(f"sweep, {sweep_trials} trials x {len(grid)} configs")
    t0 = time.perf_counter()
    res = sweep.run(sweep_trials, args.seed, grid=grid, quiet=False, plot_dir=figdir, **ov)
    sweep_rows = res["rows"]
    figs.update(res["figures"])
    timing["sweep"] = time.perf_counter() - t0
    (jdir / "sweep.json").write_text(json.dumps(sweep_rows, indent=1))

    bench_res = None
    if not args.no_bench:
        _log("bench")
        t0 = time.perf_counter()
        bench_res = bench.run(
            threads=args.threads,
            quick=args.bench_quick or args.quick,
            trials=args.bench_trials,
            plot_dir=figdir,
            quiet=False,
            seed=args.seed,
        )
        bench_res["loadavg"] = [round(v, 2) for v in os.getloadavg()] if load0 else None
        timing["bench"] = time.perf_counter() - t0
        (jdir / "bench.json").write_text(json.dumps(bench_res, indent=1))
    timing["total"] = time.perf_counter() - t_all
    meta = {
        "argv": sys.argv[1:] if argv is None else list(argv),
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "torch": torch.__version__,
        "seed": args.seed,
        "trials": trials,
        "sweep_trials": sweep_trials,
        "overrides": ov,
        "threads": threads,
        "loadavg": list(load0) if load0 else None,
        "timing": timing,
        "figures": figs,
    }
    (jdir / "meta.json").write_text(json.dumps(meta, indent=1))
    (docs / "results.md").write_text(
        _markdown(meta, docs, cpf, abl, sweep_rows, bench_res, pen, abl_nom)
    )
    _log(f"wrote {docs / 'results.md'} in {timing['total']:.0f} s")
    return 0


def replace_speed_section(bench_json: Path, docs: Path) -> int:
    """Re-render the Speed section of results.md (up to the next "## " heading) from one bench
    JSON; the scaling figure is redrawn when the run has the sweeps."""
    from scope_torch import viz

    bench = json.loads(bench_json.read_text())
    if bench.get("scaling"):
        bench["scaling_figure"] = str(
            viz.plot_scaling(bench["scaling"], docs / FIG / "bench_scaling.png")
        )
    md = (docs / "results.md").read_text()
    head = "## Speed:"
    a = md.index(head)
    b = md.index("\n## ", a + len(head))
    md = md[:a] + "\n".join(speed_section(bench, docs)).rstrip("\n") + "\n" + md[b:]
    (docs / "results.md").write_text(md)
    _log(f"replaced the Speed section of {docs / 'results.md'} from {bench_json}")
    return 0


def render(jdir: Path, docs: Path) -> int:
    """results.md and the figures drawn from JSON (rows, sweep, scaling) from a previous run's
    out/reproduce/*.json; the figures that need the estimator's state (results, pose samples,
    CPFGrasp) are kept as they are."""
    from scope_torch import viz

    def load(name: str) -> Any:
        f = jdir / f"{name}.json"
        return json.loads(f.read_text()) if f.exists() else None

    meta = load("meta")
    cpf, abl, sweep, bench, pen = (
        load(n) for n in ("cpfgrasp", "ablation", "sweep", "bench", "penetration")
    )
    figdir = docs / FIG
    figs = meta["figures"]
    t, seed = meta["trials"], meta["seed"]
    figs["ablation"] = str(
        viz.plot_rows(
            abl,
            [", ".join(r["losses"]) for r in abl],
            figdir / "ablation.png",
            f"SCOPE ablation, simulator ({t} trials, seed {seed}) vs paper (real robot, 10 trials)",
        )
    )
    st = meta["sweep_trials"]
    figs["sweep"] = str(
        viz.plot_rows(
            sweep,
            [f"N_clp {r['n_clp']}, N_opp {r['n_opp']}" for r in sweep],
            figdir / "sweep.png",
            f"SCOPE sweep, simulator ({st} trials, seed {seed}) vs paper (real robot)",
        )
    )
    if len(sweep) > 4:
        figs["saturation"] = str(
            viz.plot_saturation(
                sweep,
                figdir / "sweep_saturation.png",
                f"E_agg over N_clp and N_opp (simulator, {st} trials, seed {seed})",
            )
        )
    if bench is not None and bench.get("scaling"):
        bench["scaling_figure"] = str(
            viz.plot_scaling(bench["scaling"], figdir / "bench_scaling.png")
        )
    abl_nom = load("ablation_nominal")
    (docs / "results.md").write_text(_markdown(meta, docs, cpf, abl, sweep, bench, pen, abl_nom))
    _log(f"re-rendered {docs / 'results.md'} from {jdir}")
    return 0


def _takeover(sw: dict[str, Any]) -> str:
    """Where the pair losses first cost more than CPFGrasp along a sweep, as a phrase."""
    for v, a, p in zip(sw["values"], sw["cpf_s"], sw["pair_s"], strict=True):
        if p > a:
            return f" and cost more than CPFGrasp from N_opp {v} on"
    return " but stay below CPFGrasp over the sweep"


def _saturation_text(sweep: list[dict[str, Any]]) -> str:
    """E_agg along the two extended lines, with the standard error of each value."""
    import statistics

    def se(r: dict[str, Any]) -> float:
        v = r["e_agg_per_trial"]
        return statistics.stdev(v) / len(v) ** 0.5 if len(v) > 1 else float("nan")

    def line(key: str, other: str, at: int) -> str:
        sel = sorted((r for r in sweep if r[other] == at), key=lambda r: r[key])
        return ", ".join(f"{r[key]}: {r['e_agg']:.2f} +- {se(r):.2f}" for r in sel)

    return (
        "E_agg (+- its standard error, the std of the per-trial E_agg over sqrt(trials)) along "
        f"N_clp at N_opp 10: {line('n_clp', 'n_opp', 10)}; along N_opp at N_clp 20: "
        f"{line('n_opp', 'n_clp', 20)}. Differences smaller than about twice the standard "
        "errors are not resolved by this many trials."
    )


def _rel(p: str | Path, docs: Path) -> str:
    return os.path.relpath(Path(p), docs).replace(os.sep, "/")


def speed_section(bench: dict[str, Any], docs: Path) -> list[str]:
    """The "## Speed" section of results.md from one ``scope-torch bench`` result."""
    L = ["## Speed: scope_torch against the authors' per-particle cvxpy solves", ""]
    L.append(
        "`scope-torch bench` times, in one run, one SCOPE trial at the paper's parameters "
        "and the authors' way of solving the same trial's QPs: one cvxpy problem per "
        "contact particle, `min_{a>=0} 1/2 (w - B a)^T S^-1 (w - B a)`, rebuilt and solved "
        "with cvxpy's default solver inside a Python loop. A sample of the trial's own QPs "
        "(from a CPFGrasp run over the trial's pose hypotheses) is timed and **scaled by "
        "the trial's count of solves** N_os x N_opp x N_cs x 2 objects x N_clp; their "
        "per-point penetration loop is not counted, so the reference is a lower bound on "
        "their trial time. The cvxpy optima are checked against ours on the same problems."
    )
    L.append("")
    fi = bench.get("fast") or {}
    if fi:
        L.append(
            "**The fast path** (`scope_torch.fast`): eager PyTorch spent most of a trial on "
            "per-op overhead (a CPFGrasp step was ~25 small ops, a trial 300 steps). Fused C++ "
            "kernels, built once per machine with `torch.utils.cpp_extension` and cached, now "
            "run every filter step of every (pose hypothesis, object) row in one call -- "
            "resampling, the motion model and its snap to the surface samples, and the "
            "friction-cone QP of each particle, memoised per (row, sample) so that a sample "
            "visited again is not solved again (this replaces the whole-region cost table, "
            "which scored every sample) -- plus the clustered penetration count and the "
            "stroke gap search. The eager path stays, and gives the same decisions: the same "
            "particles on fixed seeds (`tests/test_fast.py`, `scripts/identity_check.py`: 473 "
            "outputs, 0 differ at 1e-9), because the kernels compute the same closed-form "
            "candidates in the same precision, compiled without fused multiply-adds. Thread "
            "rule: the kernels use every core (their rows are independent), the small eager ops "
            "around them one thread (`ScopeConfig.num_threads`); the sweep below is the "
            "measurement behind it."
        )
        L.append("")
    fig = _rel(bench["scaling_figure"], docs) if "scaling_figure" in bench else None
    L.append(_bench_md(bench, fig))
    L.append("")
    c = bench["config"]
    sc = bench.get("scaling") or {}
    so, sl = sc.get("n_opp"), sc.get("n_clp")
    if so and sl:
        L.append(
            "Reading the scaling: CPFGrasp's cost grows with N_opp and N_clp (fitted "
            f"exponents {so['exponent']['cpf_s']:.2f} in N_opp, {sl['exponent']['cpf_s']:.2f} "
            "in N_clp; its arithmetic is linear in both); the pair losses cost N_opp^2 x "
            "N_clp^2 for L_C, L_F (every particle of every pose pair, one cdist) plus the "
            "penetration count over N_opp^2 placements (exponents "
            f"{so['exponent']['pair_s']:.2f} in N_opp, {sl['exponent']['pair_s']:.2f} in N_clp)."
        )
        L.append("")
    goals = []
    if bench.get("speedup") is not None:
        best = bench.get("speedup_best", bench["speedup"])
        goals.append(
            f"speed-up over the per-particle cvxpy loop >= 10,000x: "
            f"{'met' if bench['speedup'] >= 1e4 else '**not met**'} for one trial "
            f"({bench['speedup']:.0f}x; best {best:.0f}x)"
        )
    goals.append(
        f"one trial <= 80 ms: {'met' if bench['scope_trial_s'] <= 0.08 else '**not met**'} "
        f"({1e3 * bench['scope_trial_s']:.0f} ms)"
    )
    goals.append(
        f">= 25 trials/s batched: "
        f"{'met' if bench['batched_trials_per_s'] >= 25 else '**not met**'} "
        f"({bench['batched_trials_per_s']:.1f}/s)"
    )
    fr = (bench.get("nnls_per_s") or {}).get("fast.cone_fit", {}).get("float32")
    if fr is not None:
        goals.append(
            f"cone NNLS >= 10M problems/s float32: {'met' if fr >= 1e7 else '**not met**'} "
            f"({fr / 1e6:.1f}M/s, the fused kernel on {fi.get('kernel_threads')} thread(s); the "
            "eager, certified, differentiable `cone_nnls_from_frame` "
            f"{bench['nnls_per_s']['cone_nnls_from_frame']['float32'] / 1e6:.1f}M/s)"
        )
    L.append(
        "Goals in this run: "
        + "; ".join(goals)
        + f". Configuration: N_clp {c['n_clp']}, N_opp {c['n_opp']}, N_cs {c['n_cs']}, "
        f"N_os {c['n_os']}. Both sides of every ratio vary on this shared machine (see the "
        "note at the top of this page)."
    )
    L.append("")
    return L


def _markdown(
    meta: dict[str, Any], docs: Path, cpf, abl, sweep, bench, pen=None, abl_nom=None
) -> str:
    trials, sweep_trials, ov = meta["trials"], meta["sweep_trials"], meta["overrides"]
    threads, load0, timing, figs = meta["threads"], meta["loadavg"], meta["timing"], meta["figures"]
    seed = meta["seed"]
    full = next(r for r in abl if r["losses"] == ["L_P", "L_C", "L_F"])
    paper_grid = [r for r in sweep if (r["n_clp"], r["n_opp"]) in PAPER_SWEEP]
    cmd = "python scripts/reproduce_paper.py " + " ".join(meta["argv"])
    L: list[str] = []
    L.append("# Results: the paper's experiments on the simulated rig")
    L.append("")
    L.append(
        f"Produced by `{cmd.strip()}` on "
        f"{meta['date']}: {trials} trials per "
        f"ablation row, {sweep_trials} per sweep row, seed {seed}, torch "
        f"{meta['torch']}, {threads} thread(s)"
        + (
            f", machine load average {', '.join(f'{v:.1f}' for v in load0)} at start"
            if load0
            else ""
        )
        + f". Wall time {timing['total'] / 60:.1f} min ("
        + ", ".join(f"{k} {v:.0f} s" for k, v in timing.items() if k != "total")
        + ")."
    )
    if meta.get("bench_rerun"):
        L.append("")
        L.append(
            f"The speed section below comes from a re-run of the benchmark alone on "
            f"{meta['bench_rerun']} (1 thread"
            + (f"; {meta['bench_rerun_note']}" if meta.get("bench_rerun_note") else "")
            + ")."
        )
    if ov:
        L.append("")
        L.append(f"**Smoke run with reduced parameters {ov}: not the paper's configuration.**")
    L.append("")
    L.append(
        "Each table row is one CLI command; for example `scope-torch eval ablation --trials "
        f"{trials} --seed {seed} --json out/ablation.json --plot docs/figures`, "
        "`scope-torch eval sweep --extended ...`, `scope-torch eval cpfgrasp ...` and "
        "`scope-torch bench --json out/bench.json --plot docs/figures`."
    )
    L.append("")
    L.append("## Read this first: the simulator is not the paper's robot")
    L.append("")
    L.append(
        "The paper's numbers come from two real Franka Panda arms, 3D-printed objects and 10 "
        "trials whose ground truth was one fixed, calibrated crosshair grasp. Ours come from "
        "`scope_torch.sim`: simulated Panda kinematics, the same object shapes, simulated "
        "force-torque and joint-torque noise with the paper's calibration, and **true in-hand "
        "poses drawn uniformly in the prior box** (translation +-3 cm, +-1 cm for the poker, "
        "rotation +-45 deg), so every trial starts from a different truth, many of them near "
        "the box edge (the paper's protocol, one fixed grasp at the box centre, has its own "
        "section below). One contact also leaves the tool's pose **partly ambiguous** (poses that "
        "slide or turn the tool about the contact explain the same wrenches and keep the "
        "losses near zero), which shows up as the large tool-rotation spread below. The "
        "paper's rows are printed beside ours for orientation: they are not a target the "
        "simulator is expected to reproduce, and a gap between the two is not by itself a bug "
        "in either."
    )
    L.append("")
    # CPFGrasp
    p = cpf["paper"]
    L.append("## CPFGrasp (hex key, known grasp)")
    L.append("")
    L.append("| | mean error (mm) | std (mm) |")
    L.append("|---|---|---|")
    L.append(
        f"| **scope_torch (sim)**, weighted-mean particle, {cpf['trials']} trials | "
        f"{cpf['mean_error_mm']:.2f} | {cpf['std_error_mm']:.2f} |"
    )
    L.append(
        f"| scope_torch (sim), median over trials | {cpf.get('median_error_mm', float('nan')):.2f}"
        " | |"
    )
    L.append(f"| scope_torch (sim), best particle | {cpf['best_particle_error_mm']:.2f} | |")
    L.append(f"| paper (robot, 5 trials) | {p['mean_error_mm']:.2f} | {p['std_error_mm']:.2f} |")
    L.append("")
    bad = cpf.get("inconsistent_trials") or []
    per = cpf["per_trial"]
    txt = (
        f"Particle spread (weighted RMS about the mean, a measure of ambiguity): "
        f"{cpf['spread_mm']:.2f} mm. All {cpf['trials']} trials in one batched call: "
        f"{cpf['elapsed_s']:.2f} s. "
    )
    if bad:
        worst = ", ".join(
            f"trial {i}: {per[i]['mean_error_mm']:.1f} mm, best-particle cost "
            f"{per[i]['best_cost']:.0f}, spread {per[i]['spread_mm']:.1f} mm"
            for i in bad
        )
        txt += (
            f"The mean is dominated by {len(bad)} failed trial(s) ({worst}): the best "
            f"particle's whitened QP cost is above {cpf['consistent_cost_threshold']} (the "
            "99.9% quantile of chi^2 with 3 degrees of freedom, what the true contact gives), "
            "i.e. the paper's uniform initialisation of 40 particles with +-5 mm steps never "
            "reached the contacted face and the filter settled on a point that does not explain "
            "the wrench. The other trials average "
            f"{cpf['mean_error_mm_consistent']:.2f} mm. CPFConfig(init='scored') (not the "
            "paper's method) starts from the best-scoring surface samples instead. "
        )
    n_exact = sum(t["best_error_mm"] < 1e-6 for t in per)
    txt += (
        "The simulated contact is exact and its noise follows the paper's calibration; it is "
        "also drawn from the object's surface samples, the same set the particles live on, so "
        f"the exact contact is one of the filter's candidates (best-particle error 0 mm in "
        f"{n_exact} of {len(per)} trials): an optimistic setting next to a real surface."
    )
    L.append(txt)
    if "figure" in cpf:
        L.append("")
        L.append(f"![CPFGrasp initial and final particles]({_rel(cpf['figure'], docs)})")
    L.append("")
    # main result
    L.append("## SCOPE, all three losses (the paper's main experiment)")
    L.append("")
    L.append(_table([full], [("Losses", lambda r: ", ".join(r["losses"]))]))
    L.append("")
    L.append(
        f"Per-trial E_agg: {', '.join(f'{v:.2f}' for v in full['e_agg_per_trial'])}. "
        f"Batched over the {full['trials']} trials: {full['elapsed_s']:.1f} s."
    )
    L.append("")
    if "results" in figs:
        L.append(
            "The paper's results figure, on trial 0 (top: weighted mean error per "
            "iteration, +-2 sigma shaded; middle and bottom: error in [x, z, theta]_E of "
            "every pose particle, the initial distribution shaded grey; right: L_C of the "
            f"kept pose pairs against their translation error after SCOPE, all "
            f"{full['trials']} trials):"
        )
        L.append("")
        L.append(f"![SCOPE results]({_rel(figs['results'], docs)})")
        L.append("")
    if "pose_samples" in figs:
        L.append(
            "The paper's first figure: pose particles drawn as object outlines in each "
            "hand plane, from the initial distribution (left) and after the last iteration "
            "(right), trial 0:"
        )
        L.append("")
        L.append(f"![pose samples]({_rel(figs['pose_samples'], docs)})")
        L.append("")
    if abl_nom:
        nom = next(r for r in abl_nom if r["losses"] == ["L_P", "L_C", "L_F"])
        base = next(r for r in abl_nom if r["losses"] == ["L_P"])
        L.append("## The paper's protocol: one fixed true grasp at the centre of the box")
        L.append("")
        L.append(
            "The paper's ground truth was the same crosshair grasp in every trial, with the "
            "random initial box centred on it. `--truth nominal` does the same on the "
            "simulator (the tool at its nominal grasp, the poker within its mounting "
            f"calibration; same {nom['trials']} contacts' seed, same initialisation); every "
            "ablation row of it:"
        )
        L.append("")
        L.append(_table(abl_nom, [("Losses", lambda r: ", ".join(r["losses"]))]))
        L.append("")
        L.append(
            f"With all three losses E_agg is {nom['e_agg']:.2f} against the paper's 3.20 on "
            f"the robot, against {full['e_agg']:.2f} with true poses spread over the box. "
            "This protocol favours any estimate drawn towards the box centre: the L_P row "
            "(L_P is zero for most pairs, so the kept pairs are mostly the pose noise "
            "model's random walk from the initial box) already reaches "
            f"E_agg {base['e_agg']:.2f}; the losses' contribution is the gap between the two "
            "rows. The box protocol (the rest of this page) has no such help, which is why it "
            "is the library's default."
        )
        L.append("")
    # ablation
    L.append("## Ablation over L_P, L_C, L_F")
    L.append("")
    L.append(
        f"Same {trials} simulated trials and seed for every row; mean and std over trials; "
        "E_agg of the means, as in the paper (translations in cm, rotations in rad times "
        "the radii of gyration 5.25 cm and 5 cm)."
    )
    L.append("")
    L.append(_table(abl, [("Losses", lambda r: ", ".join(r["losses"]))]))
    L.append("")
    for n in _ablation_notes(abl, pen):
        L.append(f"- {n}")
    L.append("")
    if "ablation" in figs:
        L.append(f"![ablation]({_rel(figs['ablation'], docs)})")
        L.append("")
    # sweep
    L.append("## Sweep over N_clp and N_opp")
    L.append("")
    L.append(_table(paper_grid, [("N_clp", lambda r: r["n_clp"]), ("N_opp", lambda r: r["n_opp"])]))
    L.append("")
    ext = [r for r in sweep if (r["n_clp"], r["n_opp"]) not in PAPER_SWEEP]
    if ext:
        L.append(
            f"Extended upward (same {sweep_trials} trials; N_clp at N_opp 10, N_opp at N_clp 20):"
        )
        L.append("")
        L.append(
            _table(
                sorted(sweep, key=lambda r: (r["n_opp"] != 10, r["n_clp"], r["n_opp"])),
                [("N_clp", lambda r: r["n_clp"]), ("N_opp", lambda r: r["n_opp"])],
            )
        )
        L.append("")
        L.append("| N_clp | N_opp | time for all trials (s) |")
        L.append("|---|---|---|")
        for r in sweep:
            L.append(f"| {r['n_clp']} | {r['n_opp']} | {r['elapsed_s']:.1f} |")
        L.append("")
    if ext:
        L.append(_saturation_text(sweep))
        L.append("")
    for key in ("sweep", "saturation"):
        if key in figs:
            L.append(f"![{key}]({_rel(figs[key], docs)})")
            L.append("")
    # bench
    if bench is not None:
        L += speed_section(bench, docs)
    # GPU
    L.append("## GPU")
    L.append("")
    L.append(
        "`--device cuda` on `bench` and `eval` moves the events and objects with "
        "`.to(device=...)` (`ContactEvent.to`, `ArmMeasurement.to`, `ObjectModel.to` exist) and "
        "runs the same code; on a machine without CUDA both commands stop with `CUDA not "
        "available`. This machine has no GPU, so the CUDA path is untested here. `Scope.run` "
        "draws its generator and every random tensor on the event's device; NNLS, the SDF, "
        "the surface tables and the resampler follow their inputs' device. A CUDA run is "
        "still to be done on a machine that has one."
    )
    L.append("")
    L.append("## What is not reproduced")
    L.append("")
    L.append("- The real robot, its calibration and its fixed crosshair ground truth (see above).")
    L.append(
        "- The paper's figures were drawn from one of its trials; ours from trial 0 of the "
        "simulated set."
    )
    L.append(
        "- The authors' full per-trial time: only their QP solves are timed; their "
        "penetration loop would add to it."
    )
    L.append("")
    return "\n".join(L)


if __name__ == "__main__":
    sys.exit(main())

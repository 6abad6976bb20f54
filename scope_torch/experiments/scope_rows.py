"""The SCOPE evaluations' rows (``eval ablation``, ``eval sweep``; the row of ``eval refine`` and
``eval prior`` too): SCOPE batched over the same simulated trials once per config, one row per
config in the paper's layout (mean and std per column, E_agg), and the paper's own tables.

The simulator is not the paper's robot: it draws the true in-hand poses uniformly in the prior
box (the paper's ground truth was one fixed crosshair grasp; ``truth="nominal"`` is that
protocol), and a single contact leaves the tool's pose partly ambiguous, so the paper's rows are
there for orientation, not as a target that the simulator reproduces.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import torch

from .. import metrics
from ..losses import PAIR_LOSSES
from ..progress import progress
from ..scope import Scope
from .common import cpu, on_device

__all__ = [
    "COLUMNS",
    "EXTENDED_N_CLP",
    "EXTENDED_N_OPP",
    "EXTENDED_SWEEP",
    "LOSS_SHORT",
    "PAPER_ABLATION",
    "PAPER_ABLATION_STD",
    "PAPER_SWEEP",
    "PAPER_SWEEP_STD",
    "eval_scope_rows",
    "extended_grid",
    "format_rows",
    "merge_rows",
    "overrides",
    "paper_row",
    "scope_figures",
    "summary_row",
]

COLUMNS = ("poker_trans_cm", "poker_rot_deg", "tool_trans_cm", "tool_rot_deg")
LOSS_SHORT = {name: loss.symbol for name, loss in PAIR_LOSSES.items()}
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
# ... and its standard deviations of the same four columns
PAPER_ABLATION_STD: dict[tuple[str, ...], tuple[float, float, float, float]] = {
    ("penetration",): (0.13, 5.12, 0.93, 11.59),
    ("contact",): (0.17, 1.79, 0.12, 1.52),
    ("force",): (0.19, 1.90, 0.15, 1.25),
    ("penetration", "contact"): (0.21, 2.61, 0.21, 1.55),
    ("contact", "force"): (0.15, 1.64, 0.07, 1.05),
    ("penetration", "force"): (0.21, 1.95, 0.13, 1.15),
    ("penetration", "contact", "force"): (0.15, 1.76, 0.13, 1.48),
}
PAPER_SWEEP: dict[tuple[int, int], tuple[float, float, float, float, float]] = {
    (10, 5): (0.92, 15.08, 1.61, 15.57, 5.27),
    (10, 10): (0.90, 8.74, 1.03, 18.75, 4.37),
    (20, 5): (0.92, 11.08, 1.00, 12.22, 4.00),
    (20, 10): (1.03, 4.94, 1.16, 6.44, 3.20),
}
PAPER_SWEEP_STD: dict[tuple[int, int], tuple[float, float, float, float]] = {
    (10, 5): (0.14, 1.59, 0.03, 0.40),
    (10, 10): (0.17, 1.76, 0.10, 1.22),
    (20, 5): (0.13, 1.47, 0.082, 0.35),
    (20, 10): (0.15, 1.76, 0.13, 1.48),
}
# `eval sweep --extended`: the paper's grid plus one line up each axis through its defaults
EXTENDED_N_CLP = (10, 20, 40, 80)
EXTENDED_N_OPP = (5, 10, 20, 40)
EXTENDED_SWEEP: tuple[tuple[int, int], ...] = ()  # filled below


def extended_grid(
    n_clp: tuple[int, ...] = EXTENDED_N_CLP,
    n_opp: tuple[int, ...] = EXTENDED_N_OPP,
    at_clp: int = 20,
    at_opp: int = 10,
) -> list[tuple[int, int]]:
    """The paper's 2 x 2 grid, N_clp up to ``max(n_clp)`` at N_opp = ``at_opp`` and N_opp up to
    ``max(n_opp)`` at N_clp = ``at_clp`` (two 1-D lines instead of the full product, whose
    corner N_clp 80 x N_opp 40 costs 256 times the paper's pair losses)."""
    grid = list(PAPER_SWEEP)
    grid += [(a, at_opp) for a in n_clp]
    grid += [(at_clp, b) for b in n_opp]
    out: list[tuple[int, int]] = []
    for g in grid:
        if g not in out:
            out.append(g)
    return sorted(out)


EXTENDED_SWEEP = tuple(extended_grid())


def paper_row(means: tuple[float, ...], stds: tuple[float, ...]) -> tuple[dict, dict]:
    """A paper table row as ``(means by column and "e_agg", stds by column)``."""
    p = dict(zip((*COLUMNS, "e_agg"), means, strict=True))
    return p, dict(zip(COLUMNS, stds, strict=True))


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


class _RecordingScope(Scope):
    """A Scope that also keeps its initial pose particles (``.init_xzt``) for the figures.

    It only observes ``Scope._sample_init``: the particles, the random stream and the result
    are those of a plain ``Scope``. If that hook ever goes away, ``init_xzt`` stays empty and the
    figures start at iteration 1.
    """

    def __init__(self, config: Any) -> None:
        super().__init__(config)
        self.init_xzt: dict[str, torch.Tensor] = {}

    def _sample_init(self, k, event, gen, dtype):  # type: ignore[override]
        x = super()._sample_init(k, event, gen, dtype)
        self.init_xzt[k] = x.detach().clone()
        return x


def eval_scope_rows(
    events: Any,
    configs: list[Any],
    seed: int = 0,
    quiet: bool = True,
    refine: bool = False,
    results: list | None = None,
    keep: set[int] | None = None,
    desc: str = "configs",
    device: Any = None,
) -> list[dict[str, Any]]:
    """Run SCOPE batched over the trials of ``events`` once per config; one row per config.

    ``results``: a list that receives ``(config index, ScopeResult, initial particles)`` for
    the configs in ``keep`` (all when ``keep`` is None) -- for the figures.
    """
    del refine  # kept for callers of the earlier signature
    rows = []
    for i, cfg in enumerate(progress(configs, desc=desc, quiet=quiet)):
        scope = _RecordingScope(cfg)
        t0 = time.perf_counter()
        res = on_device(lambda s=scope: s.run_batch(events, seed=seed), device)
        el = time.perf_counter() - t0
        errs = metrics.pose_errors(res, events.truth)
        errs = cpu(errs)
        row = summary_row(errs, res.radius_of_gyration)
        row["per_trial"] = {
            f"{k}_{m}": torch.as_tensor(errs[k][m]).reshape(-1).tolist()
            for k in ("poker", "tool")
            for m in ("trans_cm", "rot_deg")
        }
        row["elapsed_s"] = el
        row["trials"] = int(events.batch_shape[0])
        row["threads"] = torch.get_num_threads()
        rows.append(row)
        if results is not None and (keep is None or i in keep):
            results.append((i, res, dict(scope.init_xzt) or None))
    return rows


def merge_rows(parts: list[tuple[int, dict[str, Any]]]) -> dict[str, Any]:
    """One row (:func:`summary_row`, with or without :func:`eval_scope_rows`' ``per_trial``)
    from the same row of several chunks of trials, given as ``[(trials, row)]``: per-trial
    lists concatenated; each column's mean and std over all trials (from the per-trial values
    where the row has them, else pooled from the chunks' means and stds,
    :func:`.cluster.pool`); E_agg, linear in the column means, the trial-weighted mean of the
    chunks'; ``elapsed_s`` (``elapsed_all_s`` per repeat) summed; the rest the first chunk's."""
    from .cluster import pool

    rows = [r for _, r in parts]
    ws = [w for w, _ in parts]
    out = dict(rows[0])
    for c in COLUMNS:
        if all("per_trial" in r for r in rows):
            v = torch.tensor([x for r in rows for x in r["per_trial"][c]], dtype=torch.float64)
            out[c] = {"mean": float(v.mean()), "std": float(v.std()) if v.numel() > 1 else 0.0}
        else:
            m, sd = pool([(w, r[c]["mean"], r[c]["std"]) for w, r in parts])
            out[c] = {"mean": m, "std": sd}
    if "per_trial" in out:
        out["per_trial"] = {c: [x for r in rows for x in r["per_trial"][c]] for c in COLUMNS}
    out["e_agg"] = sum(w * r["e_agg"] for w, r in parts) / sum(ws)
    out["e_agg_per_trial"] = [x for r in rows for x in r["e_agg_per_trial"]]
    if "elapsed_s" in out:
        out["elapsed_s"] = sum(r["elapsed_s"] for r in rows)
    if "elapsed_all_s" in out:
        out["elapsed_all_s"] = [
            sum(t) for t in zip(*(r["elapsed_all_s"] for r in rows), strict=True)
        ]
    if "trials" in out:
        out["trials"] = sum(ws)
    return out


def merge_table(done: list[tuple[int, int, dict[str, Any]]]) -> dict[str, Any]:
    """The chunks ``[(first, trials, result)]`` of an ablation or a sweep (``{"rows": [...]}``)
    as one run's result: :func:`merge_rows` row by row, ``trials`` summed, no figures."""
    out = dict(done[0][2])
    out["trials"] = sum(k for _, k, _ in done)
    out["rows"] = [
        merge_rows([(k, r["rows"][i]) for _, k, r in done]) for i in range(len(out["rows"]))
    ]
    out["figures"] = {}
    return out


def overrides(n_os=None, n_cs=None, n_clp=None, n_opp=None, **extra: Any) -> dict[str, Any]:
    """ScopeConfig overrides: the given (not None) ones of N_os, N_cs, N_clp, N_opp and
    ``extra``."""
    out = {
        k: v
        for k, v in dict(n_os=n_os, n_cs=n_cs, n_clp=n_clp, n_opp=n_opp).items()
        if v is not None
    }
    out.update(extra)
    return out


def scope_figures(
    result: Any,
    events: Any,
    plot_dir: str | Path,
    init: dict[str, torch.Tensor] | None = None,
    prefix: str = "",
    trial: int = 0,
) -> dict[str, str]:
    """The paper's results figure and first figure (initial / final pose samples) for one
    batched SCOPE run: ``{prefix}results.png`` and ``{prefix}pose_samples.png``."""
    from ..viz import plot_pose_samples, plot_results

    d = Path(plot_dir)
    d.mkdir(parents=True, exist_ok=True)
    res = result
    ev = events
    if events.poker.T_world_ee.device.type != "cpu":
        ev = events.to(device="cpu")
    truth = ev.truth
    init_cpu = None if init is None else {k: v.cpu() for k, v in init.items()}
    return {
        "results": str(plot_results(res, truth, d / f"{prefix}results.png", trial, init_cpu)),
        "pose_samples": str(
            plot_pose_samples(res, ev, d / f"{prefix}pose_samples.png", init_cpu, trial)
        ),
    }


def format_table(header: str, res: dict[str, Any], label: Any) -> str:
    """An evaluation's text: ``header``, the config overrides (if any), ``res["rows"]`` by
    :func:`format_rows` with ``label`` and the figures written."""
    lines = [header]
    if res["options"]["overrides"]:
        lines.append(f"config overrides: {res['options']['overrides']}")
    lines.append(format_rows(res["rows"], label))
    lines += [f"figure ({k}): {v}" for k, v in res.get("figures", {}).items()]
    return "\n".join(lines)


def format_rows(rows: list[dict[str, Any]], label: Any, width: int = 22) -> str:
    """Rows in the paper's layout (mean +- std per column, E_agg), each followed by the paper's
    row (mean +- std, real robot) where it has one."""
    head = (
        f"{'':{width}s}{'poker cm':>15s}{'poker deg':>16s}{'tool cm':>15s}{'tool deg':>16s}"
        f"{'E_agg':>8s}"
    )
    lines = [head]
    for r in rows:
        name = label(r)
        cells = "".join(
            f"{r[c]['mean']:{8 if 'rot' in c else 7}.2f} +-{r[c]['std']:5.2f}" for c in COLUMNS
        )
        lines.append(f"{name:{width}s}{cells}{r['e_agg']:8.2f}")
        if "paper" in r:
            p, ps = r["paper"], r.get("paper_std", {})
            cells = "".join(
                f"{p[c]:{8 if 'rot' in c else 7}.2f} +-{ps[c]:5.2f}"
                if c in ps
                else f"{p[c]:{8 if 'rot' in c else 7}.2f}       "
                for c in COLUMNS
            )
            lines.append(f"{'  paper (real robot)':{width}s}{cells}{p['e_agg']:8.2f}")
    return "\n".join(lines)

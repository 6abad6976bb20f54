"""Experiment ``scope-torch eval sweep``: the paper's hyperparameter sweep over N_clp x N_opp.

SCOPE with every (N_clp, N_opp) of the grid on the same simulated dual-arm trials and the same
seed; the paper's 2 x 2 grid by default, ``--extended`` adds one line up each axis through the
paper's point (where accuracy saturates). JSON: ``{"experiment", "seed", "trials", "options",
"rows", "figures"}``; every row has the per-object ``trans_cm`` / ``rot_deg`` columns (mean,
std), ``e_agg``, ``n_clp``, ``n_opp`` and, on the paper's grid, the paper's row.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path
from typing import Any

import torch

from ..scope import ScopeConfig
from .common import (
    add_common,
    add_device,
    add_objects,
    add_scope_options,
    add_truth,
    figure_command,
    formatter,
    options,
    positive_ints,
    sample_events,
)
from .scope_rows import (
    EXTENDED_N_CLP,
    EXTENDED_N_OPP,
    PAPER_SWEEP,
    PAPER_SWEEP_STD,
    eval_scope_rows,
    extended_grid,
    format_table,
    merge_table,
    overrides,
    paper_row,
)

__all__ = ["add_parser", "format", "grid_of", "merge", "run"]


def grid_of(
    n_clp: tuple[int, ...] | None = None,
    n_opp: tuple[int, ...] | None = None,
    extended: bool = False,
) -> list[tuple[int, int]]:
    """The (N_clp, N_opp) grid of the command: ``n_clp x n_opp`` (default the paper's
    ``(10, 20) x (5, 10)``), or with ``extended`` the two lines of :func:`extended_grid`
    through the given values (default 10..80 and 5..40)."""
    if not extended:
        return list(itertools.product(n_clp or (10, 20), n_opp or (5, 10)))
    return extended_grid(n_clp or EXTENDED_N_CLP, n_opp or EXTENDED_N_OPP)


def run(
    trials: int = 10,
    seed: int = 0,
    n_clp: tuple[int, ...] | None = None,
    n_opp: tuple[int, ...] | None = None,
    extended: bool = False,
    grid: list[tuple[int, int]] | None = None,
    tool: str = "wrench",
    poker: str = "poker",
    truth: str = "box",
    n_os: int | None = None,
    n_cs: int | None = None,
    plot_dir: str | Path | None = None,
    fig_name: str = "sweep",
    device: Any = None,
    quiet: bool = True,
    first: int = 0,
) -> dict[str, Any]:
    """The sweep as a JSON-ready dict: one row per (N_clp, N_opp) of ``grid`` (default
    :func:`grid_of` ``(n_clp, n_opp, extended)``) on the same simulated trials and the same
    SCOPE seed, with the seed, the trials, the options and the figures.

    ``plot_dir``: ``{fig_name}.png`` (rows beside the paper) and, with more than the 2 x 2
    grid, ``{fig_name}_saturation.png`` (E_agg over N_clp and N_opp). ``first``: the trials
    ``first .. first + trials - 1`` of the run (one chunk, :mod:`.cluster`): their events are
    those of the whole run, SCOPE's stream is seeded with ``seed + first``.
    """
    if grid is None:
        grid = grid_of(n_clp, n_opp, extended)
    grid = [(int(a), int(b)) for a, b in grid]
    ov = overrides(n_os=n_os, n_cs=n_cs)
    events = sample_events(trials, seed, tool, poker, quiet, device, truth, first)
    rows = eval_scope_rows(
        events,
        [ScopeConfig(n_clp=a, n_opp=b, **ov) for a, b in grid],
        seed + first,
        quiet,
        desc="sweep rows",
        device=device,
    )
    for (a, b), row in zip(grid, rows, strict=True):
        row["n_clp"], row["n_opp"] = a, b
        if (a, b) in PAPER_SWEEP:
            row["paper"], row["paper_std"] = paper_row(PAPER_SWEEP[(a, b)], PAPER_SWEEP_STD[(a, b)])
    figs: dict[str, str] = {}
    if plot_dir is not None:
        from ..viz import plot_rows, plot_saturation  # matplotlib: only for figures

        d = Path(plot_dir)
        d.mkdir(parents=True, exist_ok=True)
        figs["sweep"] = str(
            plot_rows(
                rows,
                [f"N_clp {r['n_clp']}, N_opp {r['n_opp']}" for r in rows],
                d / f"{fig_name}.png",
                f"SCOPE sweep, simulator ({trials} trials, seed {seed}) vs paper (real robot)",
            )
        )
        if len(rows) > 4:
            figs["saturation"] = str(
                plot_saturation(
                    rows,
                    d / f"{fig_name}_saturation.png",
                    f"E_agg over N_clp and N_opp (simulator, {trials} trials, seed {seed})",
                )
            )
    return {
        "experiment": "sweep",
        "trials": int(trials),
        "seed": int(seed),
        "options": options(
            grid=grid,
            extended=bool(extended),
            tool=tool,
            poker=poker,
            truth=truth,
            overrides=ov,
            device=str(device or "cpu"),
            plot_dir=plot_dir,
            threads=torch.get_num_threads(),
        ),
        "rows": rows,
        "figures": figs,
    }


#: the chunks of one run merged (:mod:`.cluster`)
merge = merge_table


def _label(r: dict[str, Any]) -> str:
    return f"N_clp {r['n_clp']:>2d}, N_opp {r['n_opp']:>2d}"


def format(res: dict[str, Any]) -> str:  # noqa: A001 - the experiments' common interface
    """The sweep table (paper's layout) with the figures written."""
    o = res["options"]
    header = (
        f"SCOPE sweep over N_clp x N_opp on the simulator ({res['trials']} trials, seed "
        f"{res['seed']}, {o['threads']} thread(s), {o['device']}, truth {o['truth']}); the "
        "paper's row below each of its four"
    )
    return format_table(header, res, _label)


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``sweep`` on an argparse ``subparsers``; returns its parser."""
    s = subparsers.add_parser(
        "sweep",
        help="SCOPE over N_clp x N_opp (the paper's hyperparameter sweep)",
        description=__doc__,
        formatter_class=formatter(),
    )
    add_common(s)
    add_device(s)
    add_objects(s)
    s.add_argument(
        "--n-clp",
        type=positive_ints,
        default=None,
        help="N_clp values, comma-separated (default 10,20; --extended: 10,20,40,80)",
    )
    s.add_argument(
        "--n-opp",
        type=positive_ints,
        default=None,
        help="N_opp values, comma-separated (default 5,10; --extended: 5,10,20,40)",
    )
    s.add_argument(
        "--extended",
        action="store_true",
        help="the paper's grid plus N_clp 10..80 at N_opp 10 and N_opp 5..40 at N_clp 20 "
        "(where accuracy saturates)",
    )
    add_truth(s)
    add_scope_options(s, "n_os", "n_cs")
    s.add_argument("--plot", default=None, help="folder for the figures")
    s.set_defaults(func=_cmd)
    return s


def _cmd(args: argparse.Namespace) -> int:
    names = ("n_clp", "n_opp", "extended", "tool", "poker", "truth", "n_os", "n_cs", "quiet")
    return figure_command(args, sys.modules[__name__], names)

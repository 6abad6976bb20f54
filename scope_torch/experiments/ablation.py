"""Experiment ``scope-torch eval ablation``: the paper's loss ablation on the simulator.

The seven combinations of the pair losses L_P (penetration), L_C (contact), L_F (force) on the
same simulated dual-arm trials and the same seed, each row beside the paper's real-robot row.
JSON: ``{"experiment", "seed", "trials", "options", "rows", "figures"}``; every row has the
per-object ``trans_cm`` / ``rot_deg`` columns (mean, std), ``e_agg``, its ``losses`` and the
paper's row.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path
from typing import Any

import torch

from ..losses import LOSS_NAMES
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
    sample_events,
)
from .scope_rows import (
    LOSS_SHORT,
    PAPER_ABLATION,
    PAPER_ABLATION_STD,
    eval_scope_rows,
    format_table,
    merge_table,
    overrides,
    paper_row,
    scope_figures,
)

__all__ = ["add_parser", "format", "merge", "run"]


def run(
    trials: int = 10,
    seed: int = 0,
    tool: str = "wrench",
    poker: str = "poker",
    truth: str = "box",
    n_os: int | None = None,
    n_cs: int | None = None,
    n_clp: int | None = None,
    n_opp: int | None = None,
    plot_dir: str | Path | None = None,
    device: Any = None,
    quiet: bool = True,
    first: int = 0,
) -> dict[str, Any]:
    """The ablation as a JSON-ready dict: one row per loss combination (the paper's order) on
    the same simulated trials and the same SCOPE seed, with the seed, the trials, the options
    (``overrides``: the ScopeConfig fields set) and the figures.

    ``truth``: "box" (true poses uniform in the prior box) or "nominal" (the paper's protocol,
    see ``TRUTH_PROTOCOLS``). ``plot_dir``: ``ablation.png`` (every row beside the paper's) and,
    for the row with all three losses (the paper's main experiment), ``results.png`` and
    ``pose_samples.png``. ``first``: the trials ``first .. first + trials - 1`` of the run (one
    chunk, :mod:`.cluster`): their events are those of the whole run, SCOPE's stream is seeded
    with ``seed + first``.
    """
    ov = overrides(n_os=n_os, n_cs=n_cs, n_clp=n_clp, n_opp=n_opp)
    combos = [c for r in (1, 2, 3) for c in itertools.combinations(LOSS_NAMES, r)]
    order = [c for c in PAPER_ABLATION if c in combos]
    events = sample_events(trials, seed, tool, poker, quiet, device, truth, first)
    kept: list = []
    full = order.index(tuple(LOSS_NAMES))
    rows = eval_scope_rows(
        events,
        [ScopeConfig(losses=c, **ov) for c in order],
        seed + first,
        quiet,
        results=kept if plot_dir is not None else None,
        keep={full},
        desc="ablation rows",
        device=device,
    )
    for c, row in zip(order, rows, strict=True):
        row["losses"] = [LOSS_SHORT[x] for x in c]
        row["paper"], row["paper_std"] = paper_row(PAPER_ABLATION[c], PAPER_ABLATION_STD[c])
    figs: dict[str, str] = {}
    if plot_dir is not None:
        from ..viz import plot_rows  # matplotlib: only when figures are asked for

        Path(plot_dir).mkdir(parents=True, exist_ok=True)
        figs["ablation"] = str(
            plot_rows(
                rows,
                [", ".join(r["losses"]) for r in rows],
                Path(plot_dir) / "ablation.png",
                f"SCOPE ablation, simulator ({trials} trials, seed {seed}) vs paper "
                "(real robot, 10 trials)",
            )
        )
        for _i, res, init in kept:
            figs.update(scope_figures(res, events, plot_dir, init))
    return {
        "experiment": "ablation",
        "trials": int(trials),
        "seed": int(seed),
        "options": options(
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


def format(res: dict[str, Any]) -> str:  # noqa: A001 - the experiments' common interface
    """The ablation table (paper's layout) with the figures written."""
    o = res["options"]
    header = (
        f"SCOPE ablation on the simulator ({res['trials']} trials, seed {res['seed']}, "
        f"{o['threads']} thread(s), {o['device']}, truth {o['truth']}); mean +- std over "
        "trials; the paper's real-robot row (10 trials) below each"
    )
    return format_table(header, res, lambda r: ", ".join(r["losses"]))


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``ablation`` on an argparse ``subparsers``; returns its parser."""
    s = subparsers.add_parser(
        "ablation",
        help="SCOPE with each combination of the losses L_P, L_C, L_F (the paper's ablation)",
        description=__doc__,
        formatter_class=formatter(),
    )
    add_common(s)
    add_device(s)
    add_objects(s)
    add_truth(s)
    add_scope_options(s)
    s.add_argument("--plot", default=None, help="folder for the figures")
    s.set_defaults(func=_cmd)
    return s


def _cmd(args: argparse.Namespace) -> int:
    names = ("tool", "poker", "truth", "n_os", "n_cs", "n_clp", "n_opp", "quiet")
    return figure_command(args, sys.modules[__name__], names)

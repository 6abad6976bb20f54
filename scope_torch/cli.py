"""The ``scope-torch`` command: the parser built from the registries of
:mod:`scope_torch.experiments` (``info``, ``demo``, ``train-prior``, ``bench``; ``eval
<experiment>`` with one sub-command per experiment, each with only its own options, and
``estimate``, SCOPE on a recording). Nothing else lives here.

:func:`main` registers only the command its arguments name (``demo``; ``eval touches``), so
only that experiment's module is imported before the command runs (``demo``'s imports torch
when it runs, after its first line). Without a known command (``--help``, a typo) every
command is registered, to list them.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from . import experiments

__all__ = ["build_parser", "main"]

#: top-level commands, in the order ``--help`` lists them (``eval`` is the group of ``EVAL``)
_TOP = ("info", "demo", "eval", "train-prior", "bench")
_MODULES = {"info": "info", "demo": "demo", **experiments.COMMANDS}


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``scope-torch`` parser: every registered command and experiment; given ``argv``,
    only the command it names when that is a known one (``["eval", "touches", ...]``: the
    ``eval`` group with ``touches`` alone), so the other experiments are not imported."""
    p = argparse.ArgumentParser(
        prog="scope-torch", description="SCOPE contact and in-hand pose estimation by touch"
    )
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    names: tuple[str, ...] = (*_TOP, *(c for c in _MODULES if c not in _TOP))
    evals = tuple(experiments.EVAL)
    if argv and argv[0] in names:
        names = (argv[0],)
        if argv[0] == "eval" and len(argv) > 1 and argv[1] in experiments.EVAL:
            evals = (argv[1],)
    for name in names:
        if name == "eval":
            ev = sub.add_parser(
                "eval",
                help="evaluations on the simulated rig (tables beside the paper)",
                description="Evaluations on the simulated rig, printed in the paper's layout "
                "beside its numbers. `scope-torch eval EXPERIMENT --help` lists the options of "
                "one experiment.",
            )
            evsub = ev.add_subparsers(dest="what", required=True, metavar="EXPERIMENT")
            for what in evals:
                experiments.load(experiments.EVAL[what]).add_parser(evsub)
        else:
            experiments.load(_MODULES[name]).add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    cmd = args.cmd if args.cmd != "eval" else f"eval {args.what}"
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, TypeError) as e:
        print(f"scope-torch {cmd}: error: {e}", file=sys.stderr)
        return 2
    except ImportError as e:  # an optional extra not installed: its message names the extra
        print(f"scope-torch {cmd}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"scope-torch {cmd}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

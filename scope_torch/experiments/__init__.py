"""The experiments: one module per experiment, each with

- ``add_parser(subparsers) -> argparse.ArgumentParser``: registers its command with its own
  options only (defaults in ``--help``), and sets ``func`` (what the CLI calls with the
  parsed arguments);
- ``run(**kw) -> dict``: the experiment, returning the JSON-ready result (with its seed and
  options);
- ``format(res) -> str``: the result as text.

``scope-torch`` (:mod:`scope_torch.cli`) builds its parser from the two registries below and
nothing else: ``EVAL`` are the sub-commands of ``scope-torch eval``, ``COMMANDS`` the top-level
ones, each ``command name -> module`` (in this package; imported when the parser is built:
only the module of the command the arguments name, every one for ``--help``).

Adding an experiment ``touches`` (``scope-torch eval touches``): write
``scope_torch/experiments/touches.py`` with ``add_parser`` (registering the name
``"touches"``), ``run`` and ``format`` (:mod:`.common` has the shared options and helpers),
and add one line to ``EVAL``::

    "touches": "touches",

Layering: the experiments may import anything in scope_torch; nothing in scope_torch imports
them except :mod:`scope_torch.cli`.
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["COMMANDS", "EVAL", "load"]

#: ``scope-torch eval <name>``: name -> module of this package
EVAL: dict[str, str] = {
    "cpfgrasp": "cpfgrasp",
    "ablation": "ablation",
    "sweep": "sweep",
    "cpf": "robot_cpf",
    "refine": "refine",
    "prior": "prior",
    "touches": "touches",
}

#: ``scope-torch <name>``: the top-level commands that are experiments
COMMANDS: dict[str, str] = {
    "train-prior": "train_prior",
    "bench": "bench",
    "estimate": "estimate",
}


def load(module: str) -> ModuleType:
    """The experiment module ``scope_torch.experiments.<module>``."""
    return importlib.import_module(f"{__name__}.{module}")

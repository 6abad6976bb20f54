"""Readers and writers: our ``.npz`` event files and recorded robot bags.

* :func:`save_events` / :func:`load_events`: the library's own event files (docs/data_format.md).
* :func:`read_scope_bag` / :func:`write_scope_bag`: ROS1/ROS2 bags of two Franka arms in the
  SCOPE authors' layout (needs ``pip install -e ".[ros]"``; imported only when called).
* :mod:`scope_torch.io.franka`: libfranka's frames, signs and message definitions.
"""

from . import franka
from .bag import BagFormatError, load_config, read_scope_bag, write_scope_bag
from .npz import load_events, load_poke_events, save_events, save_poke_events

__all__ = [
    "BagFormatError",
    "franka",
    "load_config",
    "load_events",
    "load_poke_events",
    "read_scope_bag",
    "save_events",
    "save_poke_events",
    "write_scope_bag",
]

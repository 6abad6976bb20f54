"""scope_torch: SCOPE (simultaneous contact and object pose estimation) in PyTorch.

>>> import scope_torch as st
>>> event = st.sim.sample_dual_arm_event(tool="wrench", poker="poker", seed=0)
>>> result = st.Scope(st.ScopeConfig()).run(event, seed=0)
>>> st.metrics.pose_errors(result, event.truth)["e_agg"]  # doctest: +SKIP

The public names below resolve on first access (PEP 562): ``import scope_torch`` itself loads
no submodule and not torch, so the ``scope-torch`` command answers before torch is imported;
``st.Scope`` imports :mod:`scope_torch.scope` then, ``st.sim`` the simulator, and any other
submodule (``st.stroke``, ``st.planning``) loads on access as if it had been imported.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any

__version__ = "0.1.0"

#: public name -> the submodule (of this package) that defines it; a module's own name is the
#: module itself
_LAZY: dict[str, str] = {
    "geometry": "geometry",
    "io": "io",
    "metrics": "metrics",
    "sim": "sim",
    "select_touch": "active",
    "touch_scores": "active",
    "ContactBelief": "cpf",
    "CPFConfig": "cpf",
    "CPFGrasp": "cpf",
    "NoContactError": "cpf",
    "ArmMeasurement": "events",
    "ContactEvent": "events",
    "GroundTruth": "events",
    "load_events": "io",
    "save_events": "io",
    "ObjectModel": "objects",
    "load_object": "objects",
    "PlanConfig": "planning",
    "TouchCandidates": "planning",
    "plan_touches": "planning",
    "posterior_spread": "planning",
    "touch_done": "planning",
    "Robot": "robot",
    "load_rig": "robot",
    "load_robot": "robot",
    "Scope": "scope",
    "ScopeConfig": "scope",
    "ScopeResult": "scope",
}

__all__ = [
    "ArmMeasurement",
    "CPFConfig",
    "CPFGrasp",
    "ContactBelief",
    "ContactEvent",
    "GroundTruth",
    "NoContactError",
    "ObjectModel",
    "PlanConfig",
    "Robot",
    "Scope",
    "ScopeConfig",
    "ScopeResult",
    "TouchCandidates",
    "geometry",
    "io",
    "load_events",
    "load_object",
    "load_rig",
    "load_robot",
    "metrics",
    "plan_touches",
    "posterior_spread",
    "save_events",
    "select_touch",
    "sim",
    "touch_done",
    "touch_scores",
]


def __getattr__(name: str) -> Any:
    mod = _LAZY.get(name)
    if mod is None:
        # another submodule: loaded on access, as ``import scope_torch.<name>`` would
        if name.startswith("__") or importlib.util.find_spec(f"{__name__}.{name}") is None:
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
        return importlib.import_module(f"{__name__}.{name}")
    module = importlib.import_module(f"{__name__}.{mod}")
    value = module if name == mod else getattr(module, name)
    globals()[name] = value  # resolved once
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

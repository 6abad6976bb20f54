"""scope_torch: SCOPE (simultaneous contact and object pose estimation) in PyTorch.

>>> import scope_torch as st
>>> event = st.sim.sample_dual_arm_event(tool="wrench", poker="poker", seed=0)
>>> result = st.Scope(st.ScopeConfig()).run(event, seed=0)
>>> st.metrics.pose_errors(result, event.truth)["e_agg"]  # doctest: +SKIP
"""

from . import geometry, io, metrics, sim
from .active import select_touch, touch_scores
from .cpf import ContactBelief, CPFConfig, CPFGrasp, NoContactError
from .events import ArmMeasurement, ContactEvent, GroundTruth
from .io import load_events, save_events
from .objects import ObjectModel, load_object
from .planning import PlanConfig, TouchCandidates, plan_touches, posterior_spread, touch_done
from .robot import Robot, load_rig, load_robot
from .scope import Scope, ScopeConfig, ScopeResult

__version__ = "0.1.0"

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

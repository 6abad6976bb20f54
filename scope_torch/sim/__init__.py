"""The simulated SCOPE rig: contact events with ground truth and realistic sensor noise.

>>> from scope_torch import sim
>>> event = sim.sample_dual_arm_event(tool="wrench", poker="poker", seed=0)
>>> batch = sim.sample_dual_arm_events(100, seed=0)
>>> poke = sim.sample_poke_event(obj="hex_key", seed=0)      # the CPFGrasp setup
>>> rig = sim.TouchRig(tool="wrench", poker="poker", seed=0)  # several touches, fixed grasps

See docs/sim.md for the rig, the noise model, what is sampled and the frames.
"""

from ._common import GRIPPER_MAX_OPENING, SimulationError
from .dual_arm import DualArmConfig, sample_dual_arm_event, sample_dual_arm_events
from .noise import SensorNoise, WindowConfig
from .poke import PokeConfig, sample_poke_event, sample_poke_events
from .touch_rig import RigTruth, TouchCandidates, TouchRig, TouchRigConfig

__all__ = [
    "SensorNoise",
    "WindowConfig",
    "DualArmConfig",
    "SimulationError",
    "GRIPPER_MAX_OPENING",
    "sample_dual_arm_event",
    "sample_dual_arm_events",
    "PokeConfig",
    "sample_poke_event",
    "sample_poke_events",
    "TouchRig",
    "TouchRigConfig",
    "TouchCandidates",
    "RigTruth",
]

"""scope_torch: SCOPE (simultaneous contact and object pose estimation) in PyTorch."""

__version__ = "0.1.0"

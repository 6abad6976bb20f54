"""Stroke geometry of a poke (moved to :mod:`scope_torch.stroke`, below both the simulator and
the estimator's planning; these names are re-exported here for the simulator's callers)."""

from ..stroke import StrokeContact, interpolate_path, push_direction, stroke_contact

__all__ = ["StrokeContact", "stroke_contact", "interpolate_path", "push_direction"]

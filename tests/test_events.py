"""Events: the per-arm measurements and contact events, their checks (dtypes, devices, the
required gripper width, misses and strokes) and their .npz round trip (scope_torch.io.npz)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from scope_torch import sim
from scope_torch.events import ArmMeasurement, ContactEvent
from scope_torch.io import load_events, save_events

D = torch.float64


@pytest.fixture(scope="module")
def event():
    return sim.sample_dual_arm_event(seed=3)


# ------------------------------------------------------------------------------ dtypes
def test_arms_of_different_dtypes_are_refused_naming_both(event):
    tool32 = event.tool.to(dtype=torch.float32)
    with pytest.raises(ValueError, match=r"poker arm.*torch\.float64.*tool arm's torch\.float32"):
        ContactEvent(event.poker, tool32, event.truth)


def test_object_of_another_dtype_is_refused_naming_both(event):
    m = event.tool
    obj32 = m.object.to(dtype=torch.float32)
    with pytest.raises(ValueError, match=r"object 'wrench' has dtype torch\.float32.*float64"):
        ArmMeasurement(m.T_world_ee, m.wrench, m.wrench_cov, obj32, m.gripper_width)


def test_event_to_dtype_converts_everything_consistently(event):
    e32 = event.to(dtype=torch.float32)
    for k in ("poker", "tool"):
        arm = getattr(e32, k)
        assert arm.dtype == torch.float32 and arm.object.dtype == torch.float32
        assert arm.gripper_width.dtype == torch.float32


# ------------------------------------------------------------------------------ gripper width
def test_gripper_width_is_required_for_an_arm_that_holds_an_object(event):
    m = event.tool
    with pytest.raises(ValueError, match=r"gripper_width is required.*0\.01 m"):
        ArmMeasurement(m.T_world_ee, m.wrench, m.wrench_cov, m.object)
    with pytest.raises(ValueError, match="gripper_width must be >= 0"):
        ArmMeasurement(m.T_world_ee, m.wrench, m.wrench_cov, m.object, -0.01)
    # an arm with nothing in its hand (the robot-link CPF) needs none
    bare = ArmMeasurement(m.T_world_ee, m.wrench, m.wrench_cov, None)
    assert bare.gripper_width is None


def test_load_events_requires_the_gripper_width_key(event, tmp_path):
    path = tmp_path / "e.npz"
    save_events(path, event)
    with np.load(path) as z:
        data = {k: z[k] for k in z.files if k != "tool/gripper_width"}
    cut = tmp_path / "cut.npz"
    np.savez(cut, **data)
    with pytest.raises(ValueError, match=r"missing key 'tool/gripper_width'"):
        load_events(cut)
    back = load_events(path)  # and with the key, the width round-trips
    torch.testing.assert_close(back.tool.gripper_width, event.tool.gripper_width)


# ------------------------------------------------------------------------------ miss, path
def test_miss_flag_and_stroke_path_round_trip_and_batch(event, tmp_path):
    p = event.poker
    stroke = torch.stack([p.T_world_ee] * 3)
    miss = ContactEvent(dataclasses.replace(p, path=stroke), event.tool, event.truth, {}, True)
    assert event.miss is False and miss.miss is True
    save_events(tmp_path / "m.npz", miss)
    back = load_events(tmp_path / "m.npz")
    assert back.miss is True
    torch.testing.assert_close(back.poker.path, stroke)
    from scope_torch.events import stack_events

    both = stack_events([event, miss])
    assert both.miss.tolist() == [False, True] and both[1].miss is True
    with pytest.raises(ValueError, match="ContactEvent.miss must be a bool"):
        ContactEvent(p, event.tool, miss=torch.tensor([True]))
    with pytest.raises(ValueError, match=r"path must have shape \(\.\.\., P, 4, 4\)"):
        dataclasses.replace(p, path=p.T_world_ee)

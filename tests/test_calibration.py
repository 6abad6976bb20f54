"""scope_torch.calibration: the Sigma_m floor that the simulator and the bag reader share."""

from __future__ import annotations

import math

import pytest
import torch

from scope_torch import sim
from scope_torch.calibration import sigma_floor


def test_floor_values_and_layout():
    # the documented floor (docs/data_format.md): 1e-8 N^2 per force axis, 1e-10 (N m)^2 torque
    want = torch.tensor([1e-8, 1e-8, 1e-8, 1e-10, 1e-10, 1e-10], dtype=torch.float64)
    assert torch.equal(sigma_floor(), want)
    assert torch.equal(sigma_floor(4.0, 1), torch.tensor([4.0] * 3 + [1.0] * 3).double())
    # the simulator's sensor model carries the same floor (its Sigma_m and the reader's agree)
    assert torch.equal(sim.SensorNoise().floor_var, want)
    assert torch.equal(
        sim.SensorNoise(floor_torque_var=2e-6).floor_var[3:],
        torch.full((3,), 2e-6, dtype=torch.float64),
    )


@pytest.mark.parametrize(
    "kwargs,name",
    [
        ({"force_var": 0.0}, "force_var"),
        ({"torque_var": -1e-9}, "torque_var"),
        ({"force_var": math.nan}, "force_var"),
        ({"torque_var": "1e-8"}, "torque_var"),
        ({"force_var": True}, "force_var"),
    ],
)
def test_bad_floor_names_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        sigma_floor(**kwargs)

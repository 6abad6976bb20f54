"""The evaluation metrics: the paper's aggregate error and the rotation angle."""

import math

import pytest
import torch

from scope_torch.metrics import e_agg, rotation_angle

D = torch.float64


def test_e_agg_matches_paper_row():
    # the paper's full-method row: 1.03 + 1.16 + 5.25 * rad(4.94) + 5 * rad(6.44) = 3.20
    v = e_agg(
        {"poker": 1.03, "tool": 1.16},
        {"poker": 4.94, "tool": 6.44},
        {"poker": 0.0525, "tool": 0.05},
    )
    assert v == pytest.approx(3.20, abs=0.006)


def test_rotation_angle():
    from scope_torch.geometry import rot_y

    a = torch.tensor([0.0, 0.3, -2.0, math.pi - 1e-9], dtype=D)
    b = torch.tensor([0.1, -0.3, 2.0, 0.0], dtype=D)
    ang = rotation_angle(rot_y(a), rot_y(b))
    ref = (torch.remainder(b - a + math.pi, 2 * math.pi) - math.pi).abs()
    assert torch.allclose(ang, ref, atol=1e-7)
